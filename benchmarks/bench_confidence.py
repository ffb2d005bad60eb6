"""Cost of the expected error (:mod:`mrc.confidence`) next to the prediction it judges.

Side by side in one process, on the same frames: ``Compensator.predict`` alone and
``ConfidenceAssessor.assess`` of its prediction; medians over the live frames of a phantom
run, for each MRC preset and each baseline. The issue's target: the assessment adds at most
10% to a frame (robust preset). The static roadmap predicts nothing (a mask copy, well
under 0.1 ms), so its ratio is large whatever its estimate costs; read its milliseconds.

Run::

    .venv/bin/python benchmarks/bench_confidence.py [--seeds 0-1] [--repeat 3] \
        [--methods mrc/paper,mrc/robust,static,wssd,crd,gpr,dense]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mrc.confidence import ConfidenceAssessor
from mrc.config import MRCConfig
from mrc.phantom import make_phantom
from mrc.run import fit_method


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0-1")
    ap.add_argument("--repeat", type=int, default=3, help="passes over the live frames")
    ap.add_argument(
        "--methods",
        default="mrc/paper,mrc/robust,static,wssd,crd,gpr,dense",
        help="rows: mrc/<preset> or a baseline (run with the paper preset, as the suite)",
    )
    args = ap.parse_args(argv)
    a, _, b = args.seeds.partition("-")
    for row in args.methods.split(","):
        name, _, preset = row.partition("/")
        preset = preset or "paper"
        pred_ms, conf_ms = [], []
        for seed in range(int(a), int(b or a) + 1):
            ph = make_phantom(seed=seed, n_frames=60, n_contrast=14)
            comp = fit_method(
                name,
                ph.frames,
                reference=ph.reference,
                contrast_frames=ph.contrast_frames,
                mask=ph.reference_mask,
                config=MRCConfig.preset(preset),
                fov_mask=ph.fov_mask,
            )
            reference = ph.frames[ph.reference]
            assessor = ConfidenceAssessor(comp, name, reference_frame=reference)
            live = [i for i in range(60) if i not in ph.contrast_frames]
            for _ in range(args.repeat):
                for i in live:
                    t0 = time.perf_counter()
                    pred = comp.predict(ph.frames[i])
                    t1 = time.perf_counter()
                    assessor.assess(pred, ph.frames[i])
                    t2 = time.perf_counter()
                    pred_ms.append(1e3 * (t1 - t0))
                    conf_ms.append(1e3 * (t2 - t1))
        p, c = float(np.median(pred_ms)), float(np.median(conf_ms))
        print(
            f"{row:10s} predict {p:6.2f} ms  assess {c:5.2f} ms  added {100 * c / p:6.1f}%  "
            f"({len(pred_ms)} frames)",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
