"""Concurrent readers lose nothing: 4 readers grade 30 cases each at once (threads and
processes, SQLite and PostgreSQL), and a reader process killed mid-study loses at most the
grade it was saving."""

from __future__ import annotations

import multiprocessing
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

from mrc.study.store import CaseSpec, Study
from tests._threads import run_in_threads

READERS = [f"reader {k}" for k in range(4)]
N_CASES = 30
ROOT = Path(__file__).resolve().parents[3]


def _grade_for(reader: str, position: int, label: str) -> float:
    return ((sum(map(ord, reader)) + 3 * position + ord(label)) % 11) / 2


def _make_study(folder: Path, db: str | None) -> None:
    with Study.create(folder, name="concurrent", methods=["wssd", "static"], seed=5,
                      side_by_side=True, db=db) as study:
        study.add_cases([CaseSpec(f"c{i:02d}", f"/data/c{i:02d}") for i in range(N_CASES)])
        for r in READERS:
            study.add_reader(r)


def grade_everything(folder: str, db: str | None, reader: str, barrier=None) -> int:
    """One reader, in its own connection: every label of every showing, one by one."""
    with Study.open(folder, db=db) as study:
        items = study.reader_items(reader)
        if barrier is not None:
            barrier.wait(timeout=60)
        n = 0
        for item in items:
            for p in item.panels:
                study.save_grade(reader, item.position, p.label,
                                 grade=_grade_for(reader, item.position, p.label),
                                 fit_for_use=item.position % 2 == 0, flags=[item.position],
                                 comment=f"{reader} {item.position}{p.label}",
                                 time_spent_s=1.0)
                n += 1
        return n


def _check_everything_read_back(folder: Path, db: str | None) -> None:
    with Study.open(folder, db=db) as study:
        rows = study.grade_rows()
        assert len(rows) == len(READERS) * N_CASES * 2
        for r in rows:
            assert r["grade"] == _grade_for(r["reader"], r["position"], r["label"])
            assert r["comment"] == f"{r['reader']} {r['position']}{r['label']}"
            assert r["roadmap_off_frames"] == str(r["position"])
        for reader in study.status()["readers"]:
            assert reader["graded"] == reader["showings"] == N_CASES


def test_four_reader_threads_at_once_lose_nothing(tmp_path, db):
    folder = tmp_path / "st"
    _make_study(folder, db)
    barrier = threading.Barrier(len(READERS))
    results, errors = [], []

    def run(reader):
        try:
            results.append(grade_everything(str(folder), db, reader, barrier))
        except Exception as exc:  # reported below, with the others
            errors.append(exc)

    run_in_threads(run, [(r,) for r in READERS], timeout_s=300)
    assert not errors, errors
    assert results == [N_CASES * 2] * len(READERS)
    _check_everything_read_back(folder, db)


def test_four_reader_processes_at_once_lose_nothing(tmp_path, db):
    folder = tmp_path / "st"
    _make_study(folder, db)
    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Manager().Barrier(len(READERS))
    with ctx.Pool(len(READERS)) as pool:
        counts = pool.starmap(grade_everything,
                              [(str(folder), db, r, barrier) for r in READERS])
    assert counts == [N_CASES * 2] * len(READERS)
    _check_everything_read_back(folder, db)


_KILLED_READER = """
import sys
from mrc.study.store import Study
study = Study.open(sys.argv[1])
for item in study.reader_items("reader 0"):
    for p in item.panels:
        study.save_grade("reader 0", item.position, p.label, grade=item.position % 11 / 2,
                         fit_for_use=True, comment="x" * 2000)
        print(f"saved {item.position} {p.label}", flush=True)
"""


def test_a_killed_reader_loses_at_most_the_grade_being_saved(tmp_path):
    folder = tmp_path / "st"
    _make_study(folder, None)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_READER, str(folder)],
                            stdout=subprocess.PIPE, text=True, env=env)
    saved = []
    deadline = time.monotonic() + 120
    while len(saved) < 15 and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        saved.append(tuple(line.split()[1:]))
    proc.send_signal(signal.SIGKILL)  # in the middle of the next saves
    proc.wait(30)
    proc.stdout.close()
    assert len(saved) == 15, "the reader process stopped before it was killed"
    with sqlite3.connect(folder / "study.db") as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    with Study.open(folder) as study:
        rows = {(str(r["position"]), r["label"]): r for r in study.grade_rows()}
        for key in saved:  # every grade it said it saved is there, whole
            assert key in rows
            assert rows[key]["grade"] == int(key[0]) % 11 / 2
            assert rows[key]["comment"] == "x" * 2000
        # beyond those, at most the one it was saving when killed (committed, not printed)
        assert len(saved) <= len(rows) <= len(saved) + 1
        assert study.resume_index("reader 0") >= len(saved) // 2
