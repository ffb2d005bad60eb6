"""Tests of mrc.batch (``mrc batch``): discovery, tasks on Dask, resume, failures, table."""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import sys
from pathlib import Path

import cloudpickle
import cv2
import numpy as np
import pyarrow as pa
import pytest

from mrc.batch import COLUMNS, discover_runs, open_client, read_manifest, read_table, run_batch
from mrc.batch.cluster import resolve_scheduler
from mrc.batch.table import schema
from mrc.batch.task import run_task
from mrc.cli.batch import add_batch_parser
from mrc.config import MRCConfig
from mrc.errors import InputError
from tests.conftest import require_shared_data

# Worker processes pickle this module's functions by value (they need not import it).
cloudpickle.register_pickle_by_value(sys.modules[__name__])

N_FRAMES = 16
N_CONTRAST = 8
XA = ("xa", "XA-MONO2-8-12x-catheter.dcm")
CONFIG = MRCConfig.default()


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mrc")
    add_batch_parser(parser.add_subparsers(dest="command", required=True))
    return parser


def _phantom(seed: int):
    from mrc.phantom import make_phantom

    return make_phantom(seed=seed, n_frames=N_FRAMES, n_contrast=N_CONTRAST)


def _write_frames(folder: Path, frames: np.ndarray) -> Path:
    folder.mkdir(parents=True)
    for i, f in enumerate(frames):
        assert cv2.imwrite(str(folder / f"f{i}.png"), f)
    return folder


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    """A mixed folder: a real DICOM cine, a frame folder and a phantom folder (nested)."""
    from mrc.phantom import write_phantom

    root = tmp_path_factory.mktemp("batch") / "archive"
    (root / "dicom").mkdir(parents=True)
    shutil.copy(require_shared_data(*XA), root / "dicom" / "xa.dcm")
    _write_frames(root / "frames" / "run-a", _phantom(1).frames)
    write_phantom(_phantom(0), root / "phantoms" / "seed0")
    (root / "notes.txt").write_text("not a run")
    return root


@pytest.fixture(scope="module")
def batch(archive, tmp_path_factory):
    out = tmp_path_factory.mktemp("batch-out") / "results"
    runs = discover_runs([archive])
    result = run_batch(runs, ["mrc", "static"], out, config=CONFIG, preset="robust",
                       workers=2, progress=False)
    return runs, out, result


def test_discovery_of_a_mixed_folder(archive):
    runs = discover_runs([archive])
    assert [(r.name, r.kind) for r in runs] == [
        ("archive/dicom/xa.dcm", "dicom"),
        ("archive/frames/run-a", "frames"),
        ("archive/phantoms/seed0", "phantom"),
    ]
    assert all(Path(r.path).is_absolute() for r in runs)


def test_batch_over_a_mixed_folder_with_two_methods(batch):
    runs, out, result = batch
    assert result.ran == 6 and result.skipped == 0 and result.workers == 2
    rows = {(r["run"], r["method"]): r for r in result.rows}
    assert set(rows) == {(r.name, m) for r in runs for m in ("mrc", "static")}
    assert all(r["status"] == "ok" for r in result.rows), [r["error"] for r in result.rows]
    ph_mrc, ph_static = rows[("archive/phantoms/seed0", "mrc")], \
        rows[("archive/phantoms/seed0", "static")]
    assert ph_mrc["truth"] and ph_mrc["n_live"] == N_FRAMES - N_CONTRAST
    assert ph_mrc["unit"] == "mm" and 0 <= ph_mrc["r_mean"] <= 1
    assert ph_mrc["md_mean"] < ph_static["md_mean"]  # compensation beats the static roadmap
    frames = rows[("archive/frames/run-a", "mrc")]
    assert not frames["truth"] and np.isnan(frames["md_mean"]) and frames["mask_auto"]
    assert frames["unit"] == "px"  # a frame folder has no spacing
    xa = rows[("archive/dicom/xa.dcm", "static")]
    assert xa["n_frames"] == 12 and xa["kind"] == "dicom"
    # per task: OUT.npz readable by mrc.io.runs.load_run, and its log
    from mrc.io.runs import load_run

    for row in result.rows:
        run, _ = load_run(out / row["out"])
        assert run.method == row["method"] and run.masks.shape[0] == row["n_frames"]
        assert (out / row["log"]).read_text().startswith(f"{row['run']} {row['method']}")
    assert (out / "batch.log").read_text().count("\n[") + 1 >= 6
    assert not list(out.rglob("*.tmp"))


