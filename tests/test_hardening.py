"""Hardening of every input and output path of ``mrc compensate`` and ``mrc-viewer run``.

The bad-input corpus (:mod:`bad_inputs`, 80+ kinds) runs through both commands: each run
ends as one line on stderr naming the file and a remedy, exit code 1, no traceback, no hang
(the kinds that could block run in a child process with a timeout). Then: outputs checked
before any work, disk full and read-only folders, nothing left behind by a failed run,
file names that are not UTF-8, the memory limit, and pydicom's decoder logs.

See docs/HARDENING.md.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import mrc.cli
import mrc_viewer.cli
from mrc.errors import InputError, MRCError, SequenceError
from mrc.io import OutputError, check_output_file, check_output_folder, load_sequence
from mrc.io.limits import default_memory_limit, parse_size, resolve_memory_limit
from mrc.io.paths import atomic_write
from tests._threads import run_in_threads
from tests.bad_inputs import (
    CORPUS,
    BadCase,
    dicom_dataset,
    jpeg_baseline_dicom,
    png_bomb,
    random_frames,
    save_dicom,
)

ROOT = Path(__file__).resolve().parents[1]
# The corpus runs under a fixed limit so that its "too large" kinds are refused on any
# machine (the default is half of the available memory).
CORPUS_LIMIT = "4G"
COMMANDS = ("compensate", "viewer")
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


@pytest.fixture(autouse=True)
def _fresh_logging(monkeypatch):
    """Each main() call installs its stderr handler on the current (captured) stream."""
    root = logging.getLogger()
    saved = root.handlers[:]
    root.handlers.clear()
    monkeypatch.setenv("MRC_MEMORY_LIMIT", CORPUS_LIMIT)
    yield
    root.handlers[:] = saved


def _argv(command: str, case: BadCase, folder: Path, name: str) -> list[str]:
    if command == "compensate":
        out = case.out if case.out is not None else str(folder / f"run-{name}.npz")
        return ["compensate", case.input, *case.extra, "--out", out]
    out = case.out if case.out is not None else str(folder / f"rec-{name}.rrd")
    return ["run", case.input, *case.extra, "--save", out]


def _check_line(err: str, command: str, case: BadCase) -> None:
    prog = "mrc" if command == "compensate" else "mrc-viewer"
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line, got {len(lines)}:\n{err}"
    line = lines[0]
    assert line.startswith(f"{prog}: error: "), line
    assert case.shown in line, f"{case.shown!r} not named in {line!r}"
    assert re.search(case.match, line), f"{case.match!r} not in {line!r}"
    assert re.search(r": [^;]+; \S", line), f"no remedy after the problem in {line!r}"


def _nothing_left(folder: Path, name: str) -> None:
    left = [
        p.name for p in folder.rglob("*")
        if p.name.startswith((f"run-{name}", f"rec-{name}"))
        or p.name.endswith((".partial.rrd", ".tmp"))
        or p.name.endswith("-mask.png")
    ]
    assert not left, f"left behind: {left}"


IN_PROCESS = [k for k in CORPUS if not k.make.__name__.endswith(
    ("_fifo", "_dev_zero", "_link_dev_zero"))]
CHILD = [k for k in CORPUS if k not in IN_PROCESS]


def test_corpus_has_at_least_60_kinds() -> None:
    assert len(CORPUS) >= 60
    assert len({k.name for k in CORPUS}) == len(CORPUS)


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("kind", IN_PROCESS, ids=[k.name for k in IN_PROCESS])
def test_bad_input_is_one_line_with_the_file_and_a_remedy(
    kind, command: str, tmp_path: Path, capfd
) -> None:
    case = kind.make(tmp_path)
    assert not case.child
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()
              and not p.is_symlink()}
    main = mrc.cli.main if command == "compensate" else mrc_viewer.cli.main
    code = main(_argv(command, case, tmp_path, kind.name))
    err = capfd.readouterr().err
    assert code == 1, err
    _check_line(err, command, case)
    _nothing_left(tmp_path, kind.name)
    for p, data in before.items():  # no input was changed (the output-is-input kinds)
        assert p.read_bytes() == data, f"{p.name} was modified"


def test_inputs_that_could_block_are_refused_without_opening_them(tmp_path: Path) -> None:
    """FIFOs and devices, in child processes run together, each under a timeout."""
    jobs = []
    for kind in CHILD:
        folder = tmp_path / kind.name
        folder.mkdir()
        case = kind.make(folder)
        for command in COMMANDS:
            argv = _argv(command, case, folder, kind.name)
            module = "mrc.cli" if command == "compensate" else "mrc_viewer.cli"
            code = f"import sys; from {module} import main; sys.exit(main(sys.argv[1:]))"
            env = {**os.environ, "MRC_MEMORY_LIMIT": CORPUS_LIMIT}
            proc = subprocess.Popen(
                [sys.executable, "-c", code, *argv], cwd=folder, env=env,
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            )
            jobs.append((kind, command, case, proc))
    assert len(jobs) >= 8
    failures = []
    for kind, command, case, proc in jobs:
        try:
            _, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            failures.append(f"{kind.name} ({command}): hung")
            continue
        try:
            assert proc.returncode == 1, err
            _check_line(err, command, case)
        except AssertionError as exc:
            failures.append(f"{kind.name} ({command}): {exc}")
    assert not failures, "\n".join(failures)


# --------------------------------------------------------------------------- outputs


@pytest.fixture()
def good_npy(tmp_path: Path) -> Path:
    p = tmp_path / "cine.npy"
    np.save(p, random_frames(6, 32, 32, seed=1))
    return p


def test_output_is_checked_before_the_sequence_is_read(
    good_npy: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    def refuse(*_a, **_k):
        raise AssertionError("the sequence was read before --out was checked")

    monkeypatch.setattr("mrc.io.load_sequence", refuse)
    folder = tmp_path / "adir"
    folder.mkdir()
    assert mrc.cli.main(["compensate", str(good_npy), "--out", str(folder)]) == 1
    assert mrc_viewer.cli.main(["run", str(good_npy), "--save", str(folder)]) == 1
    assert mrc.cli.main(["phantom", str(good_npy)]) == 1  # a file, not a folder
    err = capsys.readouterr().err
    assert err.count("is an existing folder") == 2
    assert "OUT_DIR exists and is not a folder" in err


def test_same_dicom_as_input_and_output_is_refused_and_unchanged(
    tmp_path: Path, capsys
) -> None:
    p = save_dicom(dicom_dataset(random_frames(4, 32, 32)), tmp_path / "same.dcm")
    data = p.read_bytes()
    assert mrc.cli.main(["compensate", str(p), "--out", str(p)]) == 1
    assert "--out is the input" in capsys.readouterr().err
    assert p.read_bytes() == data


def test_evaluate_csv_checked_first(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run.npz"
    run.write_bytes(b"anything")
    assert mrc.cli.main(["evaluate", str(run), str(tmp_path), "--csv", str(run)]) == 1
    assert "--csv is the input" in capsys.readouterr().err
    assert run.read_bytes() == b"anything"


@pytest.mark.parametrize("where", ["/proc/x", "/sys/mrc-out", "/dev/mrc-out"])
def test_system_folders_are_refused_as_outputs(where: str) -> None:
    with pytest.raises(OutputError, match=r"under /(proc|sys|dev), a system folder"):
        check_output_file(where, name="out")
    with pytest.raises(OutputError, match=r"system folder"):
        check_output_folder(where, name="out")


def test_output_folder_rules(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match=r"exists and is not a folder"):
        check_output_folder(tmp_path / "f", name="OUT_DIR")
    with pytest.raises(OutputError, match=r"the parent .* does not exist"):
        check_output_folder(tmp_path / "a" / "b", name="OUT_DIR")
    with pytest.raises(OutputError, match=r"is the input"):
        check_output_folder(tmp_path, inputs=[tmp_path], name="out")
    assert check_output_folder(tmp_path / "new", name="OUT_DIR") == tmp_path / "new"
    assert not (tmp_path / "new").exists()  # checked, not created
    assert not list(tmp_path.glob(".mrc-write-check*"))  # the probe is removed


def test_a_read_only_file_system_is_refused_up_front(tmp_path: Path, monkeypatch) -> None:
    import tempfile

    def erofs(*_a, **_k):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(tempfile, "mkstemp", erofs)
    with pytest.raises(OutputError, match=r"cannot write in .*read-only file system"):
        check_output_file(tmp_path / "run.npz", name="out")


@pytest.mark.skipif(IS_ROOT, reason="root writes into a read-only folder anyway")
def test_a_read_only_folder_is_refused_up_front(
    good_npy: Path, tmp_path: Path, capsys
) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert mrc.cli.main(["compensate", str(good_npy), "--out", str(ro / "r.npz")]) == 1
        assert "permission denied" in capsys.readouterr().err
    finally:
        ro.chmod(0o755)


def test_disk_full_during_the_write_keeps_the_previous_output(
    tmp_path: Path, monkeypatch
) -> None:
    dest = tmp_path / "result.csv"
    dest.write_text("previous\n")

    def full(tmp: Path) -> None:
        tmp.write_text("half")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OutputError, match=r"disk full .* previous file is unchanged; free") as e:
        atomic_write(dest, full, name="csv")
    assert isinstance(e.value, OSError) and isinstance(e.value, MRCError)
    assert dest.read_text() == "previous\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.csv"]


def test_disk_full_in_compensate_is_one_line(
    phantom_dir: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    out = tmp_path / "r.npz"
    out.write_bytes(b"previous run")

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("mrc.io.runs.np.savez_compressed", full)
    code = mrc.cli.main(["compensate", str(phantom_dir), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert err.count("\n") == 1 and "disk full" in err and "r.npz" in err
    assert out.read_bytes() == b"previous run"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.npz"]


def test_disk_full_in_the_phantom_writer_is_one_line(
    tmp_path: Path, monkeypatch, capsys
) -> None:
    def full(_ph, out_dir):
        raise OSError(errno.ENOSPC, "No space left on device", str(Path(out_dir) / "truth.npz"))

    monkeypatch.setattr("mrc.phantom.write_phantom", full)
    code = mrc.cli.main(["phantom", str(tmp_path / "ph"), "--frames", "20", "--contrast", "8"])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1
    assert "truth.npz: disk full" in err and "free some space" in err


def test_disk_full_when_the_recording_is_renamed(
    phantom_dir: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    import mrc_viewer.record.sinks as sinks

    real_replace = os.replace

    def full(src, dst):
        if str(src).endswith(".partial.rrd"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_replace(src, dst)

    monkeypatch.setattr(sinks.os, "replace", full)
    out = tmp_path / "r.rrd"
    code = mrc_viewer.cli.main(["run", str(phantom_dir), "--save", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1 and "disk full" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_a_failed_run_leaves_no_automatic_mask(
    phantom_dir: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    def boom(*_a, **_k):
        raise MRCError("the run failed")

    monkeypatch.setattr(mrc.cli, "run_sequence", boom)
    out = tmp_path / "auto.npz"
    assert mrc.cli.main(["compensate", str(phantom_dir), "--mask", "auto", "--out",
                         str(out)]) == 1
    assert "the run failed" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- file names


def test_a_file_name_that_is_not_utf8_runs_and_records(
    phantom_dir: Path, tmp_path: Path, capsys
) -> None:
    folder = Path(os.fsdecode(os.fsencode(tmp_path) + b"/caf\xe9-seq"))
    shutil.copytree(phantom_dir, folder)
    out = tmp_path / "rec.rrd"
    code = mrc_viewer.cli.main(["run", str(folder), "--save", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert out.is_file() and not list(tmp_path.glob("*.partial.rrd"))
    assert "caf\ufffd-seq" in captured.out


def test_a_recording_path_that_is_not_utf8_is_refused_first(
    phantom_dir: Path, tmp_path: Path, capsys
) -> None:
    out = Path(os.fsdecode(os.fsencode(tmp_path) + b"/r\xff.rrd"))
    assert mrc_viewer.cli.main(["run", str(phantom_dir), "--save", str(out)]) == 1
    err = capsys.readouterr().err
    assert "not valid UTF-8" in err and err.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- memory


def test_memory_limit_sources(monkeypatch) -> None:
    assert parse_size("512M") == 512 * 2**20 and parse_size("1.5G") == 3 * 2**29
    with pytest.raises(InputError, match=r"memory_limit: expected a size"):
        parse_size("lots")
    assert resolve_memory_limit("2G") == (2 * 2**30, "memory_limit")
    monkeypatch.setenv("MRC_MEMORY_LIMIT", "3G")
    assert resolve_memory_limit() == (3 * 2**30, "MRC_MEMORY_LIMIT")
    monkeypatch.delenv("MRC_MEMORY_LIMIT")
    limit, source = resolve_memory_limit()
    assert source == "half of the available memory" and limit == default_memory_limit()
    meminfo = Path("/proc/meminfo")
    if meminfo.is_file():
        kb = next(int(ln.split()[1]) for ln in meminfo.read_text().splitlines()
                  if ln.startswith("MemAvailable:"))
        assert abs(limit - kb * 1024 // 2) < 0.2 * kb * 1024  # memory moves a little


@pytest.mark.parametrize("fmt", ["dcm", "npy", "png", "avi"])
def test_memory_limit_refuses_before_decoding_and_accepts_below(
    fmt: str, tmp_path: Path
) -> None:
    import cv2

    frames = random_frames(8, 64, 64, seed=2)  # 32 KiB
    path = tmp_path / f"cine.{fmt}"
    if fmt == "dcm":
        save_dicom(dicom_dataset(frames), path)
    elif fmt == "npy":
        np.save(path, frames)
    elif fmt == "png":
        path = tmp_path / "pngs"
        path.mkdir()
        for i, f in enumerate(frames):
            cv2.imwrite(str(path / f"f{i}.png"), f)
    else:
        vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 64), False)
        for f in frames:
            vw.write(f)
        vw.release()
    with pytest.raises(SequenceError, match=r"above the limit of 16\.0 KiB \(memory_limit\)"):
        load_sequence(path, memory_limit="16K")
    assert load_sequence(path, memory_limit="1M").frames.shape == (8, 64, 64)


def test_three_30000_pixel_pngs_are_refused_without_decoding(tmp_path: Path) -> None:
    """The probe's bomb: three real 30000x30000 PNGs (about 0.9 MB each), in a child."""
    folder = tmp_path / "bombs"
    folder.mkdir()
    png_bomb(folder / "frame0.png", 30000, 30000)
    for i in (1, 2):
        shutil.copy(folder / "frame0.png", folder / f"frame{i}.png")
    code = (
        "import resource, sys\n"
        "from mrc.io import load_sequence\n"
        "from mrc.errors import SequenceError\n"
        "try:\n"
        f"    load_sequence({str(folder)!r})\n"
        "except SequenceError as exc:\n"
        "    print(exc)\n"
        # VmHWM is this process's own peak; ru_maxrss may include the parent's at fork.
        "hwm = [ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmHWM')]\n"
        "print(hwm[0] if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MRC_MEMORY_LIMIT"}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, env=env, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    message, peak_kb = res.stdout.strip().splitlines()
    assert "frame0.png: image header declares a frame of 900,000,000 pixels" in message
    assert int(peak_kb) < 600 * 1024  # refused from the header: nothing decoded


