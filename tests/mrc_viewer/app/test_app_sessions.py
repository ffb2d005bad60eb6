"""The app's session life cycle without a browser: expiry, clean-up, run queue, viewer
events, and what a run or a preview leaves in memory (mrc_viewer.app_session)."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from mrc.errors import InputError
from mrc.inputs import build_config
from mrc_viewer.app.editing import set_reference
from mrc_viewer.app.live import preview_recording, reattach_recording, run_detached, run_live
from mrc_viewer.app.loading import load_input
from mrc_viewer.app.registry import RunQueue, SessionRegistry, release_session
from mrc_viewer.app.session import GRADIO_DIR, REVIEWS_KEPT_DIR, ViewerEventGate, new_session


def _threads() -> int:
    return len(os.listdir("/proc/self/task"))


@pytest.fixture
def registry(tmp_path):
    reg = SessionRegistry(tmp_path, ttl_s=60)
    yield reg
    reg.stop()


def test_session_ids_are_long_and_random(tmp_path):
    a, b = new_session(tmp_path), new_session(tmp_path)
    assert len(a.session_id) == 32 and a.session_id != b.session_id
    assert a.workdir.name == a.session_id


def test_close_removes_folder_and_memory_keeps_reviews(registry, phantom_dir):
    queue = RunQueue(1)
    registry.on_close = lambda closed: queue.finished(closed.session_id)
    s = registry.new("tab-1")
    queue.request("someone else")
    queue.request(s.session_id)  # waiting for a run when its tab closes
    load_input(s, phantom_dir)
    (s.workdir / "run-mrc.review-dr_a.json").write_text("{}")
    s.downloads.mkdir(parents=True)
    (s.downloads / "x.rrd").write_bytes(b"x")
    registry.close_key("tab-1", "the browser tab was closed")
    assert not s.workdir.exists() and not s.downloads.exists()
    assert s.seq is None and s.mask is None and s.display is None
    kept = registry.root / "recordings" / REVIEWS_KEPT_DIR
    assert [p.name for p in kept.iterdir()] == [f"{s.session_id}-run-mrc.review-dr_a.json"]
    assert registry.open_sessions() == []
    assert queue.request("a third") == 1  # the closed session left the queue (else 2)
    with pytest.raises(InputError, match=r"session was closed .*tab was closed"):
        set_reference(s, 3)


def test_idle_sessions_expire_and_stale_folders_go(registry):
    fresh, idle = registry.new(), registry.new()
    idle.last_used -= 120
    stale = registry.sessions_dir / ("f" * 32)  # left by an earlier server
    stale.mkdir()
    (stale / "mask.png").write_bytes(b"x")
    old = time.time() - 3600
    os.utime(stale / "mask.png", (old, old))
    os.utime(stale, (old, old))
    young = registry.sessions_dir / ("e" * 32)
    young.mkdir()
    gradio = registry.sessions_dir / GRADIO_DIR
    gradio.mkdir()
    (gradio / "tmpabandoned").write_bytes(b"x")
    os.utime(gradio / "tmpabandoned", (old, old))
    (gradio / "tmprecent").write_bytes(b"x")
    (gradio / "mrc-0123").mkdir()  # the downloads of no open session
    removed = registry.sweep()
    assert idle.workdir in removed and not idle.workdir.exists() and idle.closed
    assert fresh.workdir.is_dir() and not fresh.closed
    assert not stale.exists() and young.is_dir()
    assert not (gradio / "tmpabandoned").exists() and (gradio / "tmprecent").exists()
    assert not (gradio / "mrc-0123").exists()
    assert registry.open_sessions() == [fresh]


def test_sweeper_thread_runs_at_start(tmp_path):
    reg = SessionRegistry(tmp_path, ttl_s=0.4)
    s = reg.new()
    s.last_used -= 10
    reg.start()
    try:
        assert s.closed and not s.workdir.exists()  # the sweep at start-up
        t = reg.new()
        deadline = time.monotonic() + 10
        while not t.closed and time.monotonic() < deadline:
            time.sleep(0.05)
        assert t.closed  # the periodic sweep
    finally:
        reg.stop()
    with pytest.raises(InputError, match="session_ttl_s"):
        SessionRegistry(tmp_path, ttl_s=0)


def test_session_closed_during_a_run_is_released_when_it_ends(registry, phantom_dir):
    s = registry.new("tab")
    load_input(s, phantom_dir)
    run = run_live(s, "mrc", build_config())
    next(run)  # the run is in progress
    registry.close_key("tab", "the browser tab was closed")
    assert s.workdir.is_dir() and s.closed.startswith("pending")
    for _ in run:
        pass
    assert not s.workdir.exists() and s.seq is None
    assert s.closed == "the browser tab was closed"


def test_preview_and_runs_release_their_recording_streams(tmp_path, phantom_dir):
    # rerun-sdk keeps two threads (and ~1 MB) per recording and per blueprint sent until
    # released: a session that previews and runs repeatedly must not grow
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    list(preview_recording(s))
    list(run_live(s, "mrc", build_config()))
    before = _threads()
    for _ in range(2):
        list(preview_recording(s))
        list(run_live(s, "mrc", build_config()))
    assert _threads() <= before


def test_run_queue_positions():
    q = RunQueue(2)
    assert q.request("a") == 0 and q.request("b") == 0  # two slots free
    assert q.request("c") == 1 and q.request("d") == 2
    q.started("a")
    q.started("b")
    assert q.position("c") == 1 and q.position("d") == 2
    assert "position 2" in q.busy_message(2) and "2 runs in progress" in q.busy_message(2)
    assert q.busy_message(0) == ""
    q.finished("a")
    assert q.position("c") == 0 and q.position("d") == 1
    q.finished("c")  # its tab was closed before it ran
    assert q.position("d") == 0
    for bad in (0, 1.5, True):
        with pytest.raises(InputError, match="max_runs"):
            RunQueue(bad)


def test_gate_drops_stale_opening_and_catch_up_events():
    gate = ViewerEventGate(settle_s=2.0)
    g1 = gate.begin("rec-1")
    assert gate.accept("rec-1", now=0.0) == "while the recording streams in"
    gate.end(g1, now=10.0)
    assert gate.accept("rec-1", now=11.0) == "the viewer catching up"  # within 2 s
    assert gate.accept("rec-1", now=12.5) == "the viewer catching up"  # a burst goes on
    assert gate.accept("rec-1", now=15.0) == ""  # quiet for 2 s: a click
    g2 = gate.begin("rec-2")
    gate.end(g1, now=20.0)  # an older stream ending changes nothing
    assert gate.streaming
    gate.end(g2, now=20.0)
    assert gate.accept("rec-1", now=30.0) == "from an earlier recording"
    # the first event of a recording the viewer had not reported places its cursor
    assert gate.accept("rec-2", now=30.0) == "the viewer opening the recording"
    assert gate.accept("rec-2", now=33.0) == ""


def test_release_session_keeps_nothing_large(tmp_path, phantom_dir):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    list(run_live(s, "mrc", build_config()))
    assert isinstance(s.run.masks, np.ndarray)
    release_session(s, "test")
    assert all(getattr(s, name) is None for name in (
        "seq", "display", "truth", "phase", "fov_mask", "response", "mask", "run"))
    assert not s.workdir.exists()


def test_a_reload_or_second_tab_reattaches(tmp_path, phantom_dir):
    from types import SimpleNamespace

    from mrc_viewer.app.controller import AppController
    from mrc_viewer.app.updates import LOADED

    registry = SessionRegistry(tmp_path, ttl_s=60)
    ctl = AppController(root=tmp_path, registry=registry, runs=RunQueue())
    first = ctl.on_attach(None, SimpleNamespace(session_hash="tab-1"))
    s, saved = first[0], first[1]
    assert saved == s.session_id and "new session" in first[2]
    load_input(s, phantom_dir)
    list(run_live(s, "mrc", build_config()))
    ctl.on_unload(SimpleNamespace(session_hash="tab-1"))  # the reload closes the tab
    ctl.on_state_deleted(s)
    again = ctl.on_attach(saved, SimpleNamespace(session_hash="tab-2"))
    assert again[0] is s and again[1] == saved and s.workdir.is_dir()
    summary = dict(zip(LOADED, again[3:], strict=True))["summary"]
    assert s.seq.name in again[2] and "live frames" in summary  # status and summary
    shown = list(ctl.stream_attached(s, SimpleNamespace(session_hash="tab-2")))
    assert shown == [s.run.recording.read_bytes()]  # the finished run, as written
    assert s.gate.recording_id == s.run.recording_id == s.view.recording_id
    registry.close(s, "idle for more than 1 min")
    fresh = ctl.on_attach(saved, SimpleNamespace(session_hash="tab-3"))
    assert fresh[0] is not s and "expired" in fresh[2]
    assert ctl.on_attach("not-a-session", SimpleNamespace(session_hash="t"))[0] is not s


def test_reattach_waits_for_a_run_in_progress(tmp_path, phantom_dir):
    import threading

    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    s.running = True
    out: list[bytes] = []
    t = threading.Thread(target=lambda: out.extend(reattach_recording(s, poll_s=0.05)))
    t.start()
    time.sleep(0.3)
    assert t.is_alive() and not out  # nothing shown while the run goes on
    s.running = False
    t.join(30)
    assert out  # then the viewer gets the sequence (no run finished here)


def test_a_run_goes_on_when_its_page_goes(tmp_path, phantom_dir):
    import threading

    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    done = threading.Event()
    stream = run_detached(s, "mrc", build_config(), on_done=done.set)
    assert next(stream)  # the first bytes reached the page ...
    stream.close()  # ... which then went (a reload): Gradio closes the generator
    assert done.wait(120), "the run did not finish"
    assert s.run is not None and s.run.recording.is_file() and not s.running
    errors = run_detached(s, "no-such-method", build_config())
    with pytest.raises(InputError, match="method: unknown"):
        next(errors)  # an attached run's error reaches the page
    assert not s.running
