"""Does the low-confidence alarm fire on cases unlike the calibration set? (issue 32)

Held-out **families** of phantom runs, each a kind of case the expected error's fit
(``benchmarks/calibrate_confidence.py``: synthetic seeds 0-5 and realistic seeds 0-2, with
the step failures of :mod:`mrc.phantom.stress`) never saw, all on seeds 20-21:

``deep-breath``
    Live breaths 3x as deep as drawn (``make_phantom(live_breath_gain=3)``): breathing far
    beyond the contrasted range.
``bulk-drift``
    The whole patient drifts on the table from a third of the live frames on, ramped over 6
    frames to (-8, 14) px (another direction, and gradual, unlike the calibration's step).
``dose-drop``
    The real hepatic tree; on the second half of the live frames the image contrast falls
    to 45 % about the frame mean and quantum noise of 30 grey levels is added.
``beating``
    Beating phantoms (70 and 90 bpm, 6 mm peak-to-peak cardiac motion), synthetic tree at
    seed 20, the real hepatic tree at seed 21; the gated method gets their cardiac phase.
``sliding``
    The real hepatic tree with the texture above the diaphragm sliding against the liver
    (``sliding=0.8``) and live breaths 2x as deep.
``real-background``
    The phantom drawn on the real coronary run's frames before contrast (frames 0-12 of
    ``xa-rca-fodicom``), real hepatic tree, live breaths 2.5x as deep.
``bulk-jump``
    The real hepatic tree; the whole patient jumps by (-20, 26) px (about 10 mm, up and to
    the left: the calibration's shifts go down and to the right) at the middle of the live
    frames and stays there.
``dose-cut``
    A severe dose drop on the synthetic tree: contrast 25 % about the frame mean and noise
    of 50 grey levels on the second half of the live frames.
``suite``
    The calibration's own held-out rows (synthetic seeds 6-9, realistic 3-4, clean and
    every step failure at severities 1-2: ``docs/results/confidence_frames.csv.gz``;
    the gated method's from ``--gated-csv``).
``tracks-lost``
    The held-out rows of the fallback tiers' calibration (the same held-out seeds, every
    live track taken away: ``calibrate_confidence.py --tracks-lost``, ``--fallback-csv``);
    the robust preset and the gated method only.

Every method (``mrc`` with both presets, ``gated``, the five baselines) runs every live
frame in order; each frame's signals and true MD are kept (``--frames-csv``). Then, for each
family F, the conformal scale (:mod:`mrc.alarm`) is fitted on the **other** families' rows
(leave one family out; each family weighs the same) and the alarm is judged on F as the
run loop judges it (error above ``--x-mm`` with probability at least ``--p``; held over
``--hold`` frames unless the expected error falls to ``--release`` X). A frame through a
fallback tier is judged on its own expected error where the method has a fallback
calibration (``"<method>/fallback"``: the robust preset, the gated method), and flagged by
its tier otherwise (the paper's preset) or with ``--flag-fallback``:

- ``flag_gt_1mm``: share of the frames with true MD > 1 mm flagged (target >= 0.8),
- ``flag_lt_0.3mm``: share of the frames with true MD < 0.3 mm flagged (target <= 0.1),
- ``auroc_0.5mm``, ``auroc_1mm``: AUROC of the expected error for frames with MD > 0.5 mm
  (the project's convention, docs/CONFIDENCE.md) and > 1 mm (target >= 0.9; NaN where a
  family has no such frame, or only such frames),
- ``p90_ratio``: 90th percentile of true MD / expected error (target <= 2).

Run (about 10 min on 2 cores; ``--from-csv`` skips the runs, seconds)::

    .venv/bin/python benchmarks/bench_alarm.py --frames-csv docs/results/alarm_frames.csv.gz \\
        --gated-csv docs/results/confidence_frames_gated.csv.gz --out docs/results/alarm.csv
    .venv/bin/python benchmarks/bench_alarm.py --from-csv docs/results/alarm_frames.csv.gz \\
        --gated-csv docs/results/confidence_frames_gated.csv.gz --out docs/results/alarm.csv

The frames whose roadmap came through a fallback tier get a scale of their own where the
families have 10 of them or more (Mondrian split by tier), on their fallback calibration's
fitted error. ``--write-calibration
mrc/data/confidence.json`` stores the scales fitted on all families in the shipped
calibration. Deterministic for the seeds.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from calibrate_confidence import (
    _method_and_config,
    _write_csv,
    add_library_flow_arg,
    auroc,
    drawn_by_mrc,
    fit_case,
    library_flow,
    read_rows,
)

from mrc.alarm import ConformalScale, fit_conformal, hold_alarm
from mrc.confidence import (
    FALLBACK_SUFFIX,
    SIGNALS,
    ConfidenceAssessor,
    calibration_key,
    load_calibration,
)
from mrc.errors import UnsupportedMethodError
from mrc.metrics import centerline, score_frame
from mrc.phantom import make_phantom
from mrc.phantom.stress import bulk_shift

METHOD_KEYS = ("mrc/paper", "mrc/robust", "gated", "static", "wssd", "crd", "gpr", "dense")
FAMILIES = (
    "deep-breath",
    "bulk-drift",
    "dose-drop",
    "beating",
    "sliding",
    "real-background",
    "bulk-jump",
    "dose-cut",
)
SEEDS = (20, 21)
RCA = "xa-rca-fodicom/HasFragmentSequence.dcm"
#: The calibration of the gated method's MRC (its configuration's, ``mrc/robust``): the
#: gated frames that MRC draws are judged with it, as the run loop judges them
#: (:meth:`mrc.confidence.ConfidenceAssessor.assessor_of`).
GATED_MRC_KEY = calibration_key("mrc", _method_and_config("gated")[1])


def _rca_background(data: Path) -> tuple[np.ndarray, np.ndarray]:
    from bench_phantom_realism import rca_background_fov

    from mrc.io import load_sequence

    frames = load_sequence(data / RCA).frames[0:13]
    return frames, rca_background_fov(frames)


def make_case(family: str, seed: int, n_frames: int, data: Path):
    """The phantom of one case: (phantom, frames, true masks, cardiac phase or None)."""
    kw: dict = {"seed": seed, "n_frames": n_frames, "n_contrast": 14}
    if family == "deep-breath":
        kw["live_breath_gain"] = 3.0
    elif family in ("dose-drop", "bulk-jump"):
        kw["realistic"] = True
    elif family == "beating":
        kw.update(heart_rate_bpm=70.0 if seed % 2 == 0 else 90.0, realistic=seed % 2 == 1)
    elif family == "sliding":
        kw.update(realistic=True, sliding=0.8, live_breath_gain=2.0)
    elif family == "real-background":
        bg, fov = _rca_background(data)
        kw.update(realistic=True, background=bg, background_fov=fov, live_breath_gain=2.5)
    ph = make_phantom(**kw)
    frames, masks = ph.frames, ph.true_masks
    live = [i for i in range(len(frames)) if i not in ph.contrast_frames]
    if family == "bulk-drift":
        start = live[len(live) // 3]
        for i in live:
            ramp = min(1.0, max(0.0, (i - start + 1) / 6.0))
            if ramp > 0:
                frames, masks = bulk_shift(frames, masks, [i], (-8.0 * ramp, 14.0 * ramp))
    elif family == "bulk-jump":
        frames, masks = bulk_shift(frames, masks, live[len(live) // 2 :], (-20.0, 26.0))
    elif family in ("dose-drop", "dose-cut"):
        gain, sigma = (0.45, 30.0) if family == "dose-drop" else (0.25, 50.0)
        rng = np.random.default_rng(seed + 1000)
        frames = frames.copy()
        for i in live[len(live) // 2 :]:
            f = frames[i].astype(np.float64)
            f = f.mean() + gain * (f - f.mean()) + rng.normal(0.0, sigma, f.shape)
            frames[i] = np.clip(np.rint(f), 0, 255).astype(frames.dtype)
    phase = ph.cardiac_phase if ph.heart_rate_bpm is not None else None
    return ph, frames, masks, phase, live


def collect(family: str, seed: int, n_frames: int, data: Path, methods) -> list[dict]:
    """One row per live frame and method of one case (signals and true MD, pixels)."""
    ph, frames, masks, phase, live = make_case(family, seed, n_frames, data)
    lines = {i: centerline(masks[i]) for i in live}
    rows = []
    for key in methods:
        name = key.partition("/")[0]
        try:
            comp = fit_case(key, ph, frames, phase)
        except UnsupportedMethodError:
            continue
        assessor = ConfidenceAssessor(
            comp, name, calibrations={}, reference_frame=frames[ph.reference]
        )
        for i in live:
            if phase is not None and getattr(comp, "uses_cardiac_phase", False):
                pred = comp.predict(frames[i], phase=float(phase[i]))
            else:
                pred = comp.predict(frames[i])
            sig = assessor.signals(pred, frames[i])
            score = score_frame(
                masks[i], pred.mask, pixel_spacing_mm=None, true_centerline=lines[i]
            )
            rows.append(
                {
                    "family": family,
                    "case": f"{family}-{seed}",
                    "seed": seed,
                    "method": key,
                    "frame": i,
                    "lost": int(pred.lost),
                    "md_px": score.md,
                    "spacing_mm": ph.pixel_spacing_mm,
                    "fallback_tier": pred.fallback,
                    "library_frame": int(pred.library_frame),
                    **sig,
                }
            )
    return rows


def _suite_rows(paths: list[Path], family: str = "suite") -> list[dict]:
    """The calibration's held-out rows as the ``suite`` family (or ``family``)."""
    out = []
    for path in paths:
        for r in read_rows(path):
            if r["split"] != "heldout":
                continue
            r = dict(r)
            r["family"] = family
            r["case"] = f"suite-{r['case']}-{r['kind']}-{r['severity']:g}"
            r.setdefault("fallback_tier", "")
            out.append(r)
    return out


