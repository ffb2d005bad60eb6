"""Tests of mrc._progress: plain lines off a terminal, a tqdm bar on one, and the commands
that count their long work on stderr (never on stdout)."""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np
import pytest

from mrc._progress import ENV, progress, progress_mode, silenced
from mrc.errors import InputError


class _Clock:
    """A monotonic clock the test moves by hand."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _count_evenly(n: int, step_s: float, **kwargs: object) -> None:
    """A count to ``n`` in steps of one, ``step_s`` seconds apart on a hand-moved clock."""
    clock = _Clock()
    with progress(n, "mrc test", clock=clock, **kwargs) as bar:
        for _ in range(n):
            clock.t += step_s
            bar.advance()


@pytest.fixture
def plain_env(monkeypatch):
    """As in CI: CI set, no MRC_PROGRESS."""
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.setenv("CI", "true")


def _counts(err: str, desc: str) -> list[int]:
    return [int(m) for m in re.findall(rf"^{re.escape(desc)}: (\d+)/\d+ ", err, re.M)]


def test_plain_lines_give_count_rate_and_time_left(plain_env, capsys):
    _count_evenly(4, 10.0, unit="task", interval_s=5.0)
    out, err = capsys.readouterr()
    assert out == ""
    assert err.splitlines() == [
        "mrc test: 0/4 tasks",
        "mrc test: 1/4 tasks (25%), 10.0 s/task, 0:10 elapsed, ETA 0:30",
        "mrc test: 2/4 tasks (50%), 10.0 s/task, 0:20 elapsed, ETA 0:20",
        "mrc test: 3/4 tasks (75%), 10.0 s/task, 0:30 elapsed, ETA 0:10",
        "mrc test: 4/4 tasks (100%), 10.0 s/task, 0:40 elapsed, done",
    ]


def test_fast_rates_are_per_second_and_long_times_have_hours(plain_env, capsys):
    clock = _Clock()
    with progress(10_000, "mrc test", unit="file", clock=clock) as bar:
        clock.t += 10.0
        bar.advance(25)
    err = capsys.readouterr().err.splitlines()
    assert err[-1] == "mrc test: 25/10000 files (0%), 2.50 file/s, 0:10 elapsed, ETA 1:06:30"


def test_plain_lines_are_throttled(plain_env, capsys):
    _count_evenly(20, 1.0, unit="file", interval_s=5.0)
    assert _counts(capsys.readouterr().err, "mrc test") == [0, 5, 10, 15, 20]


def test_an_unfinished_count_ends_with_a_line_but_not_after_an_error(plain_env, capsys):
    clock = _Clock()
    with progress(10, "mrc test", clock=clock) as bar:
        bar.advance(3)
    assert _counts(capsys.readouterr().err, "mrc test") == [0, 3]
    with pytest.raises(RuntimeError, match="boom"), progress(10, "mrc test", clock=clock) as bar:
        bar.advance(3)
        raise RuntimeError("boom")
    assert _counts(capsys.readouterr().err, "mrc test") == [0]


def test_notes_status_and_nothing_when_disabled(plain_env, capsys):
    clock = _Clock()
    with progress(2, "mrc test", clock=clock) as bar:
        bar.note("[1/2] a line of its own")
        bar.status("3.0 MB")
        bar.advance(2)
    err = capsys.readouterr().err.splitlines()
    assert err[1] == "[1/2] a line of its own"
    assert err[2].startswith("mrc test: 2/2 items (100%)") and err[2].endswith("; 3.0 MB")
    with progress(2, "mrc test", enabled=False) as bar:
        bar.note("still printed")
        bar.advance(2)
    with progress(0, "mrc test") as bar:
        pass
    assert capsys.readouterr() == ("", "still printed\n")


@pytest.mark.parametrize(
    ("env", "tty", "mode"),
    [
        ({}, True, "bar"),
        ({}, False, "plain"),
        ({"CI": "true"}, True, "plain"),
        ({"CI": "false"}, True, "bar"),
        ({ENV: "plain"}, True, "plain"),
        ({ENV: "off"}, True, "off"),
        ({ENV: "bar"}, False, "bar"),
        ({ENV: "OFF", "CI": "1"}, False, "off"),
    ],
)
def test_mode_from_the_terminal_and_the_environment(monkeypatch, env, tty, mode):
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.delenv("CI", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    stream = _Terminal() if tty else io.StringIO()
    assert progress_mode(stream) == mode
    with silenced():
        assert progress_mode(stream) == "off"
    assert progress_mode(stream) == mode


def test_bad_settings_are_one_line_errors(monkeypatch):
    monkeypatch.setenv(ENV, "fancy")
    with pytest.raises(InputError, match=r"^MRC_PROGRESS: expected one of bar, plain, off, "
                                         r"got 'fancy'"):
        progress(3, "mrc test")
    with pytest.raises(InputError, match=r"^total: expected an int >= 0, got -1"):
        progress(-1, "mrc test", mode="plain")


def test_a_terminal_gets_a_tqdm_bar(monkeypatch, capsys):
    monkeypatch.delenv(ENV, raising=False)
    monkeypatch.delenv("CI", raising=False)
    term = _Terminal()
    with progress(3, "mrc test", unit="task", stream=term) as bar:
        bar.advance()
        bar.note("a note")
        bar.advance(2)
    text = term.getvalue()
    assert "\r" in text  # redrawn in place, not one line per step
    assert re.search(r"mrc test: 100%\|.*\| 3/3 \[\d\d:\d\d<\d\d:\d\d, .*task/s\]", text), text
    assert "a note\n" in text
    assert capsys.readouterr() == ("", "")


# --- the commands ------------------------------------------------------------------------


def test_evaluate_real_counts_its_methods_on_stderr(tmp_path, small_phantom, capsys,
                                                    monkeypatch):
    from mrc.cli import main

    path = tmp_path / "half.npy"
    np.save(path, np.ascontiguousarray(small_phantom.frames[:, ::2, ::2]))
    argv = ["evaluate-real", str(path), "--train", "0-7", "--test", "8-11",
            "--method", "static", "--pixel-mm", "0.7"]
    monkeypatch.setenv(ENV, "off")
    assert main(argv) == 0
    quiet = capsys.readouterr()
    monkeypatch.delenv(ENV)
    monkeypatch.setenv("CI", "true")
    assert main(argv) == 0
    out, err = capsys.readouterr()
    assert "mrc evaluate-real: 0/1 methods" in err
    assert re.search(r"^mrc evaluate-real: 1/1 methods \(100%\), .* elapsed, done$", err, re.M)
    assert "methods" not in quiet.err
    assert "mrc evaluate-real" not in out
    assert out.splitlines()[0] == quiet.out.splitlines()[0]  # the same report on stdout
    assert len(out.splitlines()) == len(quiet.out.splitlines())


def test_evaluate_suite_counts_sequence_method_runs(plain_env, capsys):
    from mrc.experiments.suite import phantom_specs, run_evaluations

    specs = phantom_specs([0], [], n_frames=16, n_contrast=8)
    run_evaluations(specs, ["static"], jobs=1)
    out, err = capsys.readouterr()
    assert out == ""
    assert _counts(err, "mrc evaluate-suite") == [0, 1]
    assert re.search(r"^ *syn-0 static +MD ", err, re.M)  # the line of each run is kept


def test_batch_counts_its_tasks(plain_env, tmp_path, capsys):
    from mrc.batch import discover_runs, run_batch
    from mrc.config import MRCConfig
    from mrc.phantom import make_phantom, write_phantom

    write_phantom(make_phantom(seed=2, n_frames=16, n_contrast=8), tmp_path / "in" / "p2")
    runs = discover_runs([tmp_path / "in"])
    run_batch(runs, ["static"], tmp_path / "out", config=MRCConfig.default(),
              preset="robust", workers=1, progress=True)
    out, err = capsys.readouterr()
    assert out == ""
    assert _counts(err, "mrc batch") == [0, 1]
    assert "[1/1] in/p2 static: " in err  # the line of each task is kept


def test_a_batch_task_shows_no_progress_of_its_own(plain_env):
    from mrc.batch.runner import _silenced

    assert progress_mode() == "plain"
    assert _silenced(lambda item: (item, progress_mode()), 7) == (7, "off")
    assert progress_mode() == "plain"


def _write_series(folder: Path, n: int) -> Path:
    from tests.bad_inputs import dicom_dataset, random_frames, save_dicom

    folder.mkdir()
    for i, frame in enumerate(random_frames(n, 16, 20)):
        save_dicom(dicom_dataset(frame, InstanceNumber=i + 1), folder / f"IMG{i:03d}.dcm")
    return folder


def test_a_long_dicom_series_counts_its_files(plain_env, tmp_path, capsys):
    from mrc.io import load_sequence

    seq = load_sequence(_write_series(tmp_path / "long", 21))
    assert seq.frames.shape[0] == 21
    out, err = capsys.readouterr()
    assert out == ""
    assert _counts(err, "mrc: reading DICOM files") == [0, 21]
    assert "long" not in err  # no path or name of the data in the lines
    load_sequence(_write_series(tmp_path / "short", 20))
    assert "reading DICOM files" not in capsys.readouterr().err


def test_a_dicomweb_retrieve_counts_its_instances(plain_env, tmp_path, capsys, monkeypatch):
    import mrc.pacs.dicomweb as dw

    sop = dw._T_SOP_UID
    instances = [{sop: {"Value": [f"1.2.3.{i}"]}} for i in range(3)]

    def fetch(conn, address, sop_uid, target, report, index, count):
        report(index, count, 2_500_000)
        target.write_bytes(b"x")
        return 1

    monkeypatch.setattr(dw, "connect", lambda url, timeout_s=None: object())
    monkeypatch.setattr(dw, "_series_instances", lambda *a, **k: instances)
    monkeypatch.setattr(dw, "_check_declared_size", lambda *a: None)
    monkeypatch.setattr(dw, "_fetch_instance", fetch)
    address = "dicomweb:http://127.0.0.1:1/dicom-web/studies/1.2/series/1.2.3"
    files = dw.retrieve_series(address, cache_dir=tmp_path / "cache")
    out, err = capsys.readouterr()
    assert len(files) == 3 and out == ""
    assert _counts(err, "mrc: DICOMweb retrieve") == [0, 3]
    assert err.splitlines()[-1].endswith("done; 2.5 MB")
    calls = []
    dw.retrieve_series(address, cache_dir=tmp_path / "cache2",
                       progress=lambda *a: calls.append(a))
    assert calls == [(i, 3, 2_500_000) for i in range(3)]  # the caller's own progress
    assert "DICOMweb retrieve" not in capsys.readouterr().err