# --------------------------------------------------------------------------- decoders


def test_decoder_failures_reach_no_handler_and_no_terminal(tmp_path: Path, capfd) -> None:
    seen: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            seen.append(record)

    handler = Keep(logging.DEBUG)
    root = logging.getLogger()
    root.addHandler(handler)
    old = root.level
    root.setLevel(logging.DEBUG)
    try:
        for kind in ("scan", "garbage", "short"):
            p = jpeg_baseline_dicom(tmp_path / f"{kind}.dcm", random_frames(3, 64, 64),
                                    corrupt=kind)
            with pytest.raises(SequenceError, match=r"cannot decode the \(7FE0,0010\)"):
                load_sequence(p)
    finally:
        root.removeHandler(handler)
        root.setLevel(old)
    err = capfd.readouterr().err
    assert err == "", err  # neither the decoder's traceback nor libjpeg's "Corrupt JPEG"
    assert not [r for r in seen if r.name.startswith("pydicom")]
    assert not [r for r in seen if r.exc_info]


def test_a_good_jpeg_baseline_cine_still_loads(tmp_path: Path) -> None:
    frames = random_frames(3, 64, 64)
    seq = load_sequence(jpeg_baseline_dicom(tmp_path / "ok.dcm", frames))
    assert seq.frames.shape == (3, 64, 64) and seq.frames.dtype == np.uint8