def test_parquet_table_reads_back_with_columns_and_types(batch):
    _, out, result = batch
    table = read_table(out)
    assert table.schema.equals(schema())
    assert table.column_names == list(COLUMNS)
    assert table.num_rows == 6
    types = {f.name: f.type for f in table.schema}
    assert types["md_mean"] == pa.float64() and types["n_lost"] == pa.int64()
    assert types["truth"] == pa.bool_() and types["status"] == pa.string()
    assert table.column("key").to_pylist() == [r["key"] for r in result.rows]
    import pyarrow.csv as pacsv

    csv = pacsv.read_csv(out / "results.csv")
    assert csv.column_names == list(COLUMNS) and csv.num_rows == 6


def _rows_for_sql() -> list[dict]:
    """Rows as run_task makes them: NaN for a float it could not compute, ISO timestamps."""
    rows = []
    for i, (run, method, md, status) in enumerate([
        ("a", "mrc", 0.5, "ok"), ("b", "mrc", float("nan"), "ok"), ("a", "static", 2.0, "ok"),
        ("b", "static", 3.0, "ok"), ("c", "mrc", float("nan"), "failed"),
    ]):
        row = {name: float("nan") if kind == "float64" else None
               for name, (kind, _) in COLUMNS.items()}
        row.update(run=run, method=method, status=status, md_mean=md, n_frames=12,
                   started_at=f"2026-01-0{i + 1}T10:00:00+00:00",
                   finished_at=f"2026-01-0{i + 1}T10:00:30+00:00")
        rows.append(row)
    return rows


def test_table_for_sql_nulls_timestamps_and_metadata(tmp_path):
    import datetime as dt

    import pyarrow.parquet as pq

    from mrc.batch import write_table
    from mrc.batch.table import UNITS

    write_table(_rows_for_sql(), tmp_path)
    table = pq.read_table(tmp_path / "results.parquet")
    assert table.schema.field("started_at").type == pa.timestamp("ms", tz="UTC")
    assert table.column("started_at")[0].as_py() == dt.datetime(2026, 1, 1, 10, tzinfo=dt.UTC)
    md = table.column("md_mean")
    assert md.null_count == 2 and not any(v != v for v in md.to_pylist() if v is not None)
    assert table.column("pixel_spacing_mm").null_count == 5  # none given: null, not NaN
    field = table.schema.field("md_mean")
    assert field.metadata[b"description"].startswith(b"mean MD")
    assert b"mm, or px" in field.metadata[b"unit"]
    assert table.schema.field("wall_s").metadata[b"unit"] == b"s"
    assert set(UNITS) <= set(COLUMNS)
    assert all(b"description" in f.metadata for f in table.schema)


def test_duckdb_aggregates_the_table(tmp_path):
    duckdb = pytest.importorskip("duckdb", reason="DuckDB is not installed (the [test] extra)")
    from mrc.batch import write_table

    write_table(_rows_for_sql(), tmp_path)
    path = str(tmp_path / "results.parquet").replace("'", "''")
    con = duckdb.connect()
    means = dict(con.execute(
        f"select method, avg(md_mean) from read_parquet('{path}') where status = 'ok' "
        "group by method order by method").fetchall())
    assert means == {"mrc": 0.5, "static": 2.5}  # the run without an MD is skipped
    span = con.execute(f"select typeof(started_at), max(finished_at - started_at) "
                       f"from read_parquet('{path}') group by 1").fetchone()
    assert span[0] == "TIMESTAMP WITH TIME ZONE" and span[1].total_seconds() == 30
    csv = str(tmp_path / "results.csv").replace("'", "''")
    back = dict(con.execute(f"select method, avg(md_mean) from read_csv_auto('{csv}') "
                            "where status = 'ok' group by method").fetchall())
    assert back == means  # the CSV has empty cells, not NaN, for the missing values


