"""The app and the low-confidence alarm (issue 10) and deliberate inputs (issue 14).

A phantom with a bulk shift injected into the second half of its live frames
(:func:`mrc.phantom.stress.stress`, severity 3) is loaded and run in the app: the run gets
the pixel spacing and the confidence policy, the summary counts the flagged live frames,
the status line of a frame says its expected error and the alarm, the score sheet keeps
both beside the clinician's flags (older sheets still read), the threshold control is
passed through; timeline events in the default mode change nothing, the pick mode picks
one reference and turns itself off; the exported mask is the file the run used. The alarm's
X, p and hold (issue 32) are the page's controls: checked, kept by the tab, restored on a
reload, passed to the run and said in the summary.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from mrc.errors import InputError
from mrc.inputs import build_config
from mrc_viewer.app.controller import AppController
from mrc_viewer.app.live import run_live
from mrc_viewer.app.loading import load_input
from mrc_viewer.app.outputs import export_session, save_session_review
from mrc_viewer.app.registry import RunQueue, SessionRegistry
from mrc_viewer.app.session import AlarmSettings, Session, ViewerEventGate, new_session
from mrc_viewer.app.summary import frame_verdict, next_alarm_line, run_summary
from mrc_viewer.app.updates import LOADED
from mrc_viewer.review import Review, load_review, save_review

SEVERITY = 3.0
REQUEST = SimpleNamespace(session_hash=None)


@pytest.fixture(scope="module")
def shifted_dir(small_phantom, tmp_path_factory) -> tuple[Path, np.ndarray]:
    """The small phantom with a bulk shift in its last live frames, as a folder."""
    from mrc.phantom import write_phantom
    from mrc.phantom.stress import stress

    ph = small_phantom
    live = [i for i in range(ph.frames.shape[0]) if i not in ph.contrast_frames]
    frames, masks, stressed = stress("shift", ph.frames, ph.true_masks, ph.true_displacement,
                                     live, severity=SEVERITY)
    out = tmp_path_factory.mktemp("appshift") / "shift"
    write_phantom(dataclasses.replace(ph, frames=frames, true_masks=masks), out)
    return out, np.flatnonzero(stressed)


@pytest.fixture(scope="module")
def shifted_run(shifted_dir, tmp_path_factory):
    """A session that loaded the shifted phantom and ran MRC (default threshold)."""
    folder, stressed = shifted_dir
    s = new_session(tmp_path_factory.mktemp("appconf"))
    load_input(s, folder)
    mask_at_run = s.mask.copy()
    # the paper preset: the shift gives it errors over 1 mm (the robust default follows it)
    list(run_live(s, "mrc", build_config("paper")))
    return s, stressed, mask_at_run


def test_run_passes_spacing_and_policy_and_keeps_the_alarm(shifted_run):
    s, stressed, _ = shifted_run
    run = s.run
    assert s.seq.pixel_spacing_mm is not None
    conf = run.confidence
    assert conf.confidence_unit == "mm" and conf.threshold == pytest.approx(1.0)
    assert run.expected_error.shape == run.low_confidence.shape == (s.n_frames,)
    assert run.low_confidence[stressed].all()  # every shifted frame passes 1 mm
    assert (run.expected_error[stressed] > 1.0).all()
    assert np.isfinite(run.expected_error[stressed]).all()
    # every frame is counted, contrasted ones included (mrc.summary.frame_counts)
    assert conf.n_low_confidence == int((run.low_confidence & ~run.lost).sum())
    assert conf.n_fallback + conf.n_expected_error == conf.n_low_confidence


def test_summary_counts_the_low_confidence_frames(shifted_run):
    s, stressed, _ = shifted_run
    conf = s.run.confidence
    text = run_summary(s)
    low = s.run.low_confidence & ~s.run.lost
    m = re.search(r"low confidence: \*\*(\d+) of (\d+) frames\*\* \((\d+) live, (\d+) "
                  r"contrasted; (\d+) fallback, (\d+) expected error > 1 mm", text)
    assert m, text
    assert [int(g) for g in m.groups()] == [
        conf.n_low_confidence, s.n_frames, int(low[s.run.live].sum()),
        int(low[~s.run.live].sum()), conf.n_fallback, conf.n_expected_error]
    assert conf.n_low_confidence >= len(stressed)
    assert conf.refresh_advice and conf.refresh_advice in text  # a run of flagged frames


def test_frame_verdict_on_the_status_line(shifted_run):
    s, stressed, _ = shifted_run
    run = s.run
    bad = int(stressed[0])
    text = frame_verdict(s, bad)
    assert f"expected error {run.expected_error[bad]:.2f} mm" in text
    assert "LOW CONFIDENCE" in text and run.confidence_reason[bad] in text
    good = next(i for i in np.flatnonzero(run.live) if not run.low_confidence[i])
    assert "LOW CONFIDENCE" not in frame_verdict(s, int(good))
    assert "training" in frame_verdict(s, s.contrast_frames[0])
    assert frame_verdict(s, s.n_frames) == f"frame {s.n_frames}"  # out of range: no claim


def test_review_records_expected_error_and_alarm_of_flagged_frames(shifted_run, tmp_path):
    s, stressed, _ = shifted_run
    run = s.run
    good = int(next(i for i in np.flatnonzero(run.live) if not run.low_confidence[i]))
    bad = int(stressed[-1])
    s.flags = {bad, good}
    try:
        js, cs = save_session_review(s, "dr c", 3.0)
    finally:
        s.flags = set()
    doc = json.loads(js.read_text())
    first, second = sorted([good, bad])
    assert doc["flagged_frames"] == [first, second]
    errors = dict(zip(doc["flagged_frames"], doc["flagged_expected_error"], strict=True))
    lows = dict(zip(doc["flagged_frames"], doc["flagged_low_confidence"], strict=True))
    assert errors[bad] == pytest.approx(run.expected_error[bad])
    assert errors[good] == pytest.approx(run.expected_error[good])
    assert lows == {bad: True, good: False}
    assert doc["low_confidence_frames"] == np.flatnonzero(run.low_confidence).tolist()
    assert doc["expected_error_unit"] == "mm" and doc["confidence_threshold"] == 1.0
    with cs.open(newline="", encoding="utf-8") as fh:
        row = next(csv.DictReader(fh))
    back = load_review(cs)[0]
    assert back.flagged_expected_error == pytest.approx(doc["flagged_expected_error"],
                                                        abs=1e-5)
    assert back.flagged_low_confidence == doc["flagged_low_confidence"]
    assert back.low_confidence_frames == doc["low_confidence_frames"]
    assert row["flagged_low_confidence"] in ("0;1", "1;0")
    assert load_review(js)[0].flagged_low_confidence == doc["flagged_low_confidence"]


def test_older_review_sheets_still_read(tmp_path):
    old_csv = tmp_path / "old.csv"
    old_csv.write_text("reviewer,sequence,method,grade,comment,flagged_frames,recording,"
                       "saved_utc\ndr a,seq,mrc,4.5,,3;7,seq-mrc.rrd,2026-01-01T00:00:00Z\n",
                       encoding="utf-8")
    (r,) = load_review(old_csv)
    assert r.flagged_frames == [3, 7] and r.flagged_expected_error == []
    assert r.low_confidence_frames == [] and r.confidence_threshold is None
    old_json = tmp_path / "old.json"
    old_json.write_text(json.dumps({"format": "mrc-review", "version": 1, "reviewer": "dr a",
                                    "sequence": "seq", "method": "mrc", "grade": 3.0,
                                    "flagged_frames": [2]}), encoding="utf-8")
    (r,) = load_review(old_json)
    assert r.flagged_frames == [2] and r.flagged_low_confidence == []


def test_review_confidence_lists_follow_their_frames(tmp_path):
    r = Review(reviewer="dr a", sequence="s", method="mrc", grade=2, flagged_frames=[9, 4],
               flagged_expected_error=[1.5, float("nan")], flagged_low_confidence=[True, False])
    assert r.flagged_frames == [4, 9]
    assert r.flagged_expected_error == [None, 1.5] and r.flagged_low_confidence == [False, True]
    js, cs = save_review(r, tmp_path / "r.json", tmp_path / "r.csv")
    assert load_review(cs)[0].flagged_expected_error == [None, 1.5]
    assert load_review(js)[0].flagged_low_confidence == [False, True]
    with pytest.raises(InputError, match="one value per flagged frame"):
        Review(reviewer="dr a", sequence="s", method="mrc", grade=2, flagged_frames=[1, 2],
               flagged_expected_error=[0.5])


def test_threshold_control_reaches_the_run(shifted_dir, tmp_path):
    folder, _ = shifted_dir
    s = new_session(tmp_path)
    load_input(s, folder)
    list(run_live(s, "mrc", build_config(), alarm=AlarmSettings(threshold_mm=100.0)))
    conf = s.run.confidence
    assert conf.threshold == pytest.approx(100.0) and conf.n_expected_error == 0
    assert "expected error > 100 mm" in run_summary(s)
    with pytest.raises(InputError, match="threshold_mm"):
        next(run_live(s, "mrc", alarm=AlarmSettings(threshold_mm=-1.0)))
    s.seq = dataclasses.replace(s.seq, pixel_spacing_mm=None)
    with pytest.raises(InputError, match="spacing"):
        next(run_live(s, "mrc", alarm=AlarmSettings(threshold_mm=0.5)))
    assert s.run.confidence.threshold == pytest.approx(100.0)  # the refused run left it


def test_the_default_alarm_is_said_in_the_summary(shifted_run):
    s, _, _ = shifted_run
    res = s.run.results["mrc"]
    assert (res.confidence_probability, res.confidence_hold_frames) == (0.2, 8)
    assert ("alarm: error above 1 mm with probability ≥ 20 %, held 8 frames"
            in run_summary(s).split("  \n"))


def test_alarm_probability_and_hold_reach_the_run(shifted_run, shifted_dir, tmp_path):
    s0, stressed, _ = shifted_run
    s = new_session(tmp_path)
    load_input(s, shifted_dir[0])
    alarm = AlarmSettings(threshold_mm=0.5, probability=0.05, hold_frames=0)
    list(run_live(s, "mrc", build_config("paper"), alarm=alarm))
    res = s.run.results["mrc"]
    assert (res.confidence_probability, res.confidence_hold_frames) == (0.05, 0)
    assert s.run.confidence.threshold == pytest.approx(0.5)
    assert ("alarm: error above 0.5 mm with probability ≥ 5 %, not held (each frame on its "
            "own)" in run_summary(s).split("  \n"))
    assert not any("held:" in str(r) for r in s.run.confidence_reason)  # nothing held
    # p = 5 % asks for a bound passed less often than p = 20 %: a larger expected error
    both = np.isfinite(s.run.expected_error) & np.isfinite(s0.run.expected_error)
    assert both[stressed].all()
    assert (s.run.expected_error[both] >= s0.run.expected_error[both] - 1e-9).all()
    assert (s.run.expected_error[both] > s0.run.expected_error[both]).any()


def test_alarm_controls_are_checked_kept_and_restored(controller, phantom_dir):
    s = controller.registry.new(None)
    load_input(s, phantom_dir)
    out = controller.on_alarm(s, 0.8, 10, 4, REQUEST)
    assert s.alarm == AlarmSettings(threshold_mm=0.8, probability=0.1, hold_frames=4)
    assert out[-1]["value"] == "alarm: error above 0.8 mm with probability ≥ 10 %, held 4 frames"
    for p, hold, match in ((100, 4, "probability"), (0, 4, "probability"),
                           (10, 2.5, "hold_frames"), (10, -1, "hold_frames")):
        with pytest.warns(UserWarning, match=match):
            out = controller.on_alarm(s, 0.8, p, hold, REQUEST)
        assert match in out[1]
        assert (out[2]["value"], out[3]["value"], out[4]["value"]) == (0.8, 10, 4)  # held
    assert s.alarm.probability == pytest.approx(0.1)
    # empty or 0 is the default X; a reload shows the controls as set
    controller.on_alarm(s, 0, 10.0, 4.0, REQUEST)
    assert s.alarm == AlarmSettings(threshold_mm=None, probability=0.1, hold_frames=4)
    controller.on_alarm(s, 0.8, 10.0, 4.0, REQUEST)
    values = dict(zip(LOADED, controller.on_attach(s.session_id, REQUEST)[3:], strict=True))
    assert (values["threshold_mm"]["value"], values["probability"]["value"],
            values["hold"]["value"]) == (0.8, 10, 4)
    assert values["alarm_text"]["value"].startswith("alarm: error above 0.8 mm")
    load_input(s, phantom_dir)  # a tab's setting: a new input keeps it
    assert s.alarm.threshold_mm == pytest.approx(0.8)
    # Run takes the controls as shown, and the run uses them
    chunks = list(controller.on_run(s, "static", "robust", 0.9, 300, 500, True, 2.0, 30, 3, (),
                                    REQUEST, progress=lambda *a, **k: None))
    assert chunks and s.last_error == ""
    assert s.alarm == AlarmSettings(threshold_mm=2.0, probability=0.3, hold_frames=3)
    res = s.run.results["static"]
    assert (res.confidence_probability, res.confidence_hold_frames) == (0.3, 3)
    assert "alarm: error above 2 mm with probability ≥ 30 %, held 3 frames" in run_summary(s)


def test_next_alarm_line_names_the_unit_and_what_a_run_refuses():
    no_spacing = SimpleNamespace(pixel_spacing_mm=None)
    assert next_alarm_line(AlarmSettings(), no_spacing).startswith(
        "alarm: error above 3 px (the sequence has no pixel spacing)")
    text = next_alarm_line(AlarmSettings(threshold_mm=0.5), no_spacing)
    assert text.startswith("**") and "no pixel spacing" in text
    assert next_alarm_line(AlarmSettings(hold_frames=1), SimpleNamespace(pixel_spacing_mm=0.3)
                           ) == "alarm: error above 1 mm with probability ≥ 20 %, held 1 frame"


def test_exported_mask_is_the_runs_mask_byte_for_byte(shifted_run, tmp_path):
    s, _, mask_at_run = shifted_run
    run_png = s.run.mask_file
    assert run_png.is_file() and run_png.parent == s.run.recording.parent
    from mrc.io import load_mask

    assert np.array_equal(load_mask(run_png, mask_at_run.shape), mask_at_run)
    saved = s.mask.copy()
    try:
        s.mask = np.zeros_like(s.mask)  # edited after the run: not the run's mask
        s.mask[:40, :40] = True
        files = export_session(s, out_dir=tmp_path / "recordings")
    finally:
        s.mask = saved
    exported = next(f for f in files if f.name.endswith("-mask.png"))
    assert exported.read_bytes() == run_png.read_bytes()
    assert np.array_equal(load_mask(exported, mask_at_run.shape), mask_at_run)


# ------------------------------------------------------------------ timeline events


def _time_event(t: float, recording_id: str | None = None):
    return SimpleNamespace(payload=SimpleNamespace(time=t, recording_id=recording_id))


@pytest.fixture()
def controller(tmp_path):
    registry = SessionRegistry(tmp_path)
    return AppController(root=tmp_path, registry=registry, runs=RunQueue())


def _settled(s: Session) -> None:
    """The viewer has opened the session's recording and settled: every event is a click."""
    s.gate = ViewerEventGate(settle_s=0.0, seen=True)


