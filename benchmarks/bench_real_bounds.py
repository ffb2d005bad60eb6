"""How close to a real run's segmented vessels any roadmap can come: hindsight bounds.

``mrc evaluate-real`` scores each roadmap against the automatic segmentation of each test
frame. Part of that distance is motion, which compensation can remove; part is what the
test frames' segmentations hold that no roadmap of the training frames holds (branches that
fill later, the segmentation's own noise), which no motion removes. This benchmark measures
the second part: it takes ``evaluate_real``'s split, truth and reference mask and prints the
mean MD and MD back (px, or mm with a pixel spacing) of roadmaps chosen **with hindsight**,
knowing each test frame's segmentation:

- ``static``: the reference mask, unmoved (the yardstick).
- ``best shift``: the reference mask translated, per test frame, by the integer shift
  (within ``--max-shift`` px) that minimises that frame's MD: the best any rigid motion of
  the roadmap can do.
- ``best library frame``: the gated method's library roadmaps (the reference mask carried
  to each training frame by the contrast-phase tracks,
  :class:`mrc.engine.gated.RoadmapLibrary`), the best one per test frame, unmoved.
- ``best own segmentation``: each training frame's own automatic segmentation (the same
  segmentation as the truth), the best one per test frame: a library of the training
  frames' own vessels, picked knowing the answer.
- ``phase-matched own segmentation``: the own segmentation of the training frame nearest
  in cardiac phase (what such a library picks by ECG, without hindsight); only with a
  heartbeat.

A method's row in ``mrc evaluate-real`` above the ``best shift`` and ``best library frame``
bounds is limited by the roadmap's content, not its motion. A row's MD divided by
``static``'s is the ratio ``evaluate-real`` prints.

Usage::

    python benchmarks/bench_real_bounds.py INPUT [--max-shift 30] [--csv OUT.csv]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy import ndimage

from mrc._logs import engine_log_quiet
from mrc.cardiac import cardiac_phase
from mrc.config import MRCConfig
from mrc.engine.gated import GatedCompensator, GatingConfig
from mrc.errors import InputError
from mrc.experiments.real import evaluate_real
from mrc.inputs import resolve_field_of_view, segment_frame
from mrc.io import load_sequence
from mrc.io.paths import write_csv_atomic
from mrc.metrics import centerline

ROWS = ("static", "best shift", "best library frame", "best own segmentation",
        "phase-matched own segmentation")


class _Truth:
    """One test frame's segmented centerline and its distance map (for MD back)."""

    def __init__(self, mask: np.ndarray) -> None:
        self.cl = centerline(mask)
        self.points = np.argwhere(self.cl)  # (n, 2) row, col
        self.dist = ndimage.distance_transform_edt(~self.cl)


def _md_pair(pred_cl: np.ndarray, truth: _Truth) -> tuple[float, float]:
    """MD (truth -> roadmap) and MD back (roadmap -> truth) of one roadmap centerline, px."""
    if not pred_cl.any():
        return float("nan"), float("nan")
    d = ndimage.distance_transform_edt(~pred_cl)
    return float(d[truth.cl].mean()), float(truth.dist[pred_cl].mean())


def _shifted_md(cl_dist: np.ndarray, cl_points: np.ndarray, truth: _Truth, dy: int, dx: int,
                pad: int) -> tuple[float, float]:
    """MD and MD back of the roadmap centerline moved by ``(dy, dx)``: the roadmap's distance
    map (padded by ``pad``) read at the truth's points minus the shift, and the truth's at
    the roadmap's points plus it (points that leave the image are left out)."""
    h, w = truth.dist.shape
    md = float(cl_dist[truth.points[:, 0] - dy + pad, truth.points[:, 1] - dx + pad].mean())
    p = cl_points + np.array([dy, dx])
    inside = (p[:, 0] >= 0) & (p[:, 0] < h) & (p[:, 1] >= 0) & (p[:, 1] < w)
    back = float(truth.dist[p[inside, 0], p[inside, 1]].mean()) if inside.any() else np.nan
    return md, back


