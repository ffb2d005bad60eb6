"""Time from "Run" to the first roadmap the app streams to its viewer, per stage.

Run on demand (not part of the tests)::

    .venv/bin/python benchmarks/bench_app_latency.py [--repeats 5] [--preset robust]
    .venv/bin/python benchmarks/bench_app_latency.py --input cine.dcm --repeats 3
    .venv/bin/python benchmarks/bench_app_latency.py --method mrc   # a method by name

Calls the app's own run function as the Run button does
(:func:`mrc_viewer.app.live.run_detached`: the run in a thread of its own, its bytes handed
to the page's stream), with the page's default method (``auto``: gated when the run beats,
else MRC), in this process, on the demo phantom (40 frames of 512x512, 14 contrasted) or on
``--input`` (any input the app loads, e.g. a real DICOM cine), and times, from the call:
the first bytes (blueprint, set-up), the end of learning, the first live frame's roadmap
computed and streamed (the bytes that hold it reach the page's stream), and the whole run.
The run's time is split by stage, measured by wrapping the functions that do each (in this
process only): **encoding** (the frames' JPEG/PNG encoding, ``RecordingLogger._image``),
**logging** (the rest of logging a frame and its predictions into the recording),
**streaming** (reading the recording's bytes for the viewer, ``LiveRecording.read``),
**run thread** (the time the bytes wait between the run's thread and the page's stream,
summed over the chunks, and the longest wait) and **engine** (fit and prediction,
``RunLoop.fit`` and ``RunLoop.predict``). Then what the viewer gets per frame: the bytes
streamed per live frame (median), the log calls per frame (one entity each) and the rate the
app computes and streams, beside the acquisition rate, and the rate the stream would allow
at that many bytes per frame (``stream_frames_per_s``: frames per second of the stream's
own time, encoding, logging and reading). What the browser adds (transfer, decoding,
software rendering) is not counted here; the browser test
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
import rerun as rr

import mrc_viewer.app.live as live_module
from mrc.inputs import build_config
from mrc.methods import AUTO_METHOD
from mrc.run import RunLoop
from mrc_viewer.app.live import LiveRecording, preview_recording, run_detached
from mrc_viewer.app.loading import load_demo, load_input
from mrc_viewer.app.session import Session, new_session
from mrc_viewer.record.logger import RecordingLogger

STAGES = ("encoding_s", "logging_s", "streaming_s", "run_thread_s", "engine_s")


@contextmanager
def _stage_clocks(totals: dict[str, float], counts: dict[str, int]):
    """Wrap the functions of each stage so that their wall time adds up in ``totals``, and
    count the log calls made while a frame is logged (``counts["frame_logs"]``)."""
    wrapped = [(RecordingLogger, "_image", "encoding_s"),
               (RecordingLogger, "log_frame", "logging_s"),
               (RecordingLogger, "log_prediction", "logging_s"),
               (LiveRecording, "read", "streaming_s"),
               (RunLoop, "fit", "engine_s"), (RunLoop, "predict", "engine_s")]
    originals = [(cls, name, getattr(cls, name)) for cls, name, _ in wrapped]
    original_log = rr.RecordingStream.log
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

    def counted_log(self, *args, **kwargs):
        if depth["logging_s"]:
            counts["frame_logs"] += 1
        return original_log(self, *args, **kwargs)

    try:
        for cls, name, stage in wrapped:
            fn = getattr(cls, name)
            setattr(cls, name, timed_iter(fn, stage) if name in ("fit", "predict")
                    else timed(fn, stage))
        rr.RecordingStream.log = counted_log
        yield
    finally:
        rr.RecordingStream.log = original_log
        for cls, name, fn in originals:
            setattr(cls, name, fn)


@contextmanager
def _stamped_chunks(stamps: dict[int, float]):
    """Stamp each chunk the run's thread yields (``run_live`` as ``run_detached`` calls
    it) with the time it was made, keyed by ``id``: the page's side takes the wait."""
    original = live_module.run_live

    def stamped(*args, **kwargs):
        for chunk in original(*args, **kwargs):
            stamps[id(chunk)] = time.perf_counter()
            yield chunk

    live_module.run_live = stamped
    try:
        yield
    finally:
        live_module.run_live = original