def _read(path: Path) -> list[dict]:
    import gzip

    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k, v in r.items():
            if k in ("seed", "frame", "lost"):
                r[k] = int(v)
            elif k not in ("family", "case", "method", "fallback_tier"):
                r[k] = float(v) if v != "" else float("nan")
        for s in SIGNALS:
            r.setdefault(s, float("nan"))
    return rows


def scale_key(row: dict, cals, mrc_key: str | None = GATED_MRC_KEY) -> str:
    """The calibration whose fit and conformal scale judge a row: ``mrc_key`` for a gated
    row MRC drew (where that calibration exists; None: the gated method's own, the rule
    before), else the row's method."""
    if mrc_key is not None and mrc_key in cals and drawn_by_mrc(row):
        return mrc_key
    return row["method"]


def calibration_of(row: dict, cals, mrc_key: str | None = GATED_MRC_KEY):
    """The calibration that assesses a row: its method's fallback calibration for a frame
    through a fallback tier where there is one, MRC's for a gated frame MRC drew
    (:class:`mrc.confidence.ConfidenceAssessor`)."""
    if is_fallback(row) and row["method"] + FALLBACK_SUFFIX in cals:
        return cals[row["method"] + FALLBACK_SUFFIX]
    return cals.get(scale_key(row, cals, mrc_key))