def test_viewer_events_never_change_reference_mask_or_flags(controller, shifted_run):
    s, stressed, _ = shifted_run
    _settled(s)
    ref, mask, flags = s.reference, s.mask.copy(), set(s.flags)
    request = REQUEST
    s.playing = True
    for t in [*np.linspace(0, s.n_frames - 1, 25), float(s.contrast_frames[-1])]:
        controller.on_time(s, _time_event(float(t)), request)
    s.playing = False
    for t in s.contrast_frames:  # scrubbing to whole frames, paused
        controller.on_time(s, _time_event(float(t)), request)
    assert s.reference == ref and np.array_equal(s.mask, mask) and s.flags == flags
    out = controller.on_time(s, _time_event(float(stressed[0])), request)
    assert "LOW CONFIDENCE" in out[1]  # the status line shows the frame's alarm
    assert out[2]["value"] == f"Use frame {stressed[0]} as the reference"  # the label says
    assert s.cursor == stressed[0]
    # an event of an earlier recording (a late one) does not even move the cursor
    s.gate.recording_id = "current"
    controller.on_time(s, _time_event(3.0, recording_id="an-earlier-one"), request)
    assert s.cursor == stressed[0]


def test_buttons_use_the_cursor_frame_deliberately(controller, tmp_path, phantom_dir):
    s = new_session(tmp_path)
    load_input(s, phantom_dir)
    request = REQUEST
    with pytest.warns(UserWarning, match="time cursor"):  # gr.Warning outside a page
        out = controller.on_use_cursor(s, request)
    assert "time cursor" in out[1]  # no cursor yet: says what to do
    target = next(f for f in s.contrast_frames if f != s.reference)
    controller.on_time(s, _time_event(float(target)), request)
    assert s.reference != target  # moving the cursor is not a pick
    out = controller.on_use_cursor(s, request)
    assert s.reference == target and out[2]["value"] == target
    live = next(f for f in range(s.n_frames) if f not in s.contrast_frames)
    controller.on_time(s, _time_event(float(live)), request)
    with pytest.warns(UserWarning, match="not a contrasted frame"):
        out = controller.on_use_cursor(s, request)
    assert s.reference == target and "not a contrasted frame" in out[1]
    with pytest.warns(UserWarning, match="run a method first"):
        out = controller.on_flag_cursor(s, request)
    assert "run a method first" in out[1] and not s.flags