def test_duckdb_aggregates_a_real_batch(batch):
    duckdb = pytest.importorskip("duckdb", reason="DuckDB is not installed (the [test] extra)")
    _, out, _ = batch
    path = str(out / "results.parquet").replace("'", "''")
    means = duckdb.connect().execute(
        f"select method, avg(md_mean), count(md_mean), count(*) from read_parquet('{path}') "
        "where status = 'ok' group by method").fetchall()
    assert {m for m, *_ in means} == {"mrc", "static"}
    for method, mean, scored, n in means:
        assert mean is not None and np.isfinite(mean), method
        assert scored < n  # the frame folder has no truth: null, skipped by avg


def test_resume_skips_finished_work(batch, archive):
    runs, out, first = batch
    again = run_batch(runs, ["mrc", "static"], out, config=CONFIG, preset="robust",
                      workers=1, progress=False)
    assert again.ran == 0 and again.skipped == 6 and again.workers == 0  # no cluster
    assert [r["key"] for r in again.rows] == [r["key"] for r in first.rows]
    assert [r["finished_at"] for r in again.rows] == [r["finished_at"] for r in first.rows]
    # another configuration is another task; the finished ones stay
    other = CONFIG.replace(rho_th=0.8)
    phantom = [r for r in runs if r.kind == "phantom"]
    changed = run_batch(phantom, ["static"], out, config=other, preset="robust",
                        workers=1, progress=False)
    assert changed.ran == 1
    assert changed.rows[0]["key"] not in {r["key"] for r in first.rows}


def test_the_alarms_values_reach_the_run_and_make_another_task(tmp_path):
    from mrc.phantom import write_phantom

    write_phantom(_phantom(3), tmp_path / "in" / "p")
    runs = discover_runs([tmp_path / "in"])
    out = tmp_path / "out"
    default = run_batch(runs, ["static"], out, config=CONFIG, preset="robust", workers=1,
                        progress=False)
    given = run_batch(runs, ["static"], out, config=CONFIG, preset="robust", workers=1,
                      progress=False, confidence={"probability": 0.05, "hold_frames": 0})
    assert given.ran == 1 and given.rows[0]["key"] != default.rows[0]["key"]
    a = np.load(out / default.rows[0]["out"])
    b = np.load(out / given.rows[0]["out"])
    assert float(a["confidence_probability"]) == pytest.approx(0.2)
    assert float(b["confidence_probability"]) == pytest.approx(0.05)
    assert int(b["confidence_hold_frames"]) == 0
    # A smaller p is a larger bound on the error: the same roadmaps, a larger expected error.
    live = ~np.isin(np.arange(N_FRAMES), a["contrast_frames"])
    assert np.array_equal(a["masks"], b["masks"])
    assert (b["expected_error_px"][live] > a["expected_error_px"][live]).all()
    with pytest.raises(InputError, match="probability"):
        run_batch(runs, ["static"], out, config=CONFIG, preset="robust", workers=1,
                  progress=False, confidence={"probability": 2.0})


def test_changed_input_content_runs_again(tmp_path):
    from mrc.phantom import write_phantom

    folder = write_phantom(_phantom(2), tmp_path / "in" / "p")
    out = tmp_path / "out"
    runs = discover_runs([tmp_path / "in"])
    first = run_batch(runs, ["static"], out, config=CONFIG, preset="robust", workers=1,
                      progress=False)
    frame = folder / "frame_0015.png"
    img = cv2.imread(str(frame), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(frame), 255 - img)
    second = run_batch(runs, ["static"], out, config=CONFIG, preset="robust", workers=1,
                       progress=False)
    assert second.ran == 1 and second.rows[0]["key"] != first.rows[0]["key"]
    assert second.rows[0]["input_sha256"] != first.rows[0]["input_sha256"]


