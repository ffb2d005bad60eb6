"""Learning before Run (mrc_viewer/app/prefit.py): the background fit, its key, its use by
the run, its cancellation, its errors and log records, one fit at a time."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

import mrc.run
import mrc_viewer.app.prefit as prefit
from mrc.errors import NotEnoughCornersError
from mrc.inputs import build_config
from mrc_viewer.app.editing import set_mask, set_reference
from mrc_viewer.app.live import run_detached, run_live
from mrc_viewer.app.loading import load_demo
from mrc_viewer.app.prefit import FitWorker, run_fit_spec, schedule_fit, take_fit
from mrc_viewer.app.session import RunSettings, new_session
from mrc_viewer.record.recorder import engine_log

ROBUST = build_config("robust")


@pytest.fixture()
def fits(monkeypatch):
    """Every fit_method call, by where it ran: ``"background"`` or ``"run"``."""
    calls: list[tuple[str, str]] = []
    real = mrc.run.fit_method

    def counted(where):
        def fit(name, *args, **kwargs):
            calls.append((where, name))
            return real(name, *args, **kwargs)
        return fit

    monkeypatch.setattr(prefit, "fit_method", counted("background"))
    monkeypatch.setattr(mrc.run, "fit_method", counted("run"))
    return calls


@pytest.fixture()
def demo(tmp_path):
    s = new_session(tmp_path)
    load_demo(s)
    s.run_settings = RunSettings("auto", ROBUST, ())
    return s


def _run(s, **kw):
    list(run_live(s, "auto", ROBUST, **kw))
    return s.run


def test_a_settled_fit_is_used_by_run_and_gives_the_same_run(demo, fits, tmp_path):
    job = schedule_fit(demo)
    assert job is demo.prefit and job.spec.methods == ("mrc",)
    assert schedule_fit(demo) is job  # nothing changed: the same job
    job.done.wait(30)
    assert job.state == "ready" and fits == [("background", "mrc")]
    used = _run(demo)
    assert fits == [("background", "mrc")]  # the run did not fit again
    assert demo.prefit is job  # kept for the next run on the same inputs
    fresh = new_session(tmp_path / "fresh")
    load_demo(fresh)
    run = _run(fresh)  # no background fit: the run learns itself
    assert ("run", "mrc") in fits
    np.testing.assert_array_equal(used.masks, run.masks)
    np.testing.assert_array_equal(used.lost, run.lost)
    np.testing.assert_allclose(used.expected_error, run.expected_error, equal_nan=True)


def test_a_load_starts_its_fit_without_settling(demo, fits):
    job = schedule_fit(demo, settle_s=0.0)  # as the page does after a load
    assert job.done.wait(30) and not job.urgent  # nobody hurried it
    assert job.state == "ready" and fits == [("background", "mrc")]


def test_run_pressed_at_once_waits_for_the_fit_in_progress(demo, fits):
    job = schedule_fit(demo)  # settling for FIT_SETTLE_S: the run hurries it
    assert job.state == "waiting"
    t = time.perf_counter()
    _run(demo)
    assert time.perf_counter() - t < prefit.FIT_SETTLE_S + 30
    assert fits == [("background", "mrc")]  # fitted once, not twice
    assert job.state == "ready"


def test_a_changed_input_drops_the_stale_fit_and_the_run_fits_itself(demo, fits):
    job = schedule_fit(demo)
    job.done.wait(30)
    edited = demo.mask.copy()
    edited[tuple(np.argwhere(edited)[0])] = False  # one pixel less, after the fit
    set_mask(demo, edited, "painted")
    spec = run_fit_spec(demo, "auto", (), ROBUST)
    assert spec.key != job.spec.key
    _run(demo)
    assert job.state == "cancelled" and job.fitted == {}
    assert fits == [("background", "mrc"), ("run", "mrc")]
    assert demo.prefit is not job and demo.prefit.matches(spec)  # the run's own, kept


def test_a_method_added_beside_is_fitted_alone(demo, fits):
    job = schedule_fit(demo, settle_s=0.0)
    job.done.wait(30)
    demo.run_settings = RunSettings("auto", ROBUST, ("static",))
    beside = schedule_fit(demo, settle_s=0.0)
    assert beside is not job and beside.covers(run_fit_spec(demo, "auto", ("static",), ROBUST))
    beside.done.wait(30)
    assert fits == [("background", "mrc"), ("background", "static")]  # mrc not again
    assert beside.fitted["mrc"] is not None and set(beside.fitted) == {"mrc", "static"}
    list(run_live(demo, "auto", ROBUST, compare=("static",)))
    assert len(fits) == 2  # the run learnt nothing


@pytest.mark.parametrize("change", ["reference", "config", "method"])
def test_the_key_holds_what_the_fit_depends_on(demo, change):
    spec = run_fit_spec(demo, "auto", (), ROBUST)
    if change == "reference":
        set_reference(demo, next(i for i in demo.contrast_frames if i != demo.reference))
        other = run_fit_spec(demo, "auto", (), ROBUST)
    elif change == "config":
        other = run_fit_spec(demo, "auto", (), build_config("paper"))
    else:
        other = run_fit_spec(demo, "static", (), ROBUST)
        assert other.methods == ("static",)
        return  # the method is not in the key: a fit holds the methods it fitted
    assert other.key != spec.key


def test_loading_another_input_drops_the_previous_inputs_fit(demo):
    job = schedule_fit(demo)
    load_demo(demo, seed=1)
    assert job.state == "cancelled" and demo.prefit is None
    job.done.wait(30)
    assert job.fitted == {}
    new = schedule_fit(demo)
    assert new is not job and new.spec.frames is demo.seq.frames


def test_a_failed_load_keeps_the_inputs_fit(demo, tmp_path):
    job = schedule_fit(demo)
    bad = tmp_path / "bad.dcm"
    bad.write_bytes(b"not a dicom")
    from mrc_viewer.app.loading import load_input

    with pytest.raises(Exception):  # noqa: B017 (the loader's own message, tested elsewhere)
        load_input(demo, bad)
    assert demo.prefit is job and job.state != "cancelled"


def test_an_error_of_the_background_fit_is_the_runs_error(demo, monkeypatch):
    def fails(*args, **kwargs):
        raise NotEnoughCornersError("vascular corners: 3 found, need 10")

    monkeypatch.setattr(prefit, "fit_method", fails)
    job = schedule_fit(demo)
    job.done.wait(30)
    assert job.state == "failed"
    with pytest.raises(NotEnoughCornersError, match="3 found"):
        list(run_detached(demo, "auto", ROBUST))
    assert demo.run is None and not demo.running


def test_the_background_fits_log_reaches_the_runs_recording_and_warnings(demo, monkeypatch):
    real = prefit.fit_method

    def warns(*args, **kwargs):
        logging.getLogger("mrc.model").warning("12 of 300 vascular corners dropped")
        return real(*args, **kwargs)

    monkeypatch.setattr(prefit, "fit_method", warns)
    schedule_fit(demo).done.wait(30)
    run = _run(demo)
    assert "12 of 300 vascular corners dropped" in run.warnings


def test_no_fit_while_a_run_is_in_progress_and_none_without_a_mask(demo):
    demo.running = True
    assert schedule_fit(demo) is None
    demo.running = False
    demo.mask = np.zeros_like(demo.mask)  # a run would refuse it: nothing to learn
    assert schedule_fit(demo) is None
    demo.mask = None
    assert schedule_fit(demo) is None


def test_take_fit_of_other_inputs_cancels_it(demo):
    job = schedule_fit(demo)
    other = run_fit_spec(demo, "auto", (), build_config("paper"))
    assert take_fit(demo, other) is None
    assert job.state == "cancelled" and demo.prefit is None
    assert job.result() is None  # never started: a waiting run would fit itself


def test_the_worker_fits_one_job_at_a_time_and_the_newest_of_a_session(demo, monkeypatch):
    running, most, done = [0], [0], []
    lock = threading.Lock()

    def slow(name, *args, **kwargs):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        time.sleep(0.05)
        with lock:
            running[0] -= 1
        done.append(kwargs["reference"])
        return object()

    monkeypatch.setattr(prefit, "fit_method", slow)
    worker = FitWorker(settle_s=0.0)
    spec = run_fit_spec(demo, "auto", (), ROBUST)
    jobs = [worker.submit(spec, owner) for owner in ("a", "b", "c")]
    replaced = worker.submit(spec, "d")
    newest = worker.submit(spec, "d")  # replaces the one of "d" not yet started
    for job in (*jobs, newest):
        assert job.result() is not None
    assert most[0] == 1
    assert replaced.state == "cancelled" and len(done) == 4


def test_engine_log_puts_the_level_back_whatever_the_order(monkeypatch):
    log_ = logging.getLogger("mrc")
    monkeypatch.setattr(log_, "level", logging.WARNING)
    a, b = engine_log(logging.NullHandler()), engine_log(logging.NullHandler())
    a.__enter__()
    b.__enter__()
    assert log_.level == logging.INFO
    a.__exit__(None, None, None)  # the first one out is not the last user
    assert log_.level == logging.INFO
    b.__exit__(None, None, None)
    assert log_.level == logging.WARNING


def test_a_fit_cancelled_while_learning_stops_before_its_next_frame(demo, monkeypatch):
    """A started fit whose inputs changed does not run to its end: it stops at the next
    contrasted frame it would track, and nothing of it is kept or reported."""
    import mrc.engine.tracking as tracking
    from mrc.engine.cancel import check_cancelled

    checks: list[int] = []
    inside, go_on = threading.Event(), threading.Event()

    def counting():
        checks.append(1)
        if len(checks) == 3:  # inside the first method's tracking of the contrasted frames
            inside.set()
            go_on.wait(30)
        check_cancelled()

    monkeypatch.setattr(tracking, "check_cancelled", counting)
    job = FitWorker(settle_s=0.0).submit(run_fit_spec(demo, "auto", (), ROBUST), "a")
    assert inside.wait(60)
    job.cancel()
    go_on.set()
    assert job.done.wait(60)
    assert len(checks) == 3  # not one more frame tracked
    assert job.result() is None and job.error is None and job.fitted == {}
    assert job.state == "cancelled"
