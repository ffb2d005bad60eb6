"""Time from "Run" to the first roadmap the app streams to its viewer, per stage.

Run on demand (not part of the tests)::

    .venv/bin/python benchmarks/bench_app_latency.py [--repeats 5] [--preset robust]
    .venv/bin/python benchmarks/bench_app_latency.py --input cine.dcm --repeats 3
    .venv/bin/python benchmarks/bench_app_latency.py --method mrc   # a method by name
    .venv/bin/python benchmarks/bench_app_latency.py --repeats 1 --browser  # and the page

Calls the app's own run function as the Run button does
(:func:`mrc_viewer.app.live.run_detached`: the run in a thread of its own, its bytes handed
to the page's stream), with the page's default method (``auto``: gated when the run beats,
else MRC), in this process, on the demo phantom (40 frames of 512x512, 14 contrasted) or on
``--input`` (any input the app loads, e.g. a real DICOM cine), and times, from the call:
the first bytes (blueprint, set-up), the end of learning, the first live frame's roadmap
computed and streamed (the bytes that hold it reach the page's stream), and the whole run.
The run's time is split by stage, measured by wrapping the functions that do each (in this
process only): **encoding** (the live frames' image encoding, ``RecordingLogger._image``),
**logging** (the rest of logging a frame and its predictions into the recording),
**streaming** (reading the recording's bytes for the viewer, ``LiveRecording.read``),
**run thread** (the time the bytes wait between the run's thread and the page's stream,
summed over the chunks, and the longest wait) and **engine** (fit and prediction,
``RunLoop.fit`` and ``RunLoop.predict``). Then what the viewer gets: the bytes streamed
after learning per frame, the chunks (each one segment the page fetches), the log calls
per frame (one entity each), the rate the app computes and streams beside the acquisition
rate, and the rate the stream alone allows (``stream_frames_per_s``: frames per second of
encoding, logging and reading). Medians over ``--repeats`` runs.

Each run is timed in three cases (``--cases``), as the app learns before Run in the
background (:mod:`mrc_viewer.app.prefit`): **settled**, Run pressed once the background fit
of the inputs has ended (a user looking at the mask for a few seconds); **at-once**, Run
pressed as the inputs settle (the run waits for the background fit just asked for, which
then starts without its settling delay); **in-the-run**, no background fit (the run learns
itself, as a run on inputs changed at the last moment). ``learning_s`` is the engine's own
learning time of the graded method in that run (in the background or in the run), so a
loaded machine shows in it; ``background_fit_s`` the background fit's wall time.

``--browser`` also drives the page in headless Chromium (:func:`browser_playback`): what
the browser adds (fetching the segments, ingesting and drawing them; software rendering
where the machine has no GPU, which the page names) and the playback rate.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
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
from mrc_viewer.app.prefit import pin_blas_threads, schedule_fit
from mrc_viewer.app.session import RunSettings, Session, new_session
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


CASES = ("settled", "at-once", "in-the-run")


def _before_run(session: Session, method: str, preset: str, case: str):
    """The session's background fit as in ``case`` (see the module's docstring): the job,
    or None for ``in-the-run``."""
    if session.prefit is not None:  # the previous run's fits: this run starts afresh
        session.prefit.cancel()
        session.prefit = None
    if case == "in-the-run":
        return None
    session.run_settings = RunSettings(method, build_config(preset), ())
    job = schedule_fit(session)
    if case == "settled":
        job.done.wait()
    return job


def _one_run(session: Session, method: str, preset: str, case: str = "in-the-run"
             ) -> dict[str, float]:
    job = _before_run(session, method, preset, case)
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
    marks["kb_per_frame"] = float(np.sum(frame_bytes)) / session.n_frames / 1e3
    marks["chunks_streamed"] = len(waits)
    marks["log_calls_per_frame"] = counts["frame_logs"] / session.n_frames
    stream_s = totals["encoding_s"] + totals["logging_s"] + totals["streaming_s"]
    marks["stream_frames_per_s"] = session.n_frames / max(stream_s, 1e-9)
    if job is not None:
        marks["background_fit_s"] = job.fit_s
    return marks


REPORTED = ("first_bytes_s", "learning_s", "background_fit_s", "first_live_computed_s",
            "first_roadmap_streamed_s", "run_s", *STAGES, "run_thread_max_wait_s",
            "app_frames_per_s", "streamed_mb", "kb_per_frame", "chunks_streamed",
            "log_calls_per_frame", "stream_frames_per_s")


CHROMIUM = Path("/usr/lib/chromium/chromium")
_COUNT_FRAMES_JS = """
() => { window.__mrcFrames = 0;
        const tick = () => { window.__mrcFrames++; requestAnimationFrame(tick); };
        requestAnimationFrame(tick); }
