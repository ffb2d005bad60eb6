"""Time from "Run" to the first roadmap the app streams to its viewer, per stage.

Run on demand (not part of the tests)::

    .venv/bin/python benchmarks/bench_app_latency.py [--repeats 5] [--preset robust]
    .venv/bin/python benchmarks/bench_app_latency.py --input cine.dcm --repeats 3

Calls the app's own run function (:func:`mrc_viewer.app.live.run_live`) in this process,
as the Run button does, on the demo phantom (40 frames of 512x512, 14 contrasted) or on
``--input`` (any input the app loads, e.g. a real DICOM cine), and times, from the call:
the first bytes (blueprint, set-up), the end of learning (the reference and training
corners streamed), the first live frame's roadmap streamed, and the whole run. The run's
time is split by stage, measured by wrapping the functions that do each (in this process
only): **encoding** (the frames' JPEG/PNG encoding, ``RecordingLogger._image``),
**logging** (the rest of logging a frame and its predictions into the recording),
**streaming** (reading the recording's bytes for the viewer, ``LiveRecording.read``) and
**engine** (fit and prediction, ``RunLoop.fit`` and ``RunLoop.predict``). The acquisition
rate and the rate the app computes and streams are printed side by side. What the browser
adds (transfer, software rendering) is not counted here; the browser test
(tests/mrc_viewer/app/test_app_browser.py) writes its own wall times and the playback rate
to ``test-artifacts/app-browser-timings.json``. Medians over ``--repeats`` runs.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from mrc.inputs import build_config
from mrc.run import RunLoop
from mrc_viewer.app.live import LiveRecording, preview_recording, run_live
from mrc_viewer.app.loading import load_demo, load_input
from mrc_viewer.app.session import Session, new_session
from mrc_viewer.record.logger import RecordingLogger

STAGES = ("encoding_s", "logging_s", "streaming_s", "engine_s")


@contextmanager
def _stage_clocks(totals: dict[str, float]):
    """Wrap the functions of each stage so that their wall time adds up in ``totals``."""
    wrapped = [(RecordingLogger, "_image", "encoding_s"),
               (RecordingLogger, "log_frame", "logging_s"),
               (RecordingLogger, "log_prediction", "logging_s"),
               (LiveRecording, "read", "streaming_s"),
               (RunLoop, "fit", "engine_s"), (RunLoop, "predict", "engine_s")]
    originals = [(cls, name, getattr(cls, name)) for cls, name, _ in wrapped]
    depth = defaultdict(int)

    def timed(fn, stage):
        def call(*args, **kwargs):
            depth[stage] += 1
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                depth[stage] -= 1
                if not depth[stage]:  # log_frame encodes: counted once, as encoding
                    totals[stage] += time.perf_counter() - t
        return call

    def timed_iter(fn, stage):  # fit and predict are generators: time each step
        def call(*args, **kwargs):
            it = fn(*args, **kwargs)
            while True:
                t = time.perf_counter()
                try:
                    item = next(it)
                except StopIteration:
                    totals[stage] += time.perf_counter() - t
                    return
                totals[stage] += time.perf_counter() - t
                yield item
        return call

    try:
        for cls, name, stage in wrapped:
            fn = getattr(cls, name)
            setattr(cls, name, timed_iter(fn, stage) if name in ("fit", "predict")
                    else timed(fn, stage))
        yield
    finally:
        for cls, name, fn in originals:
            setattr(cls, name, fn)


def _one_run(session: Session, preset: str) -> dict[str, float]:
    first_live = min((i for i in range(session.n_frames) if i not in session.contrast_frames),
                     default=session.n_frames - 1)
    marks: dict[str, float] = {}
    totals: dict[str, float] = defaultdict(float)
    seen_live = False
    t0 = time.perf_counter()

    def progress(i: int, n: int) -> None:
        nonlocal seen_live
        if not seen_live and i - 1 >= first_live:
            seen_live = True
            marks.setdefault("first_live_computed_s", time.perf_counter() - t0)

    with _stage_clocks(totals):
        for chunk in run_live(session, "mrc", build_config(preset), on_progress=progress):
            now = time.perf_counter() - t0
            marks.setdefault("first_bytes_s", now)
            if seen_live and "first_roadmap_streamed_s" not in marks and chunk:
                marks["first_roadmap_streamed_s"] = now
    marks["run_s"] = time.perf_counter() - t0
    marks["learning_s"] = session.run.summary.methods[0].learning_time_s
    # encoding happens inside logging: logging is reported without it
    totals["logging_s"] = max(totals["logging_s"] - totals["encoding_s"], 0.0)
    marks.update({k: totals[k] for k in STAGES})
    marks["app_frames_per_s"] = session.n_frames / marks["run_s"]
    return marks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--preset", default="robust")
    parser.add_argument("--input", default=None, help="a sequence to load (default: the demo)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        s = new_session(tmp)
        t = time.perf_counter()
        if args.input:
            load_input(s, args.input)
        else:
            load_demo(s)
        load_s = time.perf_counter() - t
        list(preview_recording(s))
        runs = [_one_run(s, args.preset) for _ in range(args.repeats)]
    keys = runs[0].keys()
    med = {k: float(np.median([r[k] for r in runs if k in r])) for k in keys}
    rate = f"{s.fps:.1f} frames/s" if s.fps else "unknown"
    print(f"{s.seq.name}: {s.n_frames} frames of {s.seq.frames.shape[2]}x"
          f"{s.seq.frames.shape[1]} ({len(s.contrast_frames)} contrasted), acquisition {rate}, "
          f"preset {args.preset}, {args.repeats} runs, "
          f"{platform.processor() or platform.machine()}; load {load_s:.2f} s")
    for k in ("first_bytes_s", "learning_s", "first_live_computed_s",
              "first_roadmap_streamed_s", "run_s", *STAGES, "app_frames_per_s"):
        values = [r[k] for r in runs if k in r]
        if values:
            print(f"  {k:28s} median {med[k]:.3f}  (min {min(values):.3f}, "
                  f"max {max(values):.3f})")
    if args.json:
        Path(args.json).write_text(json.dumps({"median": med, "runs": runs}, indent=2))


if __name__ == "__main__":
    main()
