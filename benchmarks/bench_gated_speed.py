"""A gated live frame against an MRC live frame, timed side by side.

The gated method (``mrc.engine.gated``, robust preset, phase from the R waves) with its
defaults (the dense flow in the box around the tree, ``GatingConfig.flow_margin``, on frames
shrunk by ``GatingConfig.flow_scale`` 2), at full resolution (``flow_scale=1``,
``gated-fine``) and on the whole frame (``flow_margin=None, flow_scale=1``,
``gated-full``), and MRC (robust preset), are fitted on the same beating phantoms;
every live frame is then predicted by the four in turn, so that a change of the machine's
load falls on all alike. Prints the median milliseconds of each and its
ratio to MRC's (the cardiac issue's target: the gated frame within 1.2x MRC's).

Usage::

    python benchmarks/bench_gated_speed.py [--seeds 0 1 2] [--heart-rate 72]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from mrc._logs import engine_log_quiet
from mrc.config import MRCConfig
from mrc.engine.compensator import Compensator
from mrc.engine.gated import GatedCompensator, GatingConfig
from mrc.phantom import make_phantom

ROWS = ("mrc", "gated", "gated-fine", "gated-full")


def time_phantom(seed: int, heart_rate: float) -> dict[str, list[float]]:
    """Milliseconds of every live frame of one beating phantom, by row."""
    ph = make_phantom(seed=seed, heart_rate_bpm=heart_rate)
    cf = list(ph.contrast_frames)
    ref = cf.index(ph.reference)
    out: dict[str, list[float]] = {row: [] for row in ROWS}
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
        for i in (i for i in range(len(ph.frames)) if i not in cf):
            for row in ROWS:
                comp = fitted[row]
                t0 = time.perf_counter()
                if row == "mrc":
                    comp.predict(ph.frames[i])
                else:
                    comp.predict(ph.frames[i], phase=float(ph.cardiac_phase[i]))
                out[row].append((time.perf_counter() - t0) * 1e3)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--heart-rate", type=float, default=72.0)
    args = ap.parse_args(argv)
    ms: dict[str, list[float]] = {row: [] for row in ROWS}
    for seed in args.seeds:
        for row, values in time_phantom(seed, args.heart_rate).items():
            ms[row] += values
    base = float(np.median(ms["mrc"]))
    print(f"{len(ms['mrc'])} live frames of {len(args.seeds)} beating phantoms, interleaved")
    print("| row | median ms/frame | ratio to mrc |")
    print("|---|---|---|")
    for row in ROWS:
        med = float(np.median(ms[row]))
        print(f"| {row} | {med:.2f} | {med / base:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
