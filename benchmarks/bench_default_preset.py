"""Which preset is the default: paper vs robust vs the static roadmap, side by side.

Run on demand (not part of the tests)::

    .venv/bin/python benchmarks/bench_default_preset.py \\
        --background ../shared/data/xa-rca-fodicom/HasFragmentSequence.dcm \\
        --background-frames 0-12 [--seeds 0-2] [--frames 60] [--json out.json] \\
        [--variants robust+vascular_track_contrast_px=None,robust+locality_sigma_px=20.0]

For each seed, one phantom of the built-in generator (synthetic texture) and, with
``--background``, one built on the real run's frames without contrast (real texture, noise
and collimator; docs/PHANTOM-REALISM.md). Each is run with MRC's ``paper`` and ``robust``
presets and the static roadmap through the one run loop (:class:`mrc.run.RunLoop`), and
scored against the phantom's truth on the live frames: mean, 95th percentile and maximum
MD (mm) and mean R. ``--variants`` adds MRC rows with other configurations, written as in
``bench_worst_frames.py`` (a preset, then ``+field=value`` changes), side by side on the
same phantoms. The mean over the cases of each kind is printed last.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from bench_worst_frames import _variant

from mrc.config import MRCConfig
from mrc.frames import parse_frame_range
from mrc.metrics import score_frame
from mrc.run import RunLoop

_RUNS = (("mrc", "paper"), ("mrc", "robust"), ("static", "paper"))


def _phantoms(args) -> list[tuple[str, object]]:
    from mrc.phantom import make_phantom

    out = []
    for seed in args.seeds:
        out.append((f"synthetic-{seed}", make_phantom(seed=seed, n_frames=args.frames,
                                                      n_contrast=args.contrast)))
    if args.background:
        from mrc.io import load_sequence
        from mrc.phantom import make_phantom as _make

        bg = load_sequence(args.background)
        picked = parse_frame_range(args.background_frames, bg.frames.shape[0])
        for seed in args.seeds:
            out.append((f"real-background-{seed}", _make(
                seed=seed, n_frames=args.frames, n_contrast=args.contrast,
                background=bg.frames[list(picked)])))
    return out


def _score(ph, method: str, config: MRCConfig) -> dict[str, float]:
    loop = RunLoop(ph.frames, reference=ph.reference, contrast_frames=ph.contrast_frames,
                   mask=ph.reference_mask, methods=[method], config=config,
                   fov_mask=ph.fov_mask, pixel_spacing_mm=ph.pixel_spacing_mm, confidence=None)
    list(loop.fit())
    list(loop.predict())
    res = loop.result(method)
    live = [i for i in range(ph.frames.shape[0]) if i not in set(ph.contrast_frames)]
    scores = [score_frame(ph.true_masks[i], res.masks[i], pixel_spacing_mm=ph.pixel_spacing_mm,
                          frame=i) for i in live]
    md = np.array([s.md for s in scores], float)
    r = np.array([s.r for s in scores], float)
    ok = np.isfinite(md)
    return {"md_mean": float(md[ok].mean()) if ok.any() else float("nan"),
            "md_p95": float(np.percentile(md[ok], 95)) if ok.any() else float("nan"),
            "md_max": float(md[ok].max()) if ok.any() else float("nan"),
            "r_mean": float(np.nanmean(r)), "lost": int(res.lost[live].sum())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0-2")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--contrast", type=int, default=14)
    p.add_argument("--background", default=None)
    p.add_argument("--background-frames", default="0-12")
    p.add_argument("--json", default=None)
    p.add_argument("--variants", default="",
                   help="more MRC rows, comma-separated: preset+field=value+... "
                        "(e.g. robust+vascular_track_contrast_px=None)")
    args = p.parse_args()
    runs = [(m, f"mrc/{preset}" if m == "mrc" else m, MRCConfig.preset(preset))
            for m, preset in _RUNS]
    runs += [("mrc", f"mrc/{v}", _variant(v)) for v in args.variants.split(",") if v]
    a, _, b = args.seeds.partition("-")
    args.seeds = list(range(int(a), int(b or a) + 1))
    rows = []
    for name, ph in _phantoms(args):
        for method, label, config in runs:
            row = {"case": name, "method": label, **_score(ph, method, config)}
            rows.append(row)
            print(f"{name:20s} {label:11s} MD mean {row['md_mean']:.3f} "
                  f"p95 {row['md_p95']:.3f} max {row['md_max']:.3f} mm, R {row['r_mean']:.3f}"
                  f", lost {row['lost']}", flush=True)
    print("\nmean over cases:")
    for kind in ("synthetic", "real-background"):
        for _, label, _ in runs:
            sel = [r for r in rows if r["case"].startswith(kind) and r["method"] == label]
            if not sel:  # no --background: no real-background cases
                continue
            md, p95 = np.mean([r["md_mean"] for r in sel]), np.mean([r["md_p95"] for r in sel])
            top, r_mean = max(r["md_max"] for r in sel), np.mean([r["r_mean"] for r in sel])
            print(f"  {kind:16s} {label:11s} MD mean {md:.3f} mm, p95 {p95:.3f}, max "
                  f"{top:.3f}, R {r_mean:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