def test_a_decoder_that_aborts_the_process_is_contained(tmp_path: Path, monkeypatch) -> None:
    """python-gdcm aborts on some damaged JPEG streams (found by benchmarks/bench_fuzz.py):
    gdcm decodes in a forked child, whose death becomes one SequenceError."""
    from pydicom.dataset import Dataset

    if not hasattr(os, "fork"):
        pytest.skip("no os.fork on this platform: gdcm decodes in the process")
    p = jpeg_baseline_dicom(tmp_path / "abort.dcm", random_frames(2, 32, 32))

    def abort(self):
        os.abort()  # what gdcm's std::terminate does, in the child only

    monkeypatch.setattr("mrc.io.dicom._plugins", lambda ds: ("gdcm",))
    monkeypatch.setattr(Dataset, "pixel_array", property(abort))
    with pytest.raises(SequenceError, match=r"abort\.dcm: the pixel data decoder crashed "
                                            r"\(signal 6\).*; the file is damaged"):
        load_sequence(p)


def test_concurrent_decodes_restore_the_logger_and_stderr(tmp_path: Path) -> None:
    """The app loads in several threads: the silencing never leaves fd 2 or pydicom's
    logger changed behind it."""
    paths = [jpeg_baseline_dicom(tmp_path / f"{i}.dcm", random_frames(4, 64, 64, seed=i),
                                 corrupt="scan" if i % 2 else None) for i in range(6)]
    before = os.fstat(2)
    errors: list[BaseException] = []

    def load(p: Path) -> None:
        for _ in range(3):
            try:
                load_sequence(p)
            except SequenceError:
                pass
            except BaseException as exc:  # pragma: no cover - reported below
                errors.append(exc)

    run_in_threads(load, [(p,) for p in paths], timeout_s=120)
    assert not errors
    after = os.fstat(2)
    assert (after.st_ino, after.st_dev) == (before.st_ino, before.st_dev)
    assert logging.getLogger("pydicom").propagate is True


