"""The worst frames of MRC: per-case mean, 95th-percentile and maximum MD, per option.

Backs ``docs/ENGINE.md``. Every case is a phantom with exact ground truth; the live frames
are scored against the true masks (MD in mm, Eq. 9). Cases: plain synthetic and realistic
seeds, and the hard ones the issue names: live breaths deeper than any contrasted one
(``make_phantom(live_breath_gain=...)``), tissue sliding above the diaphragm
(``make_phantom(sliding=...)``), the stress cases of :mod:`mrc.phantom.stress` (``deeper``:
the whole image moved further) and a smooth synthetic background (``bg``).

Two seed sets: ``--tune-seeds`` (the options were developed on them) and ``--seeds`` (held
out: the numbers to quote). Every variant runs on every case in the same process.

Usage::

    python benchmarks/bench_worst_frames.py [--seeds 20-22] [--realistic-seeds 20-21]
        [--variants paper,robust,robust+spatial] [--cases plain,deep,slide,stress,bg]
        [--frames 60] [--per-frame] [--cache DIR]

Prints, per variant, each case's mean, p95 and max MD over its live frames with a roadmap,
the frames lost, the frames above 1.5 mm that are not lost, and the pooled numbers with
their ratios to a reference variant (``--ref``, the robust preset by default).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mrc.config import MRCConfig
from mrc.engine.compensator import Compensator
from mrc.engine.subspace import TrainingRange
from mrc.errors import MRCError
from mrc.experiments.suite import parse_seeds
from mrc.metrics import centerline, score_frame
from mrc.phantom import make_phantom
from mrc.phantom.stress import stress

#: Named variants: a preset plus options (all off in both presets).
VARIANTS: dict[str, MRCConfig] = {
    "paper": MRCConfig.paper(),
    "robust": MRCConfig.robust(),
}

MD_LIMIT_MM = 1.5


def _variant(name: str) -> MRCConfig:
    """``preset`` or ``preset+field=value+...`` (``+field`` alone means ``field=True``)."""
    if name in VARIANTS:
        return VARIANTS[name]
    base, *opts = name.split("+")
    cfg = MRCConfig.preset(base)
    changes: dict[str, object] = {}
    for opt in opts:
        key, _, val = opt.partition("=")
        if not val:
            changes[key] = True
        elif val in ("None", "none"):
            changes[key] = None
        elif val in ("True", "False"):
            changes[key] = val == "True"
        elif val.isidentifier():
            changes[key] = val
        else:
            num = float(val)
            changes[key] = int(num) if num.is_integer() and "." not in val else num
    return cfg.replace(**changes)


@dataclass(frozen=True)
class Case:
    """One phantom: frames, truth and where it came from."""

    name: str
    frames: np.ndarray
    true_masks: np.ndarray
    reference: int
    n_contrast: int
    mask: np.ndarray
    fov_mask: np.ndarray
    pixel_mm: float
    state: np.ndarray


def _smooth_background(seed: int) -> np.ndarray:
    """Three frames of one smooth random texture (``tests/conftest.py``'s
    ``textured_image(512, sigma=4.0)``, cropped) with 1 grey level of fresh noise each,
    (3, 512, 512) uint8.

    Not three *different* textures: the phantom measures the background's noise on the
    differences of consecutive frames, so independent textures read as noise of about 50
    grey levels in every frame (more than the texture's own 40), which no tracker follows
    (the robust preset then loses every frame; docs/ENGINE.md).
    """
    rng = np.random.default_rng(1000 + seed)
    noise = rng.normal(0.0, 1.0, (640, 640)).astype(np.float32)
    tex = cv2.GaussianBlur(noise, (0, 0), 4.0)
    tex = ((tex - tex.mean()) / tex.std())[64:-64, 64:-64]
    return np.stack([np.clip(128 + 40 * tex + rng.normal(0.0, 1.0, tex.shape), 0, 255)
                     .astype(np.uint8) for _ in range(3)])


def _build(kind: str, seed: int, realistic: bool, n_frames: int, n_contrast: int) -> Case:
    kw: dict[str, object] = {}
    if kind == "deep":
        kw["live_breath_gain"] = 1.8
    elif kind == "slide":
        kw["sliding"] = 0.8
    elif kind == "bg":
        kw["background"] = _smooth_background(seed)
    ph = make_phantom(seed=seed, realistic=realistic, n_frames=n_frames, n_contrast=n_contrast,
                      **kw)
    frames, masks = ph.frames, ph.true_masks
    if kind == "stress":
        frames, masks, _ = stress("deeper", frames, masks, ph.true_displacement,
                                  range(n_contrast, n_frames), seed=seed)
    name = f"{'real' if realistic else 'syn'}-{seed}" + ("" if kind == "plain" else f"+{kind}")
    return Case(name, frames, masks, ph.reference, n_contrast, ph.reference_mask, ph.fov_mask,
                ph.pixel_spacing_mm, ph.respiratory_state - ph.respiratory_state[ph.reference])


def load_case(kind: str, seed: int, realistic: bool, n_frames: int, n_contrast: int,
              cache: Path | None) -> Case:
    """The case, from ``cache`` when it holds it (phantoms take seconds to render)."""
    tag = f"{kind}-{'r' if realistic else 's'}{seed}-{n_frames}-{n_contrast}.npz"
    path = None if cache is None else cache / tag
    if path is not None and path.exists():
        z = np.load(path)
        return Case(str(z["name"]), z["frames"], z["true_masks"], int(z["reference"]),
                    int(z["n_contrast"]), z["mask"], z["fov_mask"], float(z["pixel_mm"]),
                    z["state"])
    case = _build(kind, seed, realistic, n_frames, n_contrast)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **{k: getattr(case, k) for k in Case.__dataclass_fields__})
    return case


@dataclass(frozen=True)
class CaseResult:
    """Per-frame results of one variant on one case (live frames only)."""

    md: np.ndarray        # (L,) mm, NaN where lost or empty
    lost: np.ndarray      # (L,) bool
    low_conf: np.ndarray  # (L,) bool
    ms: np.ndarray        # (L,) predict wall time
    beyond: np.ndarray    # (L,) live respiratory state / largest contrasted one
    error: str = ""
    ratio: np.ndarray | None = None  # (L,) TrainingRange.ratio of each live frame


def run_case(case: Case, config: MRCConfig) -> CaseResult:
    """Fit on the contrasted frames, predict and score every live frame."""
    live = range(case.n_contrast, len(case.frames))
    train = np.abs(case.state[: case.n_contrast]).max()
    beyond = np.abs(case.state[case.n_contrast:]) / max(train, 1e-9)
    n = len(live)
    try:
        comp = Compensator.fit(case.frames[: case.n_contrast], case.reference, case.mask,
                               config, fov_mask=case.fov_mask)
    except MRCError as exc:
        nan = np.full(n, np.nan)
        return CaseResult(nan, np.ones(n, bool), np.zeros(n, bool), nan, beyond, str(exc))
    md, lost, low, ms = np.full(n, np.nan), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n)
    # How far beyond the contrasted frames' motion each live frame is, as measured by
    # max_beyond_range's TrainingRange (printed with --per-frame; the compensator applies
    # max_beyond_range itself).
    tr = comp.training
    span = TrainingRange.fit(tr.nonvascular_flows, tr.nonvascular_tracked)
    ratio = np.full(n, np.nan)
    for j, i in enumerate(live):
        t0 = time.perf_counter()
        pred = comp.predict(case.frames[i])
        ms[j] = (time.perf_counter() - t0) * 1e3
        ratio[j] = span.ratio(pred.nonvascular_flow, pred.nonvascular_tracked)
        lost[j], low[j] = pred.lost, pred.low_confidence
        if not pred.lost:
            md[j] = score_frame(case.true_masks[i], pred.mask, pixel_spacing_mm=case.pixel_mm,
                                true_centerline=centerline(case.true_masks[i])).md
    return CaseResult(md, lost, low, ms, beyond, ratio=ratio)


def _stats(md: np.ndarray) -> tuple[float, float, float]:
    v = md[np.isfinite(md)]
    if not v.size:
        return float("nan"), float("nan"), float("nan")
    return float(v.mean()), float(np.percentile(v, 95)), float(v.max())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", default="20-22", help="held-out synthetic seeds")
    p.add_argument("--realistic-seeds", default="20-21", help="held-out realistic seeds")
    p.add_argument("--tune", action="store_true",
                   help="use the tuning seeds (synthetic 10-12, realistic 10) instead")
    p.add_argument("--variants", default="paper,robust")
    p.add_argument("--ref", default="robust",
                   help="the variant the pooled ratios are taken to (one of --variants)")
    p.add_argument("--cases", default="plain,deep,slide,stress,bg")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--contrast", type=int, default=14)
    p.add_argument("--per-frame", action="store_true", help="print every live frame's MD")
    p.add_argument("--cache", default="/tmp/mrc-worst-frames-cache",
                   help="folder of rendered phantoms ('' for none)")
    args = p.parse_args(argv)
    syn = parse_seeds("10-12" if args.tune else args.seeds, "--seeds")
    real = parse_seeds("10" if args.tune else args.realistic_seeds, "--realistic-seeds")
    kinds = [k.strip() for k in args.cases.split(",") if k.strip()]
    try:
        variants = {v: _variant(v) for v in args.variants.split(",")}
    except (MRCError, ValueError) as exc:
        print(f"bench_worst_frames: error: {exc}", file=sys.stderr)
        return 1
    cache = Path(args.cache) if args.cache else None
    specs = [(k, s, False) for k in kinds for s in syn]
    specs += [(k, s, True) for k in kinds if k != "bg" for s in real]
    results: dict[str, dict[str, CaseResult]] = {v: {} for v in variants}
    names = []
    for kind, seed, realistic in specs:
        case = load_case(kind, seed, realistic, args.frames, args.contrast, cache)
        names.append(case.name)
        # Interleaved: every variant on this case before the next case.
        for v, cfg in variants.items():
            results[v][case.name] = run_case(case, cfg)
        print(f"# {case.name} done", file=sys.stderr, flush=True)
    print(f"MD [mm] on the live frames ({args.frames} frames, {args.contrast} contrasted); "
          f"synthetic seeds {','.join(map(str, syn))}, realistic {','.join(map(str, real))}")
    hdr = (f"{'case':>18s} {'beyond':>6s} | " +
           " | ".join(f"{v[:26]:>26s}" for v in variants))
    sub = f"{'':>18s} {'':>6s} | " + " | ".join(
        f"{'mean':>5s} {'p95':>5s} {'max':>5s} {'lost':>4s} {'>1.5':>3s}" for _ in variants)
    print(hdr + "\n" + sub + "\n" + "-" * len(hdr))
    for name in names:
        first = results[next(iter(variants))][name]
        row = f"{name:>18s} {np.max(first.beyond):6.2f} | "
        cells = []
        for v in variants:
            r = results[v][name]
            mean, p95, mx = _stats(r.md)
            over = int(np.sum(r.md > MD_LIMIT_MM))
            cells.append(f"{mean:5.2f} {p95:5.2f} {mx:5.2f} {int(r.lost.sum()):4d} {over:3d}")
        print(row + " | ".join(cells))
    print("-" * len(hdr))
    pooled = {}
    for v in variants:
        md = np.concatenate([results[v][n].md for n in names])
        lost = sum(int(results[v][n].lost.sum()) for n in names)
        over = int(np.sum(md > MD_LIMIT_MM))
        case_means = [_stats(results[v][n].md)[0] for n in names]
        ms = np.concatenate([results[v][n].ms for n in names])
        pooled[v] = (*_stats(md), float(np.nanmean(case_means)), lost, over,
                     float(np.nanmedian(ms)))
    ref = pooled.get(args.ref)
    width = max(40, *map(len, variants))
    print(f"\n{'variant':>{width}s} {'mean':>6s} {'p95':>6s} {'max':>6s} {'caseavg':>7s} "
          f"{'lost':>5s} {'>1.5':>5s} {'ms':>5s}" + ("  mean/ref  p95/ref" if ref else ""))
    for v, (mean, p95, mx, cavg, lost, over, ms) in pooled.items():
        line = (f"{v:>{width}s} {mean:6.3f} {p95:6.3f} {mx:6.3f} {cavg:7.3f} {lost:5d} "
                f"{over:5d} {ms:5.1f}")
        if ref:
            line += f"  {mean / ref[0]:8.3f} {p95 / ref[1]:7.3f}"
        print(line)
    if args.per_frame:
        for name in names:
            for v in variants:
                r = results[v][name]
                print(f"{name} {v}: " + " ".join(
                    "L" if lo else f"{m:.2f}" + ("*" if lc else "")
                    for m, lo, lc in zip(r.md, r.lost, r.low_conf, strict=True)))
            print(f"{name} beyond: " + " ".join(f"{b:.2f}" for b in results[v][name].beyond))
            r = results[v][name].ratio
            if r is not None:
                print(f"{name} ratio: " + " ".join(f"{b:.2f}" for b in r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
