"""What ``--method auto`` risks on breathing-only runs: a false beat from the images.

``auto`` gates on a heartbeat estimated from the images (``mrc.methods.GATED_HEARTBEATS``).
On breathing-only phantoms (synthetic and realistic, exact truth) this prints whether the
image estimate finds a beat (it should not), and the MD of MRC (what ``auto`` uses there)
against the gated method without a phase and with a false beat of 6 frames (what a false
estimate would give it), all on the robust preset over the live frames.

Usage::

    python benchmarks/bench_auto_choice.py [--seeds 0 1 2]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from bench_cardiac import robust_run  # benchmarks/, beside this script

from mrc._logs import engine_log_quiet
from mrc.cardiac import cardiac_phase
from mrc.metrics import score_frame
from mrc.phantom import make_phantom

#: (row, method, whether it gets the false beat)
ROWS = (("mrc", "mrc", False), ("gated, no phase", "gated", False),
        ("gated, a false beat", "gated", True))


def _md(ph, method: str, phase: np.ndarray | None) -> list[float]:
    res = robust_run(ph, method, phase)
    return [score_frame(ph.true_masks[i], res.masks[i],
                        pixel_spacing_mm=ph.pixel_spacing_mm).md for i in res.live_frames]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args(argv)
    print("| backgrounds | beats found by the images | " + " | ".join(
        f"{row}: mean MD (mm)" for row, _, _ in ROWS) + " |")
    print("|---|---|" + "---|" * len(ROWS))
    for realistic in (False, True):
        found, md = 0, {row: [] for row, _, _ in ROWS}
        for seed in args.seeds:
            ph = make_phantom(seed=seed, realistic=realistic)
            with engine_log_quiet(True):
                heart = cardiac_phase(ph.frames, mode="image", frame_time_ms=ph.frame_time_ms,
                                      fov_mask=ph.fov_mask)
            found += bool(heart.has_heartbeat)
            false_beat = (np.arange(len(ph.frames)) / 6.0) % 1.0
            for row, method, beat in ROWS:
                md[row] += _md(ph, method, false_beat if beat else None)
        print(f"| {'realistic' if realistic else 'synthetic'} | {found} of {len(args.seeds)} | "
              + " | ".join(f"{np.nanmean(md[row]):.3f}" for row, _, _ in ROWS) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
