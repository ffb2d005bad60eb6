"""Beating phantoms: the gated method against MRC, the dense baseline and the static roadmap.

Each phantom beats at ``--heart-rate`` on top of its breathing (``make_phantom(...,
heart_rate_bpm=...)``, exact truth). Every method runs on the robust preset over the same
frames; the gated method with the phantom's own R waves (as a file's R Wave
Pointer would give them), with them and ``GatingConfig(flow_scale=1)`` (``gated-fine``: the
dense flow at full resolution), ``GatingConfig(flow_margin=None, flow_scale=1)``
(``gated-full``: at full resolution on the whole frame, not only around the tree),
``GatingConfig(correction="mrc")`` (``gated-mrc``) or
``GatingConfig(own_vessels=True)`` (``gated-own``; the times of these four rows are the
predictions' own, ``Prediction.timings``), and with the phase estimated
from the images (``mrc.cardiac``). MD is
scored on the live frames against the true masks (mm); times are medians over live frames
on this machine (compare ratios measured side by side, not times across machines).
With ``--still-tissue`` the phantoms' texture breathes only and only the vessels and the
catheter beat (``make_phantom(beating_tissue=False)``).

Usage::

    python benchmarks/bench_cardiac.py [--seeds 0 1 2] [--heart-rate 72] [--realistic]
        [--still-tissue] [--csv docs/results/cardiac.csv]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from mrc._logs import engine_log_quiet
from mrc.cardiac import cardiac_phase
from mrc.config import MRCConfig
from mrc.engine.gated import GatedCompensator, GatingConfig
from mrc.io.paths import write_csv_atomic
from mrc.metrics import score_frame
from mrc.phantom import make_phantom
from mrc.run import RunLoop, RunResult

ROWS = ("gated", "gated-fine", "gated-full", "gated-own", "gated-mrc", "gated-image", "mrc",
        "dense", "static")
#: The rows that fit the gated method directly with their own GatingConfig.
GATINGS = {"gated-fine": GatingConfig(flow_scale=1),
           "gated-full": GatingConfig(flow_margin=None, flow_scale=1),
           "gated-mrc": GatingConfig(correction="mrc"),
           "gated-own": GatingConfig(own_vessels=True)}


def _gated_with(ph, gating: GatingConfig) -> dict:
    """The gated method with ``gating``, phase from the R waves: masks
    of the live frames (in order, warm-started as a run), ms a frame, learning s."""
    cf = list(ph.contrast_frames)
    with engine_log_quiet(True):
        g = GatedCompensator.fit(
            ph.frames[cf], cf.index(ph.reference), ph.reference_mask, MRCConfig.robust(),
            fov_mask=ph.fov_mask, frame_phase=ph.cardiac_phase[cf],
            gating=gating,
        )
        live = [i for i in range(len(ph.frames)) if i not in cf]
        preds = {i: g.predict(ph.frames[i], phase=float(ph.cardiac_phase[i])) for i in live}
    return {"live": live, "preds": preds, "learning_s": g.learning_time_s}


def robust_run(ph, method: str, phase: np.ndarray | None) -> RunResult:
    """``method`` on the robust preset over every frame of the phantom ``ph``, as a run
    (no alarm), with the cardiac phase ``phase`` (None: none)."""
    loop = RunLoop(
        ph.frames, reference=ph.reference, contrast_frames=ph.contrast_frames,
        mask=ph.reference_mask, methods=[method], config=MRCConfig.robust(),
        fov_mask=ph.fov_mask, pixel_spacing_mm=ph.pixel_spacing_mm, confidence=None,
        cardiac_phase=phase,
    )
    with engine_log_quiet(True):
        list(loop.fit())
        list(loop.predict())
    return loop.result(method)


def run_phantom(seed: int, heart_rate: float, realistic: bool,
                beating_tissue: bool = True) -> list[dict]:
    """Every row of one beating phantom."""
    ph = make_phantom(seed=seed, heart_rate_bpm=heart_rate, realistic=realistic,
                      beating_tissue=beating_tissue)
    image = cardiac_phase(ph.frames, mode="image", frame_time_ms=ph.frame_time_ms,
                          fov_mask=ph.fov_mask)
    out = []
    for row in ROWS:
        if row in GATINGS:
            r = _gated_with(ph, GATINGS[row])
            live, preds = r["live"], r["preds"]
            md = np.array([score_frame(ph.true_masks[i], preds[i].mask,
                                       pixel_spacing_mm=ph.pixel_spacing_mm).md for i in live])
            out.append({
                "seed": seed, "realistic": realistic, "heart_rate_bpm": heart_rate,
                "beating_tissue": beating_tissue, "row": row,
                "phase_source": "phantom r waves",
                "md_mean_mm": float(np.nanmean(md)), "md_median_mm": float(np.nanmedian(md)),
                "md_max_mm": float(np.nanmax(md)),
                "n_live": len(live), "n_lost": sum(preds[i].lost for i in live),
                "n_low_confidence": sum(preds[i].low_confidence for i in live),
                "ms_per_frame_median": float(np.median([preds[i].timings.total_ms
                                                        for i in live])),
                "learning_s": float(r["learning_s"]),
            })
            continue
        method = "gated" if row.startswith("gated") else row
        phase = (
            ph.cardiac_phase if row == "gated"
            else (image.phase if image.has_heartbeat else None) if row == "gated-image"
            else None
        )
        res = robust_run(ph, method, phase)
        live = res.live_frames
        md = np.array([
            score_frame(ph.true_masks[i], res.masks[i], pixel_spacing_mm=ph.pixel_spacing_mm).md
            for i in live
        ])
        out.append({
            "seed": seed, "realistic": realistic, "heart_rate_bpm": heart_rate,
            "beating_tissue": beating_tissue, "row": row,
            "phase_source": (
                "phantom r waves" if row == "gated"
                else image.source if row == "gated-image" else ""
            ),
            "md_mean_mm": float(np.nanmean(md)), "md_median_mm": float(np.nanmedian(md)),
            "md_max_mm": float(np.nanmax(md)),
            "n_live": len(live), "n_lost": int(res.lost[live].sum()),
            "n_low_confidence": int(res.low_confidence[live].sum()),
            "ms_per_frame_median": float(np.median(res.ms_per_frame[live])),
            "learning_s": float(res.learning_time_s),
        })
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--heart-rate", type=float, default=72.0)
    ap.add_argument("--realistic", action="store_true", help="real hepatic tree backgrounds")
    ap.add_argument("--still-tissue", action="store_true",
                    help="the texture breathes only; the vessels and catheter beat")
    ap.add_argument("--csv", type=Path, default=None, help="write the rows here")
    args = ap.parse_args(argv)
    rows = []
    t0 = time.perf_counter()
    for seed in args.seeds:
        rows += run_phantom(seed, args.heart_rate, args.realistic, not args.still_tissue)
    print(f"{len(args.seeds)} beating phantoms at {args.heart_rate:g} bpm "
          f"({'realistic' if args.realistic else 'synthetic'}"
          f"{', texture breathing only' if args.still_tissue else ''}), "
          f"{time.perf_counter() - t0:.0f} s")
    print("| row | mean MD (mm) | median MD | max MD | lost | low-confidence | ms/frame | "
          "learning (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for row in ROWS:
        sel = [r for r in rows if r["row"] == row]
        print(f"| {row} | {np.mean([r['md_mean_mm'] for r in sel]):.3f} | "
              f"{np.median([r['md_median_mm'] for r in sel]):.3f} | "
              f"{np.max([r['md_max_mm'] for r in sel]):.3f} | "
              f"{sum(r['n_lost'] for r in sel)}/{sum(r['n_live'] for r in sel)} | "
              f"{sum(r['n_low_confidence'] for r in sel)} | "
              f"{np.median([r['ms_per_frame_median'] for r in sel]):.1f} | "
              f"{np.median([r['learning_s'] for r in sel]):.2f} |")
    if args.csv:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        write_csv_atomic(args.csv, list(rows[0]), rows)
        print(f"wrote {args.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