def test_a_bad_input_is_a_failed_row_and_the_others_finish(tmp_path, capfd):
    from mrc.phantom import write_phantom

    write_phantom(_phantom(0), tmp_path / "in" / "good")
    (tmp_path / "in" / "bad.dcm").write_bytes(b"\0" * 128 + b"DICM" + b"garbage" * 20)
    np.save(tmp_path / "in" / "flat.npy", np.zeros((2, 32, 32), np.uint8))
    out = tmp_path / "out"
    args = _parser().parse_args(["batch", str(tmp_path / "in"), "--method", "static",
                                 "--out", str(out), "--workers", "2"])
    assert args.func(args) == 1
    err = capfd.readouterr().err
    assert "2 of 3 tasks failed" in err
    rows = {r["run"]: r for r in read_table(out).to_pylist()}
    assert rows["in/good"]["status"] == "ok"
    for name in ("in/bad.dcm", "in/flat.npy"):
        assert rows[name]["status"] == "failed"
        error = rows[name]["error"]
        assert error and "\n" not in error and "Traceback" not in error
        assert not rows[name]["out"]
    assert "bad.dcm" in rows["in/bad.dcm"]["error"]
    # the failed rows are tried again on a re-run, the finished one is not
    again = run_batch(discover_runs([tmp_path / "in"]), ["static"], out, config=CONFIG,
                      preset="robust", workers=1, progress=False)
    assert again.skipped == 1 and again.ran == 2


def _kill_first_attempt(task, *, marker_dir: str):
    """Kill this worker process the first time a task is seen; run it normally after."""
    marker = Path(marker_dir) / f"{task.key}.started"
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        os._exit(1)
    return run_task(task)


def test_a_killed_worker_is_retried_without_duplicates(tmp_path):
    from mrc.phantom import write_phantom

    for seed in (0, 1):
        write_phantom(_phantom(seed), tmp_path / "in" / f"p{seed}")
    markers = tmp_path / "markers"
    markers.mkdir()
    out = tmp_path / "out"
    runs = discover_runs([tmp_path / "in"])
    fn = functools.partial(_kill_first_attempt, marker_dir=str(markers))
    result = run_batch(runs, ["static", "wssd"], out, config=CONFIG, preset="robust",
                       workers=2, progress=False, fn=fn)
    assert len(list(markers.iterdir())) == 4  # every task killed its worker once
    keys = [(r["run"], r["method"]) for r in result.rows]
    assert sorted(keys) == sorted({(r.name, m) for r in runs for m in ("static", "wssd")})
    assert all(r["status"] == "ok" for r in result.rows), [r["error"] for r in result.rows]
    table = read_table(out).to_pylist()
    assert len(table) == 4 and len({(r["run"], r["method"]) for r in table}) == 4
    assert len(list((out / "rows").iterdir())) == 4
    pids = {int(p.read_text()) for p in markers.iterdir()}
    assert not pids & {int(r["worker"].rsplit(":", 1)[1]) for r in result.rows}


def test_manifest_rows(tmp_path):
    (tmp_path / "runs").mkdir()
    (tmp_path / "m.csv").write_text(
        "path,reference,mask,contrast frames,spacing\n"
        "runs/a.dcm,3,masks/a.png,0-5,0.3\n"
        "runs/b,,auto,,\n\n")
    a, b = read_manifest(tmp_path / "m.csv")
    assert a.path == str(tmp_path / "runs" / "a.dcm") and a.reference == "3"
    assert a.mask == str(tmp_path / "masks" / "a.png")
    assert a.contrast_frames == "0-5" and a.pixel_mm == 0.3
    assert b.reference is None and b.mask == "auto" and b.pixel_mm is None
    assert [r.name for r in discover_runs([tmp_path / "m.csv"])] == ["runs/a.dcm", "runs/b"]


