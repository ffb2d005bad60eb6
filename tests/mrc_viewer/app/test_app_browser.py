"""End to end: the app in headless Chromium (Playwright), against a server the test starts.

Load the demo; move the viewer's cursor by a timeline click (nothing changes) and take
that frame as the reference by the deliberate button; drop a vessel from the mask by
clicking it in the viewer's reference view, drop one and add it back on the overlay image,
paint one brush and one eraser stroke in the mask editor; run MRC with the static roadmap
side by side (the summary counts the low-confidence live frames and names both); scrub,
step and play the cine (the status line shows the frame's expected error; reference, mask
and flags unchanged); toggle a layer and change the window/level (the display changes, the
recording and the mask do not); flag a frame by the button; grade, export the recording
(the exported mask is the run's, byte for byte) and the PNG/MP4 overlay; reload the page
during a second run (the session reattaches and shows the run when it ends); upload two
cines one after the other in the same tab (two frame sizes: each has its own automatic
mask, never the previous one's, and the last, of another size, runs); after the reload the
View panel and the review form show what they showed. Screenshots go to ``test-artifacts/`` and
``docs/images/app.png``. Skipped when ``MRC_SKIP_BROWSER=1`` or Chromium is missing.
See /work/shared/notes/browser-testing.md for the launch flags and init scripts.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests._appserver import running_app
from tests._browser import BROWSER_MARKS, launch_chromium

REPO = Path(__file__).resolve().parents[3]
ARTIFACTS = REPO / "test-artifacts"
DOC_IMAGE = REPO / "docs" / "images" / "app.png"

pytestmark = BROWSER_MARKS

_INIT_SCRIPT = """
Object.defineProperty(navigator, 'gpu', {get: () => undefined, configurable: true});
console.debug = () => {};
"""


@pytest.fixture(scope="module")
def app_server(tmp_path_factory):
    """``mrc-viewer app`` in a subprocess on a free loopback port; yields (url, workdir)."""
    workdir = tmp_path_factory.mktemp("appwork")
    ARTIFACTS.mkdir(exist_ok=True)
    with running_app(workdir, ARTIFACTS / "app-server.log") as url:
        yield url, workdir


def _status(page) -> str:
    return page.locator("#status").inner_text()


def _wait_status(page, pattern: str, timeout_ms: int) -> str:
    page.wait_for_function(
        "p => new RegExp(p).test(document.querySelector('#status').innerText)",
        arg=pattern, timeout=timeout_ms)
    return _status(page)


def _run_and_wait(page, summary_has: str, timeout_ms: int) -> None:
    """Click Run; wait for a summary with ``summary_has`` or an Error; assert no Error."""
    page.click("#run")
    page.wait_for_function(
        "s => document.querySelector('#run-summary').innerText.includes(s) || "
        "document.querySelector('#status').innerText.includes('Error')",
        arg=summary_has, timeout=timeout_ms)
    assert "Error" not in _status(page), _status(page)


def _reference(page) -> int:
    return int(re.search(r"reference frame (\d+)", _status(page)).group(1))


def _timeline_x(box: dict, frame: int, n_frames: int) -> float:
    # The time panel spans the viewer's width right of the streams list; frame 0 sits about
    # 23 % in and the last frame about 3 % before the right edge (measured at 1600x1000).
    left, right = box["x"] + 0.233 * box["width"], box["x"] + 0.967 * box["width"]
    return left + (right - left) * frame / (n_frames - 1)


def _click_timeline(page, frame: int, n_frames: int) -> None:
    box = page.locator("#viewer canvas").bounding_box()
    x, y = _timeline_x(box, frame, n_frames), box["y"] + box["height"] - 52  # a stream row
    page.mouse.move(x, y)
    page.wait_for_timeout(300)
    page.mouse.click(x, y)


def _cursor_to(page, frame: int, n_frames: int, button: str, tries: int = 5) -> int:
    """Click the viewer's timeline until ``button``'s label names a frame near ``frame``."""
    label = page.locator(button)
    for attempt in range(tries):
        _click_timeline(page, frame + (attempt % 2), n_frames)
        try:
            page.wait_for_function(
                "([sel, lo, hi]) => { const m = document.querySelector(sel).innerText"
                ".match(/frame (\\d+)/); return m && +m[1] >= lo && +m[1] <= hi; }",
                arg=[button, frame - 2, frame + 3], timeout=8000)
            return int(re.search(r"frame (\d+)", label.inner_text()).group(1))
        except Exception:
            continue
    raise AssertionError(f"no timeline click moved the cursor near frame {frame}: "
                         f"{label.inner_text()!r}")


def _viewer_shot(page) -> np.ndarray:
    """The viewer's canvas as pixels (scrolled into view first)."""
    png = page.locator("#viewer canvas").screenshot()
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(np.int16)


