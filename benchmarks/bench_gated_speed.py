"""A gated live frame against an MRC live frame, timed side by side.

The gated method (``mrc.engine.gated``, robust preset, phase from the R waves) with its
defaults (the dense flow in the box around the tree, ``GatingConfig.flow_margin``, on frames
shrunk by ``GatingConfig.flow_scale`` 2), at full resolution (``flow_scale=1``,
``gated-fine``) and on the whole frame (``flow_margin=None, flow_scale=1``,
``gated-full``), and MRC (robust preset), are fitted on the same beating phantoms;
every live frame is then predicted by the four in turn (the order reversed every other
frame), so that a change of the machine's load falls on all alike. Prints the median
milliseconds of each, wall and CPU (the process's, OpenCV's threads included: the wall
time when the machine is loaded; more than it when OpenCV's threads find a free core, as
its tracking's then do and the dense flow's, here mostly serial, do not), and their ratio
to MRC's (the cardiac issue's target: the gated frame within 1.2x MRC's), then where each
frame's time goes (``Prediction.timings``: the tracking; MRC's model and the gated
method's library match and dense correction; the roadmap's warp). On a shared machine
the ratios move by several hundredths from run to run: compare code side by side in one
process.

Usage::

    python benchmarks/bench_gated_speed.py [--seeds 0 1 2] [--heart-rate 72] [--passes 1]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import cv2
import numpy as np

from mrc._logs import engine_log_quiet
from mrc.config import MRCConfig
from mrc.engine.compensator import Compensator
from mrc.engine.gated import GatedCompensator, GatingConfig
from mrc.phantom import make_phantom

ROWS = ("mrc", "gated", "gated-fine", "gated-full")
STAGES = ("track_ms", "predict_ms", "warp_ms")


def time_phantom(seed: int, heart_rate: float, passes: int = 1) -> dict[str, dict[str, list]]:
    """Wall and CPU milliseconds and stage timings of every live frame of one beating
    phantom, by row: ``{row: {"wall": [...], "cpu": [...], "track_ms": [...], ...}}``."""
    ph = make_phantom(seed=seed, heart_rate_bpm=heart_rate)
    cf = list(ph.contrast_frames)
    ref = cf.index(ph.reference)
    out: dict[str, dict[str, list]] = {
        row: {key: [] for key in ("wall", "cpu", *STAGES)} for row in ROWS
    }
    with engine_log_quiet(True):
        fitted = {
            "mrc": Compensator.fit(ph.frames[cf], ref, ph.reference_mask, MRCConfig.robust(),
                                   fov_mask=ph.fov_mask),
        }
        for row, gating in (("gated", GatingConfig()),
                            ("gated-fine", GatingConfig(flow_scale=1)),
                            ("gated-full", GatingConfig(flow_margin=None, flow_scale=1))):
            fitted[row] = GatedCompensator.fit(
                ph.frames[cf], ref, ph.reference_mask, MRCConfig.robust(),
                fov_mask=ph.fov_mask, frame_phase=ph.cardiac_phase[cf], gating=gating,
            )
        live = [i for i in range(len(ph.frames)) if i not in cf]
        for _ in range(passes):
            for comp in fitted.values():
                comp.reset_live_tracking()
            for n, i in enumerate(live):
                for row in ROWS if n % 2 == 0 else ROWS[::-1]:
                    comp = fitted[row]
                    t0, c0 = time.perf_counter(), time.process_time()
                    if row == "mrc":
                        pred = comp.predict(ph.frames[i])
                    else:
                        pred = comp.predict(ph.frames[i], phase=float(ph.cardiac_phase[i]))
                    out[row]["wall"].append((time.perf_counter() - t0) * 1e3)
                    out[row]["cpu"].append((time.process_time() - c0) * 1e3)
                    for key in STAGES:
                        out[row][key].append(getattr(pred.timings, key))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--heart-rate", type=float, default=72.0)
    ap.add_argument("--passes", type=int, default=1,
                    help="passes over each phantom's live frames (live tracking reset each)")
    args = ap.parse_args(argv)
    ms: dict[str, dict[str, list]] = {
        row: {key: [] for key in ("wall", "cpu", *STAGES)} for row in ROWS
    }
    for seed in args.seeds:
        for row, values in time_phantom(seed, args.heart_rate, args.passes).items():
            for key, v in values.items():
                ms[row][key] += v
    base = {key: float(np.median(ms["mrc"][key])) for key in ("wall", "cpu")}
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"{len(ms['mrc']['wall'])} live frames of {len(args.seeds)} beating phantoms, "
          f"interleaved; load average {load}, {cv2.getNumThreads()} OpenCV threads")
    print("| row | median ms/frame | ratio to mrc | median CPU ms/frame | CPU ratio to mrc |")
    print("|---|---|---|---|---|")
    for row in ROWS:
        wall, cpu = float(np.median(ms[row]["wall"])), float(np.median(ms[row]["cpu"]))
        print(f"| {row} | {wall:.2f} | {wall / base['wall']:.2f} | {cpu:.2f} | "
              f"{cpu / base['cpu']:.2f} |")
    print("\nmedian ms by stage (track; MRC's model or the library match and dense "
          "correction; warp)")
    print("| row | " + " | ".join(STAGES) + " |")
    print("|---" * (len(STAGES) + 1) + "|")
    for row in ROWS:
        print(f"| {row} | " + " | ".join(f"{np.median(ms[row][k]):.2f}" for k in STAGES) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