def test_a_manifest_run_with_given_inputs(tmp_path):
    """Reference, contrasted frames and mask from the manifest reach the run."""
    ph = _phantom(0)
    _write_frames(tmp_path / "frames", ph.frames)
    cv2.imwrite(str(tmp_path / "mask.png"), ph.reference_mask.astype(np.uint8) * 255)
    (tmp_path / "m.csv").write_text(
        "path,reference,mask,contrast_frames,pixel_mm\n"
        f"frames,{ph.reference},mask.png,0-{N_CONTRAST - 1},0.25\n")
    out = tmp_path / "out"
    result = run_batch(discover_runs([tmp_path / "m.csv"]), ["static"], out, config=CONFIG,
                       preset="robust", workers=1, progress=False)
    row = result.rows[0]
    assert row["status"] == "ok", row["error"]
    assert row["reference"] == ph.reference and row["contrast_frames"] == f"0-{N_CONTRAST - 1}"
    assert not row["mask_auto"] and row["pixel_spacing_mm"] == 0.25 and row["unit"] == "mm"


@pytest.mark.parametrize(
    "content, match",
    [
        ("file,reference\nx,1\n", r"m\.csv: unknown manifest column 'file'"),
        ("reference\n1\n", r"m\.csv: the manifest has no 'path' column"),
        ("path,reference\n,1\n", r"m\.csv:2: empty path"),
        ("path,pixel_mm\nx,-1\n", r"m\.csv:2: pixel_mm: expected a positive pixel spacing"),
        ("", r"m\.csv: empty manifest"),
    ],
)
def test_bad_manifests_are_one_line_errors(tmp_path, content, match):
    (tmp_path / "m.csv").write_text(content)
    with pytest.raises(InputError, match=match):
        read_manifest(tmp_path / "m.csv")


def test_walk_rules(tmp_path):
    """A lone PNG (a mask) is no run; arrays, series and nested folders are; out is skipped."""
    (tmp_path / "a").mkdir()
    cv2.imwrite(str(tmp_path / "a" / "mask.png"), np.zeros((8, 8), np.uint8))
    np.save(tmp_path / "a" / "cine.npy", np.zeros((3, 8, 8), np.uint8))
    _write_frames(tmp_path / "a" / "out", np.zeros((2, 8, 8), np.uint8))
    runs = discover_runs([tmp_path / "a"], skip=[tmp_path / "a" / "out"])
    assert [(r.name, r.kind) for r in runs] == [("a/cine.npy", "array")]
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    with pytest.raises(InputError, match=r"empty: no run found"):
        discover_runs([tmp_path / "empty"])
    with pytest.raises(InputError, match=r"nothere: no such file or folder"):
        discover_runs([tmp_path / "nothere"])


def test_scheduler_address(monkeypatch):
    monkeypatch.delenv("MRC_DASK_SCHEDULER", raising=False)
    assert resolve_scheduler(None) is None
    monkeypatch.setenv("MRC_DASK_SCHEDULER", "tcp://10.1.2.3:8786")
    assert resolve_scheduler(None) == "tcp://10.1.2.3:8786"
    assert resolve_scheduler("tcp://h:1") == "tcp://h:1"
    with pytest.raises(InputError, match=r"^scheduler: expected an address such as tcp://"):
        resolve_scheduler("h:8786")
    monkeypatch.setenv("MRC_DASK_SCHEDULER", "nonsense")
    with pytest.raises(InputError, match=r"^MRC_DASK_SCHEDULER: expected an address"):
        resolve_scheduler(None)


def test_local_cluster_binds_to_localhost():
    with open_client(workers=1) as client:
        assert client.scheduler.address.startswith("tcp://127.0.0.1:")
        assert client.dashboard_link.startswith("http://127.0.0.1:")
        workers = client.scheduler_info(n_workers=-1)["workers"]
        assert all(w.startswith("tcp://127.0.0.1:") for w in workers)


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--method", "mrc,nope"], r"^--method: unknown method 'nope'"),
        (["--workers", "0"], r"^--workers: expected a positive int"),
        (["--scheduler", "localhost"], r"^--scheduler: expected an address"),
        (["--pixel-mm", "0"], r"^--pixel-mm: expected a positive number"),
        (["--confidence-probability", "1.5"], r"^--confidence-probability: expected a prob"),
        (["--confidence-hold", "-1"], r"^--confidence-hold: "),
        (["--confidence-threshold-mm", "0"], r"^--confidence-threshold-mm: expected a pos"),
    ],
)
def test_cli_rejects_bad_arguments_before_running(tmp_path, argv, match):
    (tmp_path / "in").mkdir()
    args = _parser().parse_args(["batch", str(tmp_path / "in"), "--out", str(tmp_path / "o"),
                                 *argv])
    with pytest.raises(InputError, match=match):
        args.func(args)