"""


# The run's summary reached the page (the status line moves on with the cursor).
_DONE_JS = "() => document.querySelector('#run-summary').innerText.includes('frames:')"


def _coloured_pixels(page) -> int:
    """Pixels of colour (not grey) in the middle of the viewer's canvas: where the run's
    live view draws its roadmap (the preview's sequence view there is grey)."""
    import cv2

    png = page.locator("#viewer canvas").screenshot()
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)
    h, w = img.shape[:2]
    mid = img[int(0.1 * h):int(0.7 * h), int(0.25 * w):int(0.7 * w)]
    return int(((mid.max(axis=2) - mid.min(axis=2)) > 40).sum())


def _cursor(page) -> int | None:
    import re

    m = re.search(r"frame (\d+)", page.locator("#use-cursor-reference").inner_text())
    return int(m[1]) if m else None


def browser_playback(source: str | None, *, play_s: float, log_dir: Path) -> dict:
    """The app in headless Chromium (Playwright): load ``source`` (the demo when None) by
    the page, press Run (the default method), and time from the click: the first roadmap
    drawn in the viewer (canvas screenshots, about every 0.5 s), the run's summary on the
    page and the stream's segments fetched by the page; then play the run from frame 0 for
    ``play_s`` seconds and report the frames per second the cursor advanced (as the page
    hears it, once the events have settled) and the frames the browser drew per second
    meanwhile (``requestAnimationFrame``)."""
    import re
    import shutil

    from playwright.sync_api import sync_playwright

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository: tests/
    from tests._appserver import running_app

    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp, \
            running_app(Path(tmp), log_dir / "bench-app-server.log") as url, \
            sync_playwright() as pw:
        if source:
            (Path(tmp) / "data").mkdir()
            shutil.copy(source, Path(tmp) / "data" / Path(source).name)
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True,
                                     args=["--disable-dev-shm-usage", "--disable-quic"])
        try:
            ctx = browser.new_context(viewport={"width": 1600, "height": 1000})
            ctx.add_init_script("Object.defineProperty(navigator, 'gpu', {get: () => "
                                "undefined, configurable: true}); console.debug = () => {};")
            ctx.route("**/*", lambda route: route.continue_()
                      if route.request.url.startswith("http://127.0.0.1:") else route.abort())
            page = ctx.new_page()
            page.set_default_timeout(180_000)
            page.goto(url)
            page.wait_for_selector("#viewer canvas")
            if source:
                page.fill("#path-box textarea, #path-box input", f"data/{Path(source).name}")
                page.keyboard.press("Enter")
            else:
                page.click("#load-demo")
            page.wait_for_function(
                "document.querySelector('#status').innerText.includes('frames')")
            status = page.locator("#status").inner_text()
            n_frames = int(re.search(r"(\d+) frames", status)[1])
            page.wait_for_timeout(10_000)  # the preview streams in and renders
            out["render_note"] = page.locator("#render-note").inner_text().strip()
            base = _coloured_pixels(page)
            page.get_by_role("tab", name="4 · Run").click()
            segments: list[tuple[float, int]] = []  # (time after Run, bytes) per fetched one
            page.on("response", lambda r: segments.append(
                (time.monotonic() - t0, int(r.headers.get("content-length", 0))))
                if "/stream/" in r.url and "playlist" not in r.url else None)
            t0 = time.monotonic()
            page.click("#run")
            while "first_roadmap_on_page_s" not in out and time.monotonic() - t0 < 300:
                if _coloured_pixels(page) > base + 200:
                    out["first_roadmap_on_page_s"] = time.monotonic() - t0
                    page.screenshot(path=str(log_dir / "bench-app-first-roadmap.png"))
                if page.evaluate(_DONE_JS):
                    out.setdefault("summary_on_page_s", time.monotonic() - t0)
                page.wait_for_timeout(500)  # a screenshot is a render: not back to back
            page.wait_for_function(_DONE_JS)
            out.setdefault("summary_on_page_s", time.monotonic() - t0)
            settled = len(segments)  # the viewer catches up: no segment for 5 s
            for _ in range(120):
                page.wait_for_timeout(5000)
                if len(segments) == settled:
                    break
                settled = len(segments)
            out["segments_fetched"] = len(segments)
            if segments:
                out["first_segment_fetched_s"] = segments[0][0]
                out["last_segment_fetched_s"] = segments[-1][0]
            page.screenshot(path=str(log_dir / "bench-app-run.png"))
            page.get_by_role("tab", name="2 · Reference").click()  # the cursor's label
            box = page.locator("#viewer canvas").bounding_box()
            for _ in range(5):  # the cursor to frame 0, as the page hears it
                page.mouse.click(box["x"] + 0.233 * box["width"], box["y"] + box["height"] - 52)
                page.keyboard.press("Home")
                try:
                    page.wait_for_function(
                        "() => /frame [0-2]\\b/.test(document.querySelector("
                        "'#use-cursor-reference').innerText)", timeout=20_000)
                    break
                except Exception:
                    continue
            start = _cursor(page)
            page.evaluate(_COUNT_FRAMES_JS)
            t_play = time.monotonic()
            page.keyboard.press("Space")
            page.wait_for_timeout(int(play_s * 1000))
            drawn = page.evaluate("window.__mrcFrames")
            page.keyboard.press("Space")
            played_s = time.monotonic() - t_play
            page.wait_for_timeout(8000)  # the last time events reach the page
            end = _cursor(page)
            out.update(n_frames=n_frames, play_s=played_s, cursor_from=start, cursor_to=end,
                       browser_frames_per_s=drawn / played_s)
            if start is not None and end is not None:
                out["cursor_frames_per_s"] = (end - start) / played_s
        finally:
            browser.close()
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--preset", default="robust")
    parser.add_argument("--method", default=AUTO_METHOD,
                        help="the method drop-down's value (default: auto, as on the page)")
    parser.add_argument("--input", default=None, help="a sequence to load (default: the demo)")
    parser.add_argument("--json", default=None)
    parser.add_argument("--browser", action="store_true",
                        help="also the page in headless Chromium: first roadmap drawn, "
                             "playback rate (needs Playwright and Chromium)")
    parser.add_argument("--play-s", type=float, default=2.0,
                        help="seconds of playback measured in the browser")
    parser.add_argument("--cases", default=",".join(CASES),
                        help=f"when Run is pressed, comma-separated (default: {','.join(CASES)})")
    args = parser.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        parser.error(f"--cases: unknown {unknown}; expected some of {', '.join(CASES)}")
    pin_blas_threads()  # as the app's server does
    with tempfile.TemporaryDirectory() as tmp:
        s = new_session(tmp)
        t = time.perf_counter()
        if args.input:
            load_input(s, args.input)
        else:
            load_demo(s)
        load_s = time.perf_counter() - t
        list(preview_recording(s))
        by_case: dict[str, list[dict]] = {c: [] for c in cases}
        for _ in range(args.repeats):  # the cases interleaved: the machine's load shared
            for case in cases:
                by_case[case].append(_one_run(s, args.method, args.preset, case))
        ran = s.run.method
    rate = f"{s.fps:.1f} frames/s" if s.fps else "unknown"
    print(f"{s.seq.name}: {s.n_frames} frames of {s.seq.frames.shape[2]}x"
          f"{s.seq.frames.shape[1]} ({len(s.contrast_frames)} contrasted), acquisition {rate}, "
          f"method {args.method} (ran {ran}), preset {args.preset}, {args.repeats} runs, "
          f"{platform.processor() or platform.machine()}; load {load_s:.2f} s")
    medians = {}
    for case, runs in by_case.items():
        med = medians[case] = {k: float(np.median([r[k] for r in runs if k in r]))
                               for k in runs[0]}
        print(f" Run {case}:")
        for k in REPORTED:
            values = [r[k] for r in runs if k in r]
            if values:
                print(f"  {k:28s} median {med[k]:.3f}  (min {min(values):.3f}, "
                      f"max {max(values):.3f})")
    page = None
    if args.browser:
        page = browser_playback(args.input, play_s=args.play_s, log_dir=Path(tempfile.gettempdir()))
        print("  in headless Chromium, 1600x1000 (" + (page.get("render_note") or
                                                        "hardware rendering") + ")")
        for k, v in page.items():
            if k != "render_note":
                print(f"  {k:28s} {v:.3f}" if isinstance(v, float) else f"  {k:28s} {v}")
    if args.json:
        Path(args.json).write_text(json.dumps({"median": medians, "runs": by_case,
                                               "method": ran, "acquisition_fps": s.fps,
                                               "browser": page}, indent=2))


if __name__ == "__main__":
    main()
