"""The image estimate of the cardiac phase (``mrc.cardiac``, ``mode="image"``) against the truth.

Beating phantoms (synthetic and realistic, ``make_phantom(seed=..., heart_rate_bpm=...)``):
the estimated period against the true mean R-R interval (``r_wave_frames``). Breathing-only
phantoms: a heartbeat must not be reported. The shared right-coronary run (when
``../shared/data`` holds it): the period against the R Wave Pointer's median (28.5 frames)
and each pointer R wave's distance to the nearest image landmark, in frames.

Usage::

    python benchmarks/bench_cardiac_phase.py [--seeds 0 1 2] [--rates 60 72 90 100]
        [--breathing-seeds 0 1 2 3 4] [--csv docs/results/cardiac_phase.csv]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from mrc.cardiac import cardiac_phase
from mrc.io.paths import write_csv_atomic
from mrc.phantom import make_phantom

RCA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "xa-rca-fodicom" / (
    "HasFragmentSequence.dcm")


def _row(kind: str, seed: object, bpm: object, true_period: float, cp, secs: float,
         r_error: float = float("nan")) -> dict:
    err = (cp.period_frames - true_period) / true_period if np.isfinite(true_period) else np.nan
    return {"case": kind, "seed": seed, "heart_rate_bpm": bpm, "true_period": true_period,
            "source": cp.source, "period": cp.period_frames, "period_error": err,
            "r_wave_error_frames": r_error, "seconds": secs, "note": cp.note}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--rates", type=float, nargs="+", default=[60.0, 72.0, 90.0, 100.0])
    ap.add_argument("--breathing-seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--csv", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = []
    for realistic in (False, True):
        kind = "realistic" if realistic else "synthetic"
        for seed in args.seeds:
            for bpm in args.rates:
                ph = make_phantom(seed=seed, heart_rate_bpm=bpm, realistic=realistic)
                r = np.asarray(ph.r_wave_frames, float)
                t0 = time.perf_counter()
                cp = cardiac_phase(ph.frames, mode="image", frame_time_ms=ph.frame_time_ms,
                                   fov_mask=ph.fov_mask)
                rows.append(_row(f"beating {kind}", seed, bpm, (r[-1] - r[0]) / (r.size - 1),
                                 cp, time.perf_counter() - t0))
                print(rows[-1]["case"], seed, bpm, f"{rows[-1]['period_error']:+.1%}",
                      cp.source, flush=True)
        for seed in args.breathing_seeds:
            ph = make_phantom(seed=seed, realistic=realistic)
            t0 = time.perf_counter()
            cp = cardiac_phase(ph.frames, mode="image", frame_time_ms=ph.frame_time_ms,
                               fov_mask=ph.fov_mask)
            rows.append(_row(f"breathing {kind}", seed, "", np.nan, cp,
                             time.perf_counter() - t0))
            print(rows[-1]["case"], seed, cp.source, flush=True)
    if RCA.exists():
        from mrc.io import load_sequence

        seq = load_sequence(RCA)
        pointer = np.asarray(seq.metadata["r_wave_frames"], float)
        t0 = time.perf_counter()
        cp = cardiac_phase(seq, mode="image")
        secs = time.perf_counter() - t0
        lm = np.asarray(cp.r_waves, float)
        errs = [float(lm[np.argmin(np.abs(lm - p))] - p) for p in pointer] if lm.size else []
        rows.append(_row("rca", "", "", float(np.median(np.diff(pointer))), cp, secs,
                         float(np.mean(np.abs(errs))) if errs else np.nan))
        print("rca landmarks", np.round(lm, 1).tolist(), "pointer", pointer.tolist(),
              "signed errors", np.round(errs, 1).tolist())
    print("| case | runs | heartbeat found | period error (median, worst) | s/run |")
    print("|---|---|---|---|---|")
    for case in dict.fromkeys(r["case"] for r in rows):
        sel = [r for r in rows if r["case"] == case]
        found = sum(r["source"] == "image" for r in sel)
        errs = [abs(r["period_error"]) for r in sel if np.isfinite(r["period_error"])]
        err = f"{np.median(errs):.1%}, {max(errs):.1%}" if errs else "-"
        print(f"| {case} | {len(sel)} | {found} | {err} | "
              f"{np.median([r['seconds'] for r in sel]):.2f} |")
    rca = [r for r in rows if r["case"] == "rca"]
    if rca:
        print(f"RCA: period {rca[0]['period']:.1f} frames against 28.5, R waves "
              f"{rca[0]['r_wave_error_frames']:.1f} frames from the pointer's (mean |error|)")
    if args.csv:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        write_csv_atomic(args.csv, list(rows[0]), rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