def judged_fallback(rows: list[dict], cals) -> np.ndarray:
    """Whether a row is a fallback tier's frame judged on its own expected error."""
    return np.array([is_fallback(r) and r["method"] + FALLBACK_SUFFIX in cals for r in rows], bool)


def beyond_range(rows: list[dict], cals, mrc_key: str | None = GATED_MRC_KEY) -> np.ndarray:
    """Whether a row has a signal above its calibration's training range
    (:attr:`mrc.confidence.FrameConfidence.beyond`; the run loop flags it)."""
    out = np.zeros(len(rows), bool)
    for j, r in enumerate(rows):
        cal = calibration_of(r, cals, mrc_key)
        if cal is not None:
            out[j] = any(
                np.isfinite(r.get(s, np.nan)) and r[s] > top for s, top in cal.signal_max.items()
            )
    return out


def raw_error(rows: list[dict], cals, mrc_key: str | None = GATED_MRC_KEY) -> np.ndarray:
    """The fit's expected error (pixels, before the conformal scale) of every row."""
    out = np.full(len(rows), np.nan)
    for j, r in enumerate(rows):
        cal = calibration_of(r, cals, mrc_key)
        if cal is None:
            continue
        x = np.array([r.get(s, np.nan) for s in SIGNALS], np.float64)
        coef = cal.vector()
        if (coef > 0).any() and not np.isfinite(x[coef > 0]).any():
            continue
        out[j] = cal.intercept_px + coef @ np.nan_to_num(x, nan=0.0)
    return out


def is_fallback(row: dict) -> bool:
    """Whether a row's roadmap came through a fallback tier."""
    return bool(row.get("fallback_tier", "")) or row.get("fallback", 0.0) == 1.0


def fit_scales(raw, md, fam, tier, keep, source: str = ""):
    """The conformal scales of the rows ``keep``, split by tier (Mondrian): the method's own
    predictions', and the fallback tiers' where there are 10 rows or more (else None, and
    the first scale serves)."""
    own = fit_conformal(
        raw[keep & ~tier], md[keep & ~tier], groups=fam[keep & ~tier], source=source
    )
    k = keep & tier
    back = None
    if k.sum() >= 10:
        back = fit_conformal(raw[k], md[k], groups=fam[k], source=source + "; fallback tiers only")
    return own, back