def test_rerun_write_failures_become_os_errors(tmp_path: Path, monkeypatch) -> None:
    from mrc_viewer.record.sinks import _rerun_os_error

    exc = RuntimeError("Failed to encode LogMsg: Failed to write: No space left on device "
                       "(os error 28)")
    assert _rerun_os_error(exc, tmp_path / "r.rrd").errno == errno.ENOSPC
    stopped = RuntimeError("File-writer thread shut down prematurely")

    class Full:
        f_bavail, f_frsize = 0, 4096

    monkeypatch.setattr(os, "statvfs", lambda _p: Full())
    assert _rerun_os_error(stopped, tmp_path / "r.rrd").errno == errno.ENOSPC
    assert _rerun_os_error(RuntimeError("something else"), tmp_path) is None


@contextlib.contextmanager
def _tmpfs(mnt: Path, options: str) -> Iterator[Path]:
    """A tmpfs mounted at the new folder ``mnt`` with ``options`` until the block ends
    (root only, where mounting is allowed; the test is skipped elsewhere)."""
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(mnt)],
                         capture_output=True)
    if res.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


@pytest.fixture()
def tiny_disk(tmp_path: Path):
    """A 200 KiB tmpfs, filled up (root only, where mounting is allowed): a real full disk."""
    with _tmpfs(tmp_path / "tiny", "size=200k") as mnt:
        yield mnt