def _poll_mask(page, path: Path, changed, timeout_s: float = 20.0) -> np.ndarray:
    """The autosaved mask once ``changed(mask)`` holds (polled inside Playwright calls)."""
    deadline = time.monotonic() + timeout_s
    while True:
        mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) > 0
        if changed(mask) or time.monotonic() > deadline:
            return mask
        page.wait_for_timeout(250)


def _reference_vessel_xy(page) -> tuple[float, float] | None:
    """A page position on the blue vessel mask of the viewer's reference view."""
    from scipy import ndimage

    vb = page.locator("#viewer canvas").bounding_box()
    shot = cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_COLOR)
    x0, y0 = int(vb["x"] + 0.6 * vb["width"]), int(vb["y"])  # the right column, top view
    sub = shot[y0:y0 + 460, x0:int(vb["x"] + vb["width"])].astype(int)
    blue = ndimage.binary_erosion((sub[..., 0] > 150) & (sub[..., 2] < 120)
                                  & (sub[..., 1] < 160))
    ys, xs = np.nonzero(blue)
    if not len(ys):
        return None
    i = len(ys) // 2
    return x0 + xs[i] + 0.5, y0 + ys[i] + 0.5


def _edits(history: Path) -> int:
    """How many times the app changed the mask: one ``mask-history/`` file per change."""
    return len(list(history.glob("mask-*.png")))


def _settle_edits(page, history: Path, quiet_s: float = 3.0, timeout_s: float = 30.0) -> int:
    """The edit count once no edit has landed for ``quiet_s`` (late clicks have arrived)."""
    deadline = time.monotonic() + timeout_s
    count, since = _edits(history), time.monotonic()
    while time.monotonic() < deadline:
        page.wait_for_timeout(250)
        now = _edits(history)
        if now != count:
            count, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            break
    return count


def _click_reference_vessel(page, history: Path, tries: int = 4,
                            wait_s: float = 20.0) -> tuple[int, int]:
    """Hover then click a vessel in the viewer's reference view until the app edits the mask.

    An edit is counted by the app's own ``mask-history/`` (a status text that an earlier
    edit already matched cannot pass for it). Under a loaded machine an edit from a viewer
    click takes several seconds, so a click is repeated only after ``wait_s`` without one
    (a quicker retry lets the late first click toggle the vessel back). Returns the clicks
    and the edits that landed.
    """
    start = _settle_edits(page, history)
    for attempt in range(tries):
        xy = _reference_vessel_xy(page)
        assert xy is not None, "no vessel mask visible in the viewer's reference view"
        page.mouse.move(xy[0] - 3, xy[1])
        page.wait_for_timeout(300)
        page.mouse.move(*xy)
        page.wait_for_timeout(1000)  # the viewer needs a hover before a click selects
        page.mouse.click(*xy)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and _edits(history) == start:
            page.wait_for_timeout(250)
        if _edits(history) > start:
            return attempt + 1, _settle_edits(page, history) - start
    raise AssertionError(f"no click on the viewer's reference view edited the mask "
                         f"({tries} tries, {wait_s:.0f} s each)")