def pooled_fallback_scale(
    rows: list[dict],
    raw: np.ndarray,
    pool: np.ndarray,
    leave: str | None = None,
    source: str = "",
) -> ConformalScale | None:
    """The conformal scale of the fallback tiers' frames ``pool`` of every method that
    judges them on a fallback calibration of its own (``--fallback-scale pooled``): the
    ratio true / fitted error of a tier's fit on a family it never saw, each method's
    family weighing the same; the rows of family ``leave`` left out (None where fewer
    than 10 rows remain)."""
    keep = pool.copy()
    if leave is not None:
        keep &= np.array([r["family"] != leave for r in rows], bool)
    if keep.sum() < 10:
        return None
    md = np.array([r["md_px"] for r in rows])
    groups = np.array([f"{r['method']}:{r['family']}" for r in rows])
    return fit_conformal(raw[keep], md[keep], groups=groups[keep], source=source)


def evaluate(
    rows,
    raw,
    scale: ConformalScale,
    x_mm: float,
    p: float,
    hold: int,
    release: float,
    beyond: np.ndarray | None = None,
    fallback_scale: ConformalScale | None = None,
    judged: np.ndarray | None = None,
    mrc_scale: ConformalScale | None = None,
    by_mrc: np.ndarray | None = None,
) -> dict:
    """The alarm's scores on ``rows`` (one family, one method) with ``scale``, as the run
    loop flags frames: the expected error (the ``1 - p`` bound) over X, a fallback tier
    (except where ``judged``: on its own expected error) or a signal ``beyond`` the
    calibrated range, held over ``hold`` frames unless the expected error falls to
    ``release`` X. The rows ``by_mrc`` (gated frames MRC drew) take ``mrc_scale``, the
    scale of MRC's calibration."""
    md_mm = np.array([r["md_px"] * r["spacing_mm"] for r in rows])
    sp = np.array([r["spacing_mm"] for r in rows])
    fallback = np.array([is_fallback(r) for r in rows])
    expected_mm = scale.bound(raw, 1.0 - p) * sp
    if fallback_scale is not None:
        expected_mm[fallback] = fallback_scale.bound(raw[fallback], 1.0 - p) * sp[fallback]
    if mrc_scale is not None and by_mrc is not None and by_mrc.any():
        expected_mm[by_mrc] = mrc_scale.bound(raw[by_mrc], 1.0 - p) * sp[by_mrc]
    by_tier = fallback if judged is None else fallback & ~(judged & np.isfinite(expected_mm))
    raw_low = (expected_mm > x_mm) | by_tier
    if beyond is not None:
        raw_low |= beyond
    low = np.zeros(len(rows), bool)
    for case in dict.fromkeys(r["case"] for r in rows):
        idx = np.array([j for j, r in enumerate(rows) if r["case"] == case])
        idx = idx[np.argsort([rows[j]["frame"] for j in idx])]
        low[idx] = hold_alarm(raw_low[idx], hold, expected_mm[idx], release * x_mm)
    big, small = md_mm > 1.0, md_mm < 0.3
    ratio = md_mm / expected_mm
    return {
        "frames": len(rows),
        "frames_gt_1mm": int(big.sum()),
        "frames_gt_0.5mm": int((md_mm > 0.5).sum()),
        "frames_lt_0.3mm": int(small.sum()),
        "flag_gt_1mm": float(low[big].mean()) if big.any() else float("nan"),
        "flag_lt_0.3mm": float(low[small].mean()) if small.any() else float("nan"),
        "auroc_1mm": auroc(expected_mm, big),
        "auroc_0.5mm": auroc(expected_mm, md_mm > 0.5),
        "p90_ratio": float(np.percentile(ratio[np.isfinite(ratio)], 90)),
        "fallback_frames": int(fallback.sum()),
        "mrc_frames": 0 if by_mrc is None else int(by_mrc.sum()),
        "md_max_mm": float(md_mm.max()),
    }