def test_cli_refuses_an_output_inside_nothing(tmp_path):
    from mrc.io.paths import OutputError

    (tmp_path / "in").mkdir()
    args = _parser().parse_args(["batch", str(tmp_path / "in"), "--out",
                                 str(tmp_path / "no" / "such" / "out")])
    with pytest.raises(OutputError, match=r"--out"):
        args.func(args)


def test_row_files_are_json(batch):
    _, out, result = batch
    for row in result.rows:
        stored = json.loads((out / "rows" / f"{row['key']}.json").read_text())
        assert stored["status"] == "ok" and stored["key"] == row["key"]


def test_real_run_protocol_scores_a_run_without_truth(archive, tmp_path):
    runs = [r for r in discover_runs([archive]) if r.kind in ("frames", "dicom")]
    result = run_batch(runs, ["static"], tmp_path / "out", config=CONFIG, preset="robust",
                       workers=1, progress=False, real_protocol=True)
    rows = {r["kind"]: r for r in result.rows}
    frames = rows["frames"]
    assert frames["status"] == "ok" and not frames["truth"], frames["error"]
    assert frames["scoring"].startswith("real-run protocol: train ")
    assert np.isfinite(frames["md_mean"]) and 0 <= frames["r_mean"] <= 1
    # the real XA cine has no contrast rise: evaluate-real takes every frame as contrasted
    xa = rows["dicom"]
    assert xa["status"] == "ok" and xa["scoring"] == "real-run protocol: train 0-4, test 5-11"
    assert np.isfinite(xa["md_mean"]) and xa["unit"] == "px"
    plain = run_batch(runs, ["static"], tmp_path / "out", config=CONFIG, preset="robust",
                      workers=1, progress=False)
    assert plain.ran == 2  # another protocol is another task


def test_an_existing_scheduler_runs_the_same_batch(tmp_path, monkeypatch):
    """--scheduler / MRC_DASK_SCHEDULER: the batch goes to that cluster's workers."""
    from mrc.phantom import write_phantom

    write_phantom(_phantom(3), tmp_path / "in" / "p3")
    runs = discover_runs([tmp_path / "in"])
    with open_client(workers=1) as cluster:
        monkeypatch.setenv("MRC_DASK_SCHEDULER", cluster.scheduler.address)
        result = run_batch(runs, ["static"], tmp_path / "out", config=CONFIG,
                           preset="robust", progress=False)
        assert result.workers == 1 and result.rows[0]["status"] == "ok"
        args = _parser().parse_args(["batch", str(tmp_path / "in"), "--out",
                                     str(tmp_path / "o2"), "--workers", "2"])
        with pytest.raises(InputError, match=r"^--workers: sizes the local cluster only"):
            args.func(args)


def test_dashboard_without_bokeh_is_refused_before_any_work(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",  # an environment without bokeh
                        lambda name, *a: None if name == "bokeh" else real(name, *a))
    (tmp_path / "in").mkdir()
    args = _parser().parse_args(["batch", str(tmp_path / "in"), "--out", str(tmp_path / "o"),
                                 "--dashboard"])
    with pytest.raises(InputError, match=r"^--dashboard: Dask's dashboard needs bokeh"):
        args.func(args)


def test_dashboard_when_asked_is_served_on_localhost():
    import socket
    import urllib.request

    with socket.socket() as sock:  # a free port for the dashboard
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with open_client(workers=1, dashboard=f"127.0.0.1:{port}") as client:
        link = client.dashboard_link
        assert link.startswith(f"http://127.0.0.1:{port}/")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/status", timeout=20) as resp:
            assert resp.status == 200
