"""Time from "Run" to the first roadmap the app streams to its viewer (the demo phantom).

Run on demand (not part of the tests)::

    .venv/bin/python benchmarks/bench_app_latency.py [--repeats 5] [--preset robust]

Calls the app's own run function (:func:`mrc_viewer.app_session.run_live`) in this process,
as the Run button does, on the demo phantom (40 frames of 512x512, 14 contrasted), and
times, from the call: the first bytes (blueprint, set-up), the end of learning (the
reference and training corners streamed), the first live frame's roadmap streamed, and the
whole run. What the browser adds (transfer, software rendering) is not counted here; the
browser test (tests/mrc_viewer/app/test_app_browser.py) writes its own wall times and the playback rate
to ``test-artifacts/app-browser-timings.json``. Medians over ``--repeats`` runs.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from mrc.inputs import build_config
from mrc_viewer.app.live import preview_recording, run_live
from mrc_viewer.app.loading import load_demo
from mrc_viewer.app.session import Session, new_session


def _one_run(session: Session, preset: str) -> dict[str, float]:
    first_live = min(i for i in range(session.n_frames) if i not in session.contrast_frames)
    marks: dict[str, float] = {}
    seen_live = False
    t0 = time.perf_counter()

    def progress(i: int, n: int) -> None:
        nonlocal seen_live
        if not seen_live and i - 1 >= first_live:
            seen_live = True
            marks.setdefault("first_live_computed_s", time.perf_counter() - t0)

    for chunk in run_live(session, "mrc", build_config(preset), on_progress=progress):
        now = time.perf_counter() - t0
        marks.setdefault("first_bytes_s", now)
        if seen_live and "first_roadmap_streamed_s" not in marks and chunk:
            marks["first_roadmap_streamed_s"] = now
    marks["run_s"] = time.perf_counter() - t0
    marks["learning_s"] = session.run.summary.methods[0].learning_time_s
    return marks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--preset", default="robust")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        s = new_session(tmp)
        t = time.perf_counter()
        load_demo(s)
        load_s = time.perf_counter() - t
        list(preview_recording(s))
        runs = [_one_run(s, args.preset) for _ in range(args.repeats)]
    keys = runs[0].keys()
    med = {k: float(np.median([r[k] for r in runs])) for k in keys}
    print(f"demo phantom {s.n_frames} frames, preset {args.preset}, {args.repeats} runs, "
          f"{platform.processor() or platform.machine()}; load {load_s:.2f} s")
    for k in ("first_bytes_s", "learning_s", "first_live_computed_s",
              "first_roadmap_streamed_s", "run_s"):
        print(f"  {k:28s} median {med[k]:.3f} s  (min {min(r[k] for r in runs):.3f}, "
              f"max {max(r[k] for r in runs):.3f})")
    if args.json:
        Path(args.json).write_text(json.dumps({"median": med, "runs": runs}, indent=2))


if __name__ == "__main__":
    main()