def best_shift(mask: np.ndarray, truth: _Truth, max_shift: int) -> tuple[float, float, tuple]:
    """The integer shift within ``max_shift`` px minimising MD: coarse grid, then refined."""
    cl = centerline(mask)
    pad = max_shift + 2
    cl_dist = ndimage.distance_transform_edt(~np.pad(cl, pad))
    points = np.argwhere(cl)
    best = (np.inf, np.nan, (0, 0))

    def look(shifts):
        nonlocal best
        for dy, dx in shifts:
            if max(abs(dy), abs(dx)) > max_shift:
                continue
            md, back = _shifted_md(cl_dist, points, truth, dy, dx, pad)
            if md < best[0]:
                best = (md, back, (dy, dx))

    step = 3
    look([(dy, dx) for dy in range(-max_shift, max_shift + 1, step)
          for dx in range(-max_shift, max_shift + 1, step)])
    y0, x0 = best[2]
    look([(y0 + dy, x0 + dx) for dy in range(-step, step + 1) for dx in range(-step, step + 1)])
    return best


def measure(path: str, max_shift: int) -> tuple[dict[str, list[tuple[float, float]]], dict]:
    """Every row's (MD, MD back) per scored test frame, px; and the split."""
    seq = load_sequence(path)
    frames = np.asarray(seq.frames)
    with engine_log_quiet(True):
        ev = evaluate_real(seq, methods="static")
    fov, _ = resolve_field_of_view(frames, getattr(seq, "fov_mask", None))
    contrasted = sorted(set(ev.phase) | set(ev.train) | set(ev.test))
    truths = {k: _Truth(m) for k, m in zip(ev.scored, ev.truth_masks, strict=True)}
    ref_mask = ev.reference_mask
    train = list(ev.train)

    own: dict[int, np.ndarray] = {}
    for j in train:
        try:
            own[j] = centerline(segment_frame(frames, j, contrasted, fov_mask=fov)[0])
        except InputError:  # no vessel segmented in that frame: left out
            continue
    heart = cardiac_phase(seq, mode="auto", fov_mask=fov)
    phase = heart.phase if heart.has_heartbeat else None
    with engine_log_quiet(True):
        g = GatedCompensator.fit(
            frames[train], train.index(ev.reference), ref_mask, MRCConfig.robust(),
            fov_mask=fov, frame_phase=None if phase is None else phase[train],
            gating=GatingConfig(mrc_share=None),
        )
    lib_cl = [centerline(g._map(j, g.library.vascular_flows[j].astype(np.float32)))
              for j in range(len(train))]
    ref_cl = centerline(ref_mask)

    rows: dict[str, list[tuple[float, float]]] = {r: [] for r in ROWS}
    for k, truth in truths.items():
        rows["static"].append(_md_pair(ref_cl, truth))
        md, back, _ = best_shift(ref_mask, truth, max_shift)
        rows["best shift"].append((md, back))
        rows["best library frame"].append(
            min((_md_pair(c, truth) for c in lib_cl), key=lambda x: x[0]))
        pairs = {j: _md_pair(c, truth) for j, c in own.items()}
        rows["best own segmentation"].append(min(pairs.values(), key=lambda x: x[0]))
        if phase is not None and own:
            d = np.abs(phase[list(own)] - phase[k]) % 1.0
            j = list(own)[int(np.argmin(np.minimum(d, 1.0 - d)))]
            rows["phase-matched own segmentation"].append(pairs[j])
    split = {"train": f"{train[0]}-{train[-1]}", "reference": ev.reference,
             "test": f"{ev.scored[0]}-{ev.scored[-1]}", "n_scored": len(ev.scored),
             "heartbeat": heart.note}
    return rows, split


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input", help="a real run (DICOM file or folder, video, images)")
    ap.add_argument("--max-shift", type=int, default=30, help="largest shift searched (px)")
    ap.add_argument("--csv", default=None, help="write the table as CSV")
    args = ap.parse_args(argv)
    rows, split = measure(args.input, args.max_shift)
    static = float(np.nanmean([m for m, _ in rows["static"]]))
    print(f"{Path(args.input).name}: train {split['train']} (reference {split['reference']}), "
          f"test {split['test']} ({split['n_scored']} scored); {split['heartbeat']}")
    print("| roadmap (chosen with hindsight but static) | MD | MD / static | MD back |")
    print("|---|---|---|---|")
    out = []
    for row in ROWS:
        if not rows[row]:
            continue
        md = float(np.nanmean([m for m, _ in rows[row]]))
        back = float(np.nanmean([b for _, b in rows[row]]))
        print(f"| {row} | {md:.2f} | {md / static:.2f} | {back:.2f} |")
        out.append({"input": Path(args.input).name, "row": row, "md_mean": round(md, 4),
                    "md_ratio_to_static": round(md / static, 4), "md_back_mean": round(back, 4),
                    "n_scored": len(rows[row])})
    if args.csv:
        write_csv_atomic(args.csv, list(out[0]), out)
        print(f"wrote {args.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
