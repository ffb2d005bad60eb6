"""Where MRC's model explains the beating tree: the share it predicts, and who draws better.

For each beating phantom (``make_phantom(..., heart_rate_bpm=...)``, exact truth) the gated
method is fitted with the library always drawing (``GatingConfig(mrc_share=None)``), and
MRC on its own (robust preset); both predict every live frame. Prints, per phantom, the share
of the tree's vascular corners that MRC's model predicts (:attr:`GatedCompensator.mrc_share`),
both mean MDs (mm) and which of the two the default ``GatingConfig.mrc_share`` picks: the
table behind that default (docs/CARDIAC.md, "MRC first where its model holds").

Usage::

    python benchmarks/bench_mrc_share.py [--seeds 0 1 2] [--heart-rates 72] [--realistic]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from mrc._logs import engine_log_quiet
from mrc.config import MRCConfig
from mrc.engine.compensator import Compensator
from mrc.engine.gated import GatedCompensator, GatingConfig
from mrc.metrics import score_frame
from mrc.phantom import make_phantom


def _md(ph, predict, live: list[int]) -> float:
    return float(np.nanmean([
        score_frame(ph.true_masks[i], predict(i).mask, pixel_spacing_mm=ph.pixel_spacing_mm).md
        for i in live
    ]))


def measure(seed: int, heart_rate: float, realistic: bool) -> dict:
    """Share, the library's MD and MRC's MD on one beating phantom."""
    ph = make_phantom(seed=seed, heart_rate_bpm=heart_rate, realistic=realistic)
    cf = list(ph.contrast_frames)
    ref = cf.index(ph.reference)
    live = [i for i in range(len(ph.frames)) if i not in cf]
    with engine_log_quiet(True):
        lib = GatedCompensator.fit(
            ph.frames[cf], ref, ph.reference_mask, MRCConfig.robust(), fov_mask=ph.fov_mask,
            frame_phase=ph.cardiac_phase[cf], gating=GatingConfig(mrc_share=None),
        )
        md_lib = _md(ph, lambda i: lib.predict(ph.frames[i], phase=float(ph.cardiac_phase[i])),
                     live)
        mrc = Compensator.fit(ph.frames[cf], ref, ph.reference_mask, MRCConfig.robust(),
                              fov_mask=ph.fov_mask)
        md_mrc = _md(ph, lambda i: mrc.predict(ph.frames[i]), live)
    return {"share": lib.mrc_share, "library": md_lib, "mrc": md_mrc}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--heart-rates", type=float, nargs="+", default=[72.0])
    ap.add_argument("--realistic", action="store_true", help="real hepatic tree backgrounds")
    args = ap.parse_args(argv)
    limit = GatingConfig().mrc_share
    print(f"{'realistic' if args.realistic else 'synthetic'} beating phantoms; default "
          f"GatingConfig.mrc_share {limit:g}")
    print("| seed | bpm | MRC predicts | library MD (mm) | MRC MD (mm) | better | default draws |")
    print("|---|---|---|---|---|---|---|")
    for rate in args.heart_rates:
        for seed in args.seeds:
            r = measure(seed, rate, args.realistic)
            better = "MRC" if r["mrc"] < r["library"] else "library"
            picked = "MRC" if r["share"] >= limit else "library"
            print(f"| {seed} | {rate:g} | {r['share']:.0%} | {r['library']:.3f} | "
                  f"{r['mrc']:.3f} | {better} | {picked} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
