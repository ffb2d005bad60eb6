"""The reader's page in headless Chromium: blind (no method or case name in the page or
in any response it receives), grades saved, a killed server loses only what was being
typed, and the page resumes where the reader left off."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from mrc.study.store import Study
from tests._appserver import free_port, stop_process, wait_until_serving
from tests._browser import BROWSER_MARKS, launch_chromium
from tests.mrc_viewer.study.conftest import STUDY_METHODS

REPO = Path(__file__).resolve().parents[3]
ASSETS = ("javascript", "css", "font", "image/", "wasm")

pytestmark = BROWSER_MARKS


@contextmanager
def reader_server(study: Path, reader: str, log: Path) -> Iterator[tuple[str, subprocess.Popen]]:
    port = free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(REPO)}
    with open(log, "a") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "mrc_viewer.cli", "study", "serve",
                                 str(study), "--reader", reader, "--port", str(port),
                                 "--no-browser"], stdout=fh, stderr=subprocess.STDOUT,
                                env=env, cwd=study.parent)
    url = f"http://127.0.0.1:{port}/"
    try:
        if not wait_until_serving(url, proc, 90, poll_s=0.3):
            pytest.fail(f"the reader page did not start: {log.read_text()[-3000:]}")
        yield url, proc
    finally:
        stop_process(proc)


# Every byte the page's scripts receive, streams included (Gradio's event stream stays open,
# so the browser never reports it finished): fetch bodies are teed, EventSource messages
# kept.
_TAP = """
window.__mrcBodies = [];
const tapFetch = window.fetch;
window.fetch = async (...args) => {
  const response = await tapFetch(...args);
  try {
    const reader = response.clone().body.getReader();
    const text = new TextDecoder();
    (async () => {
      for (;;) {
        const {done, value} = await reader.read();
        if (done) break;
        window.__mrcBodies.push(text.decode(value, {stream: true}));
      }
    })();
  } catch (e) {}
  return response;
};
if (window.EventSource) {
  const Tapped = window.EventSource;
  window.EventSource = function (...args) {
    const source = new Tapped(...args);
    source.addEventListener("message", (e) => window.__mrcBodies.push(e.data));
    return source;
  };
}
"""


def _leaks(text: str, secrets: list[str]) -> list[str]:
    """The secrets in ``text``: anywhere, except that a method name inside Gradio's own
    asset route ``/static/`` is that route, not the method."""
    methods = set(STUDY_METHODS)
    return [w for w in secrets
            if (re.search(rf"(?<!/){re.escape(w)}|{re.escape(w)}(?!/)", text)
                if w in methods else w in text)]


def _panel(page, k: int):
    return page.locator(".block").filter(has_text="Grade (0-5)").nth(k)


def _choose(page, k: int, grade: str, fit: str) -> None:
    _panel(page, k).locator(f"input[type=radio][value='{grade}']").check()
    page.locator(".block").filter(has_text="Fit for use").nth(k) \
        .locator(f"input[type=radio][value='{fit}']").check()


def test_the_page_is_blind_saves_and_resumes_after_a_kill(prepared_study, study_phantoms,
                                                          tmp_path):
    from playwright.sync_api import sync_playwright

    secrets = [*STUDY_METHODS, *(p.name for p in study_phantoms), "repeat", ".npz",
               str(prepared_study)]
    bodies: list[tuple[str, str]] = []

    def keep(request) -> None:  # once a response's body is complete (streams too)
        response = request.response()
        kind = "" if response is None else response.headers.get("content-type", "")
        if response is None or any(a in kind for a in ASSETS):
            return
        try:
            bodies.append((response.url, response.text()))
        except Exception:  # a body the browser did not keep: nothing to read
            pass

    log = tmp_path / "server.log"
    with sync_playwright() as pw:
        browser = launch_chromium(pw)
        try:
            with reader_server(prepared_study, "dr a", log) as (url, proc):
                page = browser.new_page(viewport={"width": 1400, "height": 1100})
                page.set_default_timeout(60_000)
                page.add_init_script(_TAP)
                page.on("requestfinished", keep)
                page.goto(url)
                page.get_by_text("Case 1 of 3").wait_for()
                page.wait_for_timeout(1000)
                text = page.inner_text("body")
                assert "Roadmap A" in text and "Roadmap B" in text
                assert not _leaks(text, secrets)
                # the responses seen carry the showing (so a leak would be seen), no key
                streamed = "".join(page.evaluate("window.__mrcBodies"))
                assert "Case 1 of 3" in streamed, streamed[:2000]
                assert not _leaks(streamed, secrets)
                for u, b in bodies:
                    assert not _leaks(b, secrets), u
                _choose(page, 0, "4", "yes")
                _choose(page, 1, "1.5", "no")
                page.get_by_role("button", name="Flag / unflag this frame").first.click()
                page.get_by_text("Roadmap off at frames: 0").wait_for()
                page.get_by_role("button", name="Save and next").click()
                page.get_by_text("Case 2 of 3").wait_for()
                streamed = "".join(page.evaluate("window.__mrcBodies"))
                assert "Case 2 of 3" in streamed and not _leaks(streamed, secrets)
                _choose(page, 0, "2", "yes")  # typed, never saved
                proc.send_signal(signal.SIGKILL)
                proc.wait(30)
            with Study.open(prepared_study) as study:
                rows = study.grade_rows()
            assert [(r["position"], r["label"], r["grade"], r["fit_for_use"],
                     r["roadmap_off_frames"]) for r in rows] == \
                [(rows[0]["position"], "A", 4.0, True, "0"),
                 (rows[0]["position"], "B", 1.5, False, "")]
            with reader_server(prepared_study, "dr a", log) as (url, _proc):
                page = browser.new_page(viewport={"width": 1400, "height": 1100})
                page.set_default_timeout(60_000)
                page.goto(url)
                page.get_by_text("Case 2 of 3").wait_for()  # resumed where it stopped
                assert not _panel(page, 0).locator("input[value='2']").is_checked()
                page.get_by_role("button", name="Previous").click()
                page.get_by_text("Case 1 of 3").wait_for()
                page.wait_for_timeout(500)
                assert _panel(page, 0).locator("input[value='4']").is_checked()
                assert _panel(page, 1).locator("input[value='1.5']").is_checked()
        finally:
            browser.close()