def _write_text(path: Path, text: str) -> None:
    """``text`` into ``path`` through a temporary file renamed over it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".partial")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_scales(path: Path, scales: dict[str, tuple]) -> None:
    """Store each method's conformal scales (its own predictions', the fallback tiers' or
    None) in its calibration of ``path`` (in place, through a temporary file)."""
    doc = json.loads(path.read_text("utf-8"))
    for entry in doc["calibrations"]:
        if entry["method"] in scales:
            own, back = scales[entry["method"]]
            entry["conformal"] = own.to_dict()
            entry.pop("conformal_fallback", None)
            if back is not None:
                entry["conformal_fallback"] = back.to_dict()
    _write_text(path, json.dumps(doc, indent=2) + "\n")


def merge_rows(kept: list[dict], fresh: list[dict], recollected: set[str]) -> list[dict]:
    """The rows of ``kept`` but those of the methods ``recollected``, then ``fresh``."""
    return [r for r in kept if r["method"] not in recollected] + list(fresh)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=48, help="frames per phantom run")
    ap.add_argument("--data", type=Path, default=Path("/work/shared/data"))
    ap.add_argument("--frames-csv", type=Path, help="write the per-frame rows here")
    ap.add_argument("--from-csv", type=Path, help="rows of an earlier --frames-csv")
    ap.add_argument("--suite-csv", type=Path, default=Path("docs/results/confidence_frames.csv.gz"))
    ap.add_argument(
        "--gated-csv",
        type=Path,
        default=None,
        help="the gated calibration's rows (its held-out ones join 'suite')",
    )
    ap.add_argument(
        "--fallback-csv",
        type=Path,
        action="append",
        default=None,
        help="the fallback calibration's rows (--tracks-lost; their held-out ones are the "
        "'tracks-lost' family; default docs/results/confidence_frames_fallback*.csv.gz)",
    )
    ap.add_argument(
        "--flag-fallback",
        action="store_true",
        help="flag every fallback tier's frame (ConfidencePolicy.flag_fallback)",
    )
    ap.add_argument(
        "--fallback-scale",
        choices=("pooled", "method"),
        default="pooled",
        help="the fallback tiers' frames of the methods with a fallback calibration share "
        "one conformal scale (pooled, the default) or each method has its own (method)",
    )
    ap.add_argument(
        "--gated-as-library",
        action="store_true",
        help="judge the gated frames its MRC drew with the gated calibration "
        f"(the rule before; default: with {GATED_MRC_KEY}'s, as the run loop)",
    )
    ap.add_argument("--methods", default=",".join(METHOD_KEYS))
    ap.add_argument(
        "--recollect",
        default="",
        help="with --from-csv: run these methods (comma-separated) on the families anew and "
        "keep the other methods' rows of --from-csv (--frames-csv writes them all)",
    )
    add_library_flow_arg(ap)
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--x-mm", type=float, default=1.0)
    ap.add_argument("--p", type=float, default=0.2)
    ap.add_argument("--hold", type=int, default=8)
    ap.add_argument("--release", type=float, default=0.5, help="release fraction of X")
    ap.add_argument("--calibration", default=None, help="confidence.json (shipped by default)")
    ap.add_argument("--out", type=Path, help="per-family table (CSV)")
    ap.add_argument("--write-calibration", type=Path, default=None)
    args = ap.parse_args(argv)
    methods = tuple(m for m in args.methods.split(",") if m)
    t0 = time.perf_counter()
    recollect = tuple(m for m in args.recollect.split(",") if m)
    if recollect and not args.from_csv:
        raise SystemExit("--recollect: needs --from-csv (the rows it keeps)")
    rows = _read(args.from_csv) if args.from_csv else []
    if recollect or not args.from_csv:
        fresh = []
        with library_flow(args.library_flow):
            for family in [f for f in args.families.split(",") if f]:
                for seed in SEEDS:
                    got = collect(family, seed, args.frames, args.data, recollect or methods)
                    fresh += got
                    print(
                        f"{family}-{seed}: {len(got)} rows ({time.perf_counter() - t0:.0f} s)",
                        flush=True,
                    )
        rows = merge_rows(rows, fresh, set(recollect or methods))
        if args.frames_csv:
            _write_csv(args.frames_csv, rows)
    suite = [args.suite_csv] + ([args.gated_csv] if args.gated_csv else [])
    rows += _suite_rows([p for p in suite if p.exists()])
    fallback_csv = (
        sorted(Path("docs/results").glob("confidence_frames_fallback*.csv.gz"))
        if args.fallback_csv is None
        else args.fallback_csv
    )
    rows += _suite_rows([p for p in fallback_csv if p.exists()], "tracks-lost")
    mrc_key = None if args.gated_as_library else GATED_MRC_KEY
    cals = load_calibration(args.calibration)
    # The gated frames MRC drew take MRC's scale, fitted on MRC's own rows; the fallback
    # frames share one scale over the methods with a fallback calibration.
    wanted = set(methods) | ({mrc_key} if "gated" in methods and mrc_key else set())
    pooling = [m for m in METHOD_KEYS if m + FALLBACK_SUFFIX in cals]
    if args.fallback_scale == "pooled" and wanted & set(pooling):
        wanted |= set(pooling)
    rows = [r for r in rows if r["method"] in wanted and not r["lost"] and np.isfinite(r["md_px"])]
    raw = raw_error(rows, cals, mrc_key)
    beyond = beyond_range(rows, cals, mrc_key)
    by_mrc = np.array([scale_key(r, cals, mrc_key) != r["method"] for r in rows], bool)
    judged = np.zeros(len(rows), bool) if args.flag_fallback else judged_fallback(rows, cals)
    families = list(dict.fromkeys(r["family"] for r in rows))
    pool = np.zeros(len(rows), bool)
    if args.fallback_scale == "pooled":
        pool = np.array([is_fallback(r) and r["method"] in pooling for r in rows], bool)
        pool &= np.isfinite(raw)

    def pooled(leave: str | None = None, source: str = "") -> ConformalScale | None:
        """The fallback frames' scale, every method's and family's rows but ``leave``'s."""
        return pooled_fallback_scale(rows, raw, pool, leave, source)

    table = []
    scales = {}
    for key in methods:
        sel = np.array(
            [j for j, r in enumerate(rows) if r["method"] == key and np.isfinite(raw[j])], int
        )
        if not sel.size:
            continue
        fam = np.array([rows[j]["family"] for j in sel])
        md = np.array([rows[j]["md_px"] for j in sel])
        tier = np.array([is_fallback(rows[j]) for j in sel])
        own = ~by_mrc[sel]  # the rows its own calibration's scale is fitted on
        scales[key] = fit_scales(
            raw[sel],
            md,
            fam,
            tier,
            own,
            f"benchmarks/bench_alarm.py (each family weighs the same), families "
            f"{', '.join(sorted(set(fam[own])))}: {int(own.sum())} frames"
            + (f" (the frames its MRC drew take {mrc_key}'s)" if (~own).any() else ""),
        )
        shared = pool[sel].any()
        if shared:
            scales[key] = (
                scales[key][0],
                pooled(
                    source=(
                        "benchmarks/bench_alarm.py, the fallback tiers' frames of "
                        f"{', '.join(sorted({rows[j]['method'] for j in np.flatnonzero(pool)}))} "
                        "(each method's family weighs the same)"
                    )
                ),
            )
        # MRC's scale (its own predictions', not its tiers') for the frames its MRC drew.
        mrc_sel = np.array(
            [
                j
                for j, r in enumerate(rows)
                if r["method"] == mrc_key and not is_fallback(r) and np.isfinite(raw[j])
            ],
            int,
        )
        mrc_sel = mrc_sel if (~own).any() else sel[:0]
        mrc_fam = np.array([rows[j]["family"] for j in mrc_sel])
        mrc_md = np.array([rows[j]["md_px"] for j in mrc_sel])
        for f in families:
            test = sel[fam == f]
            if not test.size:
                continue
            scale, back = fit_scales(raw[sel], md, fam, tier, own & (fam != f))
            if shared:
                back = pooled(f)
            mrc_scale = None
            if mrc_sel.size:
                mrc_scale = fit_conformal(
                    raw[mrc_sel][mrc_fam != f], mrc_md[mrc_fam != f], groups=mrc_fam[mrc_fam != f]
                )
            res = evaluate(
                [rows[j] for j in test],
                raw[test],
                scale,
                args.x_mm,
                args.p,
                args.hold,
                args.release,
                beyond[test],
                back,
                judged[test],
                mrc_scale,
                by_mrc[test],
            )
            table.append({"method": key, "family": f, **res})
    cols = list(table[0])
    print(" ".join(f"{c:>13}" for c in cols))
    for t in table:
        print(" ".join(f"{v:>13.3f}" if isinstance(v, float) else f"{v!s:>13}" for v in t.values()))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=cols)
        w.writeheader()
        for t in table:
            w.writerow({k: (round(v, 4) if isinstance(v, float) else v) for k, v in t.items()})
        _write_text(args.out, buf.getvalue())
    if args.write_calibration:
        write_scales(args.write_calibration, scales)
    print(f"wall {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
