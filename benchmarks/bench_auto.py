"""Quality of the automatic choices against the phantom's truth.

Run on demand::

    .venv/bin/python benchmarks/bench_auto.py --seeds 0-4

For every phantom (synthetic and realistic) it reports the contrast-phase accuracy
(share of frames labelled like the truth), its precision (detected frames that are truly
contrasted), the contrast level of the automatic reference, and the Dice of the automatic
vessel mask against the true reference mask, then medians over seeds.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from mrc import auto
from mrc.frames import parse_frame_range
from mrc.phantom import make_phantom


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-4")
    args = ap.parse_args()
    seeds = parse_frame_range(args.seeds, 10_000, name="--seeds")
    for realistic in (False, True):
        acc, prec, dice, level = [], [], [], []
        for seed in seeds:
            ph = make_phantom(seed=seed, realistic=realistic)
            t0 = time.perf_counter()
            phase = auto.detect_contrast_phase(ph.frames)
            t_phase = time.perf_counter() - t0
            truth, det = set(ph.contrast_frames), set(phase.frames)
            acc.append(np.mean([(i in truth) == (i in det) for i in range(ph.frames.shape[0])]))
            prec.append(len(det & truth) / len(det))
            ref = auto.pick_reference(ph.frames, phase.frames, energy=phase.energy)
            level.append(float(ph.contrast_level[ref]))
            t0 = time.perf_counter()
            resp = auto.vessel_response(
                ph.frames, ph.reference, ph.contrast_frames, fov_mask=ph.fov_mask
            )
            mask = auto.segment_vessels(resp)
            t_mask = time.perf_counter() - t0
            d = 2 * (mask & ph.reference_mask).sum() / (mask.sum() + ph.reference_mask.sum())
            dice.append(float(d))
            print(
                f"{'realistic' if realistic else 'synthetic'} seed {seed}: contrast accuracy "
                f"{acc[-1]:.3f} precision {prec[-1]:.2f} (frames {min(det)}-{max(det)} of "
                f"{min(truth)}-{max(truth)}), reference {ref} at contrast {level[-1]:.2f}, "
                f"mask Dice {d:.3f} ({resp.kind}), {t_phase:.1f} s + {t_mask:.2f} s"
            )
        print(
            f"{'realistic' if realistic else 'synthetic'} median: contrast accuracy "
            f"{statistics.median(acc):.3f}, precision {statistics.median(prec):.2f}, "
            f"reference contrast {statistics.median(level):.2f}, "
            f"mask Dice {statistics.median(dice):.3f}"
        )


if __name__ == "__main__":
    main()