def test_a_real_full_disk_keeps_every_previous_output(
    tiny_disk: Path, phantom_dir: Path, tmp_path: Path
) -> None:
    good = tmp_path / "good.npz"
    assert subprocess.run([sys.executable, "-c", "import sys; from mrc.cli import main; "
                           "sys.exit(main(sys.argv[1:]))", "compensate", str(phantom_dir),
                           "--out", str(good)], capture_output=True).returncode == 0
    for name in ("run.npz", "rec.rrd", "s.csv"):
        (tiny_disk / name).write_text("previous")
    with open(tiny_disk / "filler", "wb") as fh, contextlib.suppress(OSError):
        fh.write(bytes(1 << 20))
    runs = {
        "run.npz": ("mrc.cli", ["compensate", str(phantom_dir), "--out",
                                str(tiny_disk / "run.npz")]),
        "rec.rrd": ("mrc_viewer.cli", ["run", str(phantom_dir), "--save",
                                       str(tiny_disk / "rec.rrd")]),
        "s.csv": ("mrc.cli", ["evaluate", str(good), str(phantom_dir), "--csv",
                              str(tiny_disk / "s.csv")]),
    }
    for name, (module, argv) in runs.items():
        code = f"import sys; from {module} import main; sys.exit(main(sys.argv[1:]))"
        res = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True,
                             text=True, timeout=300)
        assert res.returncode == 1, res.stderr
        assert "Traceback" not in res.stderr
        assert f"{name}: cannot write (disk full" in res.stderr
        assert (tiny_disk / name).read_text() == "previous"
    assert sorted(p.name for p in tiny_disk.iterdir()) == ["filler", "rec.rrd", "run.npz",
                                                          "s.csv"]