def _stroke(page, points) -> None:
    page.mouse.move(*points[0])
    page.mouse.down()
    for p in points[1:]:
        page.mouse.move(*p, steps=3)
    page.mouse.up()


def test_app_end_to_end(app_server):
    from playwright.sync_api import sync_playwright

    url, workdir = app_server
    timings: dict[str, float | str] = {}
    with sync_playwright() as pw:
        browser = launch_chromium(pw, "--disable-quic")
        try:
            ctx = browser.new_context(viewport={"width": 1600, "height": 1000})
            ctx.add_init_script(_INIT_SCRIPT)
            ctx.route("**/*", lambda route: route.continue_()
                      if route.request.url.startswith("http://127.0.0.1:") else route.abort())
            page = ctx.new_page()
            page.set_default_timeout(90_000)
            t0 = time.monotonic()
            page.goto(url)
            page.wait_for_selector("#viewer canvas", timeout=90_000)
            timings["viewer_canvas_s"] = time.monotonic() - t0

            # 1. load the demo: status, then the sequence streams into the viewer
            t1 = time.monotonic()
            page.click("#load-demo")
            _wait_status(page, "demo-phantom: 40 frames", 90_000)
            timings["demo_loaded_s"] = time.monotonic() - t1
            page.wait_for_timeout(8000)  # the preview recording streams in and renders
            page.screenshot(path=str(ARTIFACTS / "app-1-loaded.png"))
            assert _reference(page) == 6

            # 2. a timeline click only moves the cursor; the button takes that frame
            page.get_by_role("tab", name="2 · Reference").click()
            t_ref = time.monotonic()
            cursor = _cursor_to(page, 9, 40, "#use-cursor-reference")
            assert _reference(page) == 6, "a timeline click changed the reference"
            page.click("#use-cursor-reference")
            _wait_status(page, rf"reference frame {cursor}\b", 90_000)  # slow when loaded
            timings["reference_by_button_s"] = time.monotonic() - t_ref
            new_ref = _reference(page)
            assert new_ref == cursor and new_ref != 6 and 0 <= new_ref <= 13

            # 3a. drop one vessel component by clicking it on the mask preview
            page.get_by_role("tab", name="3 · Mask").click()
            session_dir = next((workdir / "mrc-sessions").glob("[0-9a-f]*"))
            mask_png = session_dir / "mask.png"
            from scipy import ndimage

            from mrc.io import load_mask

            before = load_mask(session_dir / "mask.png", (512, 512))
            labels, n = ndimage.label(before)
            sizes = ndimage.sum(before, labels, range(1, n + 1))
            smallest = int(np.argmin(sizes)) + 1
            rows, cols = np.nonzero(labels == smallest)
            k = len(rows) // 2
            img = page.locator("#mask-overlay img")
            img.wait_for(state="visible")
            ib = img.bounding_box()
            xy = (ib["x"] + (cols[k] + 0.5) * ib["width"] / 512,
                  ib["y"] + (rows[k] + 0.5) * ib["height"] / 512)
            for _ in range(3):  # a click while the overlay image reloads can be lost
                page.mouse.click(*xy)
                after = _poll_mask(page, mask_png, lambda m: m.sum() < before.sum(), 10)
                if after.sum() < before.sum():
                    break
            _wait_status(page, "dropped the component", 30_000)  # the file is saved first
            assert after.sum() == before.sum() - sizes[smallest - 1]  # autosaved at once
            assert list((session_dir / "mask-history").glob("mask-*.png"))
            dropped = after
            for _ in range(3):  # the same click adds the vessel found there back
                page.mouse.click(*xy)
                back = _poll_mask(page, mask_png, lambda m: m.sum() > dropped.sum(), 10)
                if back.sum() > dropped.sum():
                    break
            _wait_status(page, "added the component", 30_000)
            assert (cv2.imread(str(session_dir / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0).any()
            page.screenshot(path=str(ARTIFACTS / "app-2-mask.png"))

            # 3b. drop the vessel by clicking it in the viewer's reference view (the viewer
            # keeps showing the mask of the load until the next run)
            before_v = cv2.imread(str(mask_png), cv2.IMREAD_GRAYSCALE) > 0
            t3 = time.monotonic()
            # the viewer shows the mask of the load: its vessel may be dropped or, when the
            # overlay edits moved it, added from the new reference's response
            tries, edits = _click_reference_vessel(page, session_dir / "mask-history")
            _wait_status(page, r"(dropped|added) the component at", 30_000)
            changed = _poll_mask(page, mask_png, lambda m: (m != before_v).any())
            if edits == 1:  # two late clicks toggle the vessel back: then only counted
                assert (changed != before_v).any(), "the viewer click did not change the mask"
            timings["viewer_vessel_clicks"] = tries  # 1 when no click was dropped
            timings["viewer_vessel_edits"] = edits
            timings["viewer_vessel_s"] = time.monotonic() - t3

            # 3c. one brush stroke and one eraser stroke in the editor change the saved mask
            t4 = time.monotonic()
            page.wait_for_timeout(2000)  # the editor reloads the mask layer after the clicks
            canvas = page.locator("#mask-editor canvas").first
            canvas.scroll_into_view_if_needed()
            page.wait_for_timeout(500)
            cbox = canvas.bounding_box()
            zoom = float(re.search(r"(\d+)%", page.locator("#mask-editor").inner_text())
                         .group(1)) / 100
            cx, cy = cbox["x"] + cbox["width"] / 2, cbox["y"] + cbox["height"] / 2

            def on_canvas(col, row):  # the image is centred in the canvas at the shown zoom
                return cx + (col - 256) * zoom, cy + (row - 256) * zoom

            m0 = cv2.imread(str(mask_png), cv2.IMREAD_GRAYSCALE) > 0
            _stroke(page, [on_canvas(c, 100) for c in range(100, 201, 10)])  # brush
            m1 = _poll_mask(page, mask_png, lambda m: (m & ~m0).any())
            ys, xs = np.nonzero(m1 & ~m0)
            assert len(ys) > 300, "the brush stroke did not reach the saved mask"
            band = (m1 & ~m0)[85:116, 85:216]  # the stroke: row 100, columns 100-200
            assert band.sum() > 300 and band.any(axis=0).sum() > 90
            assert not (m0 & ~m1).any()
            _wait_status(page, r"\(painted\)", 10_000)
            labels, _ = ndimage.label(m1)
            rows, cols = np.nonzero(labels == np.argmax(np.bincount(labels.ravel())[1:]) + 1)
            k = len(rows) // 2
            page.get_by_role("button", name="Erase").click()
            page.wait_for_timeout(500)
            _stroke(page, [on_canvas(cols[k] + d, rows[k]) for d in range(-8, 9, 2)])
            m2 = _poll_mask(page, mask_png, lambda m: (m1 & ~m).any())
            ys, xs = np.nonzero(m1 & ~m2)
            assert len(ys) > 20, "the eraser stroke did not reach the saved mask"
            assert abs(np.median(ys) - rows[k]) < 12 and abs(np.median(xs) - cols[k]) < 12
            assert not (m2 & ~m1).any()
            timings["editor_strokes_s"] = time.monotonic() - t4
            page.screenshot(path=str(ARTIFACTS / "app-2b-painted.png"))
            page.get_by_role("button", name="Suggest the mask again").click()
            _wait_status(page, r"pixels \(automatic", 30_000)

            # 4. run: streamed into the viewer; the summary shows MD and R
            page.get_by_role("tab", name="4 · Run").click()
            page.locator("#compare").get_by_label("static").check()  # side by side
            t2 = time.monotonic()
            _run_and_wait(page, " R ", 120_000)
            timings["run_s"] = time.monotonic() - t2
            text = page.locator("#run-summary").inner_text()
            timings["app_fps"] = float(re.search(r"([\d.]+) frames/s in the app", text).group(1))
            low = re.search(r"low confidence: (\d+) of (\d+) frames \((\d+) live, (\d+) "
                            r"contrasted; (\d+) fallback, (\d+) expected error > 1 mm", text)
            assert low, f"no low-confidence count in the summary: {text!r}"
            n_low, n_frames, n_live_low, n_contrast_low, n_fallback, n_expected = map(
                int, low.groups())
            assert n_frames == 40 and n_contrast_low <= 14  # the demo: 14 contrasted frames
            assert n_live_low + n_contrast_low == n_low == n_fallback + n_expected
            timings["low_confidence_live_frames"] = n_live_low
            assert "side by side: **static**" in text or "side by side: static" in text, text
            page.wait_for_timeout(5000)
            page.screenshot(path=str(ARTIFACTS / "app-3-run.png"))
            DOC_IMAGE.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(DOC_IMAGE))

            # 4b. scrub, step and play the cine in the default mode: the status line follows
            # the frame (its expected error); reference, mask and flags stay as they were
            page.get_by_role("tab", name="2 · Reference").click()
            mask_before = mask_png.read_bytes()
            run_mask = next(session_dir.glob("*.run-mask.png")).read_bytes()
            ref_box = page.locator("#ref-slider input[type=number]")
            assert int(ref_box.input_value()) == new_ref
            box = page.locator("#viewer canvas").bounding_box()
            y = box["y"] + box["height"] - 52
            t5 = time.monotonic()
            shown = False
            for attempt in range(3):
                page.mouse.move(_timeline_x(box, 15 + attempt, 40), y)
                page.mouse.down()
                for f in range(15 + attempt, 36, 2):
                    page.mouse.move(_timeline_x(box, f, 40), y, steps=3)
                    page.wait_for_timeout(60)
                page.mouse.up()
                for _ in range(4):
                    page.keyboard.press("ArrowLeft")
                    page.wait_for_timeout(100)
                try:
                    _wait_status(page, r"frame \d+: (expected error|no roadmap|contrasted)",
                                 10_000)
                    shown = True
                    break
                except Exception:
                    continue
            timings["frame_status_after_scrub_s"] = time.monotonic() - t5
            label = page.locator("#use-cursor-reference")
            start = re.search(r"frame (\d+)", label.inner_text())
            page.keyboard.press("Home")
            page.keyboard.press("Space")  # play ...
            t_play = time.monotonic()
            page.wait_for_timeout(4000)
            page.keyboard.press("Space")  # ... and pause
            played = re.search(r"frame (\d+)", label.inner_text())
            if start and played:  # the cursor as the page last heard it (events may lag)
                timings["playback_fps_seen_by_page"] = int(played[1]) / (
                    time.monotonic() - t_play)
            page.wait_for_timeout(4000)  # late events of the scrub and the playback arrive
            assert shown, "scrubbing the timeline did not show the frame's expected error"
            assert int(ref_box.input_value()) == new_ref, "viewing changed the reference"
            assert mask_png.read_bytes() == mask_before, "viewing changed the mask"
            page.get_by_role("tab", name="5 · Score & export").click()  # the flags box
            flags_box = page.locator("#flags textarea, #flags input").first
            assert flags_box.input_value(timeout=15_000) == "none", "viewing flagged frames"
            page.get_by_role("tab", name="2 · Reference").click()

            # 4c. layers and window/level change what the viewer shows, not the data
            rrd = next(session_dir.glob("*.rrd"))
            rrd_bytes = rrd.read_bytes()
            before_shot = _viewer_shot(page)
            page.locator("#layers").get_by_label("corners", exact=True).check()
            page.wait_for_timeout(5000)
            after_layers = _viewer_shot(page)
            timings["layers_changed_pixels"] = int(
                (np.abs(after_layers - before_shot).max(axis=2) > 40).sum())
            page.locator("#window-preset input").first.click()
            page.get_by_role("option", name="contrast", exact=True).click()
            page.wait_for_timeout(8000)
            after_window = _viewer_shot(page)
            timings["window_changed_pixels"] = int(
                (np.abs(after_window - after_layers).max(axis=2) > 40).sum())
            page.locator("#viewer canvas").scroll_into_view_if_needed()
            page.screenshot(path=str(ARTIFACTS / "app-3b-view.png"))
            assert timings["layers_changed_pixels"] > 50, "the corners toggle showed nothing"
            assert timings["window_changed_pixels"] > 500, "the window did not change"
            assert rrd.read_bytes() == rrd_bytes, "viewing changed the recording"
            assert mask_png.read_bytes() == mask_before, "viewing changed the mask"

            # 5. flag a frame by the button (the cursor moved by a timeline click)
            page.get_by_role("tab", name="5 · Score & export").click()
            flag_frame = _cursor_to(page, 25, 40, "#flag-cursor")
            page.click("#flag-cursor")
            # the flags box is the lasting answer (a late time event of the viewer may
            # replace the status line at once on a loaded machine)
            page.wait_for_function(
                "([sel, want]) => { const e = document.querySelector(sel);"
                " return e && e.value === want; }",
                arg=["#flags textarea, #flags input", str(flag_frame)], timeout=60_000)
            assert flags_box.input_value() == str(flag_frame)
            page.get_by_role("tab", name="5 · Score & export").click()
            page.fill("#reviewer textarea, #reviewer input", "dr-test")
            gbox = page.locator("#grade input[type=number]")
            gbox.fill("4.5")
            gbox.press("Enter")
            page.wait_for_timeout(500)
            page.click("#save-review")
            _wait_status(page, "review saved", 30_000)

            # 6. export into recordings/
            page.click("#export")
            _wait_status(page, "exported to recordings/", 30_000)
            page.screenshot(path=str(ARTIFACTS / "app-4-exported.png"))

            # 7. a second session (another browser context) gets none of the first one's
            # files from Gradio's file route; the first one gets its own download
            link = page.locator("#exported a").first.get_attribute("href")
            other = browser.new_context()
            try:
                own = ctx.request.get(link)
                assert own.ok and own.body()[:4] == b"RRF2", own.status
                for path in (mask_png, next(session_dir.glob("*.rrd")),
                             next((workdir / "recordings").glob("*.rrd"))):
                    got = other.request.get(f"{url}gradio_api/file={path}")
                    assert got.status == 403, (path, got.status)
            finally:
                other.close()
            page.click("#export-media")  # the overlay a colleague opens without Rerun
            _wait_status(page, r"exported to recordings/: .*\.mp4 and 40 PNG frames", 120_000)

            # 8. a reload during a run reattaches to the same session, which shows the run
            # when it ends (the run goes on on the server)
            page.get_by_role("tab", name="4 · Run").click()
            page.locator("#compare").get_by_label("static").uncheck()
            page.click("#run")
            page.wait_for_timeout(1500)
            t8 = time.monotonic()
            page.reload()
            page.wait_for_selector("#viewer canvas", timeout=90_000)
            _wait_status(page, "demo-phantom: 40 frames", 60_000)
            page.get_by_role("tab", name="4 · Run").click()
            page.wait_for_function(  # the new run's summary (no method side by side)
                "(() => { const t = document.querySelector('#run-summary').innerText;"
                " return t.includes(' R ') && !t.includes('side by side'); })()",
                timeout=120_000)
            timings["reattached_summary_s"] = time.monotonic() - t8
            sessions = [d for d in (workdir / "mrc-sessions").glob("[0-9a-f]*") if d.is_dir()]
            assert sessions == [session_dir], "the reload started a new session"
            # the reload shows the view and the review form as they were (the export uses
            # the session's: what is on screen)
            assert page.locator("#window-preset input").first.input_value() == "contrast"
            assert page.locator("#layers").get_by_label("corners", exact=True).is_checked()
            page.get_by_role("tab", name="5 · Score & export").click()
            assert page.locator("#reviewer textarea, #reviewer input").first.input_value() == (
                "dr-test")
            assert float(page.locator("#grade input[type=number]").input_value()) == 4.5

            # 9. three uploads one after the other in the same tab, of two frame sizes: each
            # gets its own automatic mask (never the previous input's), worded by the
            # command line's policy; the last, of another size, loads and runs
            from mrc.inputs import resolve_run_inputs
            from mrc.io import load_sequence

            frames = np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in
                               sorted((session_dir / "demo-phantom").glob("frame_*.png"))])
            cines = (("cine-a.npy", frames[:30]), ("cine-b.npy", frames[:36, :, ::-1]),
                     ("cine-c.npy", frames[:36, 40:440, 20:468]))
            previous = mask_png.read_bytes()
            for name, cine in cines:
                src = ARTIFACTS / name
                np.save(src, np.ascontiguousarray(cine))
                expected = resolve_run_inputs(load_sequence(src), score_contrast=True).mask
                page.get_by_role("tab", name="1 · Load").click()
                page.locator("#upload input[type=file]").set_input_files(str(src))
                h, w = cine.shape[1:]
                _wait_status(page, f"{name[:-4]}: {len(cine)} frames of {w}x{h}", 90_000)
                status = _status(page)
                assert "Error" not in status, status
                assert "chosen: vessel mask segmented automatically" in status, status
                saved = cv2.imread(str(mask_png), cv2.IMREAD_GRAYSCALE) > 0
                assert saved.shape == (h, w) and np.array_equal(saved, expected), (
                    f"{name}: the saved mask is not this input's automatic mask")
                assert mask_png.read_bytes() != previous, f"{name}: the previous mask kept"
                previous = mask_png.read_bytes()
                page.get_by_role("tab", name="3 · Mask").click()
                page.wait_for_function(  # the overlay on the page shows this input's mask
                    "([w, h]) => { const i = document.querySelector('#mask-overlay img');"
                    " return i && i.naturalWidth === w && i.naturalHeight === h; }",
                    arg=[w, h], timeout=30_000)
                page.get_by_role("button", name="Suggest the mask again").click()
                _wait_status(page, r"pixels \(automatic", 30_000)
                again = cv2.imread(str(mask_png), cv2.IMREAD_GRAYSCALE) > 0
                dice = 2 * (again & expected).sum() / (again.sum() + expected.sum())
                assert dice > 0.9, f"{name}: the suggestion is not its own (Dice {dice:.2f})"
            page.get_by_role("tab", name="4 · Run").click()
            _run_and_wait(page, "cine-c", 180_000)
            text = page.locator("#run-summary").inner_text()
            assert "frames: 36 = " in text and "acquisition frame rate unknown" in text, text
            # the page's events started the learning before Run, and the run used it
            server_log = (ARTIFACTS / "app-server.log").read_text()
            assert "before Run (in the background)" in server_log, "no run used the learning"
        finally:
            browser.close()

    (ARTIFACTS / "app-browser-timings.json").write_text(json.dumps(timings, indent=2))
    out = workdir / "recordings"
    rrds = list(out.glob("*.rrd"))
    assert len(rrds) == 1 and list(out.glob("*-mask.png"))
    # the exported mask is the file of the mask the run used, byte for byte
    assert next(out.glob("*-mask.png")).read_bytes() == run_mask
    review = json.loads(next(out.glob("*.review-dr-test.json")).read_text())
    assert review["grade"] == 4.5 and review["method"] == "mrc"
    assert review["reviewer"] == "dr-test"
    assert review["flagged_frames"] == [flag_frame]
    assert list(out.glob("*.mp4")) and len(list(out.glob("*-frames/frame_*.png"))) == 40
    import rerun as rr

    store = rr.chunk.RrdReader(str(rrds[0])).store()
    assert "LazyStore" in repr(store)