@contextmanager
def _first_live_clocks(live: set[int], marks: dict[str, float], t0: float):
    """Note when the first live frame is predicted (``first_live_computed_s``) and when
    its logging ends (``first_live_logged``, a ``perf_counter`` time), whatever the order
    the recorder logs frames in."""
    predict, log_prediction = RunLoop.predict, RecordingLogger.log_prediction

    def predict_noted(self, *args, **kwargs):
        for i, preds in predict(self, *args, **kwargs):
            if i in live:
                marks.setdefault("first_live_computed_s", time.perf_counter() - t0)
            yield i, preds

    def log_noted(self, method, frame, *args, **kwargs):
        out = log_prediction(self, method, frame, *args, **kwargs)
        if frame in live:
            marks.setdefault("first_live_logged", time.perf_counter())
        return out

    RunLoop.predict, RecordingLogger.log_prediction = predict_noted, log_noted
    try:
        yield
    finally:
        RunLoop.predict, RecordingLogger.log_prediction = predict, log_prediction


def _one_run(session: Session, method: str, preset: str) -> dict[str, float]:
    live = set(range(session.n_frames)) - set(session.contrast_frames)
    marks: dict[str, float] = {}
    totals: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    stamps: dict[int, float] = {}
    waits: list[float] = []
    frame_bytes: list[int] = []
    fitted = False
    t0 = time.perf_counter()

    def progress(i: int, n: int) -> None:
        nonlocal fitted
        fitted = fitted or i > 0

    with (_stage_clocks(totals, counts), _stamped_chunks(stamps),
          _first_live_clocks(live, marks, t0)):
        for chunk in run_detached(session, method, build_config(preset), on_progress=progress):
            now = time.perf_counter()
            made = stamps.pop(id(chunk), now)
            waits.append(now - made)
            marks.setdefault("first_bytes_s", now - t0)
            if fitted:
                frame_bytes.append(len(chunk))
            if (chunk and "first_roadmap_streamed_s" not in marks
                    and made >= marks.get("first_live_logged", float("inf"))):
                marks["first_roadmap_streamed_s"] = now - t0
    marks.pop("first_live_logged", None)
    marks["run_s"] = time.perf_counter() - t0
    marks["learning_s"] = session.run.summary.methods[0].learning_time_s
    # encoding happens inside logging: logging is reported without it
    totals["logging_s"] = max(totals["logging_s"] - totals["encoding_s"], 0.0)
    totals["run_thread_s"] = float(np.sum(waits))
    marks.update({k: totals[k] for k in STAGES})
    marks["run_thread_max_wait_s"] = float(np.max(waits))
    marks["app_frames_per_s"] = session.n_frames / marks["run_s"]
    marks["streamed_mb"] = session.run.n_bytes / 1e6
    marks["kb_per_frame"] = float(np.median(frame_bytes)) / 1e3 if frame_bytes else 0.0
    marks["log_calls_per_frame"] = counts["frame_logs"] / session.n_frames
    stream_s = totals["encoding_s"] + totals["logging_s"] + totals["streaming_s"]
    marks["stream_frames_per_s"] = session.n_frames / max(stream_s, 1e-9)
    return marks


REPORTED = ("first_bytes_s", "learning_s", "first_live_computed_s", "first_roadmap_streamed_s",
            "run_s", *STAGES, "run_thread_max_wait_s", "app_frames_per_s", "streamed_mb",
            "kb_per_frame", "log_calls_per_frame", "stream_frames_per_s")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--preset", default="robust")
    parser.add_argument("--method", default=AUTO_METHOD,
                        help="the method drop-down's value (default: auto, as on the page)")
    parser.add_argument("--input", default=None, help="a sequence to load (default: the demo)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        s = new_session(tmp)
        t = time.perf_counter()
        if args.input:
            load_input(s, args.input)
        else:
            load_demo(s)
        load_s = time.perf_counter() - t
        list(preview_recording(s))
        runs = [_one_run(s, args.method, args.preset) for _ in range(args.repeats)]
        ran = s.run.method
    med = {k: float(np.median([r[k] for r in runs if k in r])) for k in runs[0]}
    rate = f"{s.fps:.1f} frames/s" if s.fps else "unknown"
    print(f"{s.seq.name}: {s.n_frames} frames of {s.seq.frames.shape[2]}x"
          f"{s.seq.frames.shape[1]} ({len(s.contrast_frames)} contrasted), acquisition {rate}, "
          f"method {args.method} (ran {ran}), preset {args.preset}, {args.repeats} runs, "
          f"{platform.processor() or platform.machine()}; load {load_s:.2f} s")
    for k in REPORTED:
        values = [r[k] for r in runs if k in r]
        if values:
            print(f"  {k:28s} median {med[k]:.3f}  (min {min(values):.3f}, "
                  f"max {max(values):.3f})")
    if args.json:
        Path(args.json).write_text(json.dumps({"median": med, "runs": runs, "method": ran,
                                               "acquisition_fps": s.fps}, indent=2))


if __name__ == "__main__":
    main()