def test_a_real_read_only_mount_is_refused_before_any_work(
    tmp_path: Path, good_npy: Path, monkeypatch, capsys
) -> None:
    with _tmpfs(tmp_path / "ro", "ro,size=64k") as mnt:
        def refuse(*_a, **_k):
            raise AssertionError("the sequence was read before the output was checked")

        monkeypatch.setattr("mrc.io.load_sequence", refuse)
        assert mrc.cli.main(["compensate", str(good_npy), "--out", str(mnt / "r.npz")]) == 1
        assert mrc_viewer.cli.main(["run", str(good_npy), "--save", str(mnt / "r.rrd")]) == 1
        assert mrc.cli.main(["phantom", str(mnt / "ph")]) == 1
        err = capsys.readouterr().err
        assert err.count("read-only file system") == 3 and "Traceback" not in err


# --------------------------------------------------------------------------- interrupts

_ROOT = Path(__file__).resolve().parents[1]


def _entry(code: str, *args: str) -> subprocess.Popen:
    """``python -c code args`` with the source tree first on the path (as installed)."""
    env = {**os.environ, "PYTHONPATH": str(_ROOT)}
    return subprocess.Popen([sys.executable, "-c", code, *args], cwd=_ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize(("entry", "prog"), [("mrc", "mrc"), ("mrc_viewer", "mrc-viewer")])
def test_ctrl_c_inside_a_start_up_import_is_one_line(entry: str, prog: str) -> None:
    # A KeyboardInterrupt raised inside the import of numpy, as a Ctrl-C there does.
    code = (
        "import builtins, sys, _mrc_entry\n"
        "real = builtins.__import__\n"
        "def imp(name, *a, **k):\n"
        "    if name == 'numpy':\n"
        "        raise KeyboardInterrupt\n"
        "    return real(name, *a, **k)\n"
        "builtins.__import__ = imp\n"
        f"sys.exit(_mrc_entry.{entry}())\n"
    )
    p = _entry(code, "--version")
    out, err = p.communicate(timeout=120)
    assert (p.returncode, err, out) == (130, f"{prog}: interrupted\n", "")


@pytest.mark.parametrize(("entry", "prog"), [("mrc", "mrc"), ("mrc_viewer", "mrc-viewer")])
def test_sigint_during_start_up_is_one_line_and_130(entry: str, prog: str, phantom_dir,
                                                    tmp_path: Path) -> None:
    import signal

    args = (["compensate", str(phantom_dir), "--out", str(tmp_path / "r.npz")] if entry == "mrc"
            else ["run", str(phantom_dir), "--save", str(tmp_path / "r.rrd")])
    code = ("import sys, _mrc_entry\nprint('ready', flush=True)\n"
            f"sys.exit(_mrc_entry.{entry}())\n")
    p = _entry(code, *args)
    assert p.stdout.readline() == "ready\n"
    p.send_signal(signal.SIGINT)  # the entry point is importing numpy, OpenCV, ...
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert err == f"{prog}: interrupted\n", err
    assert not list(tmp_path.glob(".*.tmp"))


def test_a_killed_runs_temporaries_of_the_same_output_are_removed(tmp_path: Path) -> None:
    from mrc.io.paths import atomic_write

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    pid = int(dead.stdout)  # a process that has ended
    out = tmp_path / "run.npz"
    stale = tmp_path / f".run.npz.{pid}.k1ll3d.tmp"
    mine = tmp_path / f".run.npz.{os.getpid()}.running.tmp"  # this process: kept
    alive = tmp_path / ".run.npz.1.other.tmp"  # pid 1 is alive: kept
    other = tmp_path / f".other.npz.{pid}.k1ll3d.tmp"  # another output: kept
    for p in (stale, mine, alive, other):
        p.write_bytes(b"partial")
    names: list[str] = []
    atomic_write(out, lambda tmp: (names.append(tmp.name), tmp.write_bytes(b"done")))
    assert out.read_bytes() == b"done"
    assert not stale.exists() and mine.exists() and alive.exists() and other.exists()
    assert names[0].startswith(f".run.npz.{os.getpid()}.") and names[0].endswith(".tmp")
