"""``pip install mrc`` without extras: a wheel and an sdist build, and the engine runs alone.

The wheel is built from the sdist (``python -m build``), both from a copy of the files git
tracks or would track (what a fresh clone has, with the working tree's changes), and
installed with its dependencies from the package index this machine's pip is configured
with into a new virtual environment that sees no other site-packages. There ``import mrc``,
``mrc phantom``, ``mrc compensate`` and ``mrc evaluate`` must work while Gradio, Dask,
Rerun and the PACS clients are not installed at all; the commands that need an extra say
which one in one line (slow). The same messages are also checked here, fast, with one
module hidden from this environment.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
import textwrap
import venv
import zipfile
from pathlib import Path

import pytest

import mrc
from mrc._extras import EXTRAS, MissingExtraError, require

ROOT = Path(__file__).resolve().parents[1]
OPTIONAL = ("gradio", "gradio_rerun", "rerun", "dask", "distributed", "pyarrow", "bokeh",
            "highdicom", "dicomweb_client", "matplotlib")

# Run by the clean environment's Python: the CLI in-process, then what it imported.
_PROBE = textwrap.dedent("""
    import importlib.metadata, importlib.util, json, sys
    import mrc
    from mrc.cli import main
    out = sys.argv[1]
    codes = [
        main(["phantom", out + "/p", "--frames", "24", "--contrast", "8"]),
        main(["compensate", out + "/p", "--out", out + "/run.npz"]),
        main(["evaluate", out + "/run.npz", out + "/p"]),
    ]
    optional = json.loads(sys.argv[2])
    print(json.dumps({
        "codes": codes,
        "version": mrc.__version__,
        "metadata_version": importlib.metadata.version("mrc"),
        "imported": [m for m in optional if m in sys.modules],
        "installed": [m for m in optional if importlib.util.find_spec(m) is not None],
        "file": mrc.__file__,
    }))
""")


def _run(cmd: list[str], *, cwd: Path, timeout: float = 240.0) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout, check=False)
    return proc


def _check(proc: subprocess.CompletedProcess, what: str) -> str:
    assert proc.returncode == 0, f"{what} failed ({proc.returncode}):\n{proc.stderr[-3000:]}"
    return proc.stdout


@pytest.fixture(scope="module")
def clean_install(tmp_path_factory) -> dict:
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs the git checkout (the files a fresh clone has)")
    tmp = tmp_path_factory.mktemp("install")
    listed = _check(_run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                         cwd=ROOT), "git ls-files")
    src = tmp / "src"
    for name in filter(None, listed.split("\0")):
        f = ROOT / name
        if f.is_file():  # files deleted in the working tree are left out
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, src / name)
    dist = tmp / "dist"
    _check(_run([sys.executable, "-m", "build", "--outdir", str(dist), str(src)], cwd=tmp),
           "python -m build")
    env_dir = tmp / "venv"
    venv.create(env_dir, with_pip=True, system_site_packages=False, clear=True)
    py = env_dir / "bin" / "python"
    wheel = next(dist.glob("mrc-*.whl"))
    _check(_run([str(py), "-m", "pip", "install", "--quiet", str(wheel)], cwd=tmp),
           "pip install mrc (no extras)")
    work = tmp / "work"
    work.mkdir()
    out = _check(_run([str(py), "-c", _PROBE, str(work), json.dumps(OPTIONAL)], cwd=work),
                 "the probe")
    return {"probe": json.loads(out.strip().splitlines()[-1]), "dist": dist, "py": py,
            "bin": env_dir / "bin", "work": work}


@pytest.mark.slow
def test_wheel_and_sdist_carry_the_package_data(clean_install):
    dist = clean_install["dist"]
    (sdist,) = dist.glob("mrc-*.tar.gz")
    (wheel,) = dist.glob("mrc-*.whl")
    with tarfile.open(sdist) as tar:
        in_sdist = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
    with zipfile.ZipFile(wheel) as whl:
        in_wheel = set(whl.namelist())
    for data in ("mrc/data/confidence.json", "mrc/phantom/data/liver_tace_dataset1.npz",
                 "mrc/py.typed"):
        assert data in in_sdist
        assert data in in_wheel
    assert "README.md" in in_sdist and "pyproject.toml" in in_sdist


@pytest.mark.slow
def test_engine_runs_without_any_extra(clean_install):
    probe = clean_install["probe"]
    assert probe["codes"] == [0, 0, 0]
    assert str(clean_install["py"].parent.parent) in probe["file"]  # not this checkout
    assert probe["installed"] == []  # gradio, dask, rerun and the rest: not even installed
    assert probe["imported"] == []
    assert probe["version"] == probe["metadata_version"] == mrc.__version__


@pytest.mark.slow
@pytest.mark.parametrize(
    ("command", "extra"),
    [
        (["mrc", "batch", "IN", "--out", "OUT"], "batch"),
        (["mrc", "export-dicom", "run.npz", "--source", "x.dcm", "--out", "OUT"], "pacs"),
        (["mrc", "evaluate-suite", "--out", "OUT"], "plots"),
        (["mrc-viewer", "run", "p"], "viewer"),
        (["mrc-viewer", "app"], "app"),
    ],
)
def test_a_missing_extra_is_named_in_one_line(clean_install, command, extra):
    assert extra in EXTRAS
    exe = clean_install["bin"] / command[0]
    proc = _run([str(exe), *command[1:]], cwd=clean_install["work"], timeout=60)
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"{command[0]}: error: ")
    assert f"pip install 'mrc[{extra}]'" in lines[0]


@pytest.mark.slow
def test_versions_are_reported(clean_install):
    for exe in ("mrc", "mrc-viewer"):
        proc = _run([str(clean_install["bin"] / exe), "--version"], cwd=clean_install["work"],
                    timeout=60)
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.strip() == f"{exe} {mrc.__version__}"


# In this environment, with one module hidden (fast; the clean install above is the proof).

def test_require_names_the_extra_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "gradio", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'mrc\[app\]'") as info:
        require("app", "gradio")
    assert isinstance(info.value, ImportError) and info.value.name == "gradio"


def test_require_passes_a_broken_dependency_through(tmp_path, monkeypatch):
    (tmp_path / "mrc_probe_broken.py").write_text("import mrc_probe_no_such_dependency\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ModuleNotFoundError) as info:
        require("viewer", "mrc_probe_broken")
    assert not isinstance(info.value, MissingExtraError)
    assert info.value.name == "mrc_probe_no_such_dependency"


@pytest.mark.parametrize(
    ("hidden", "argv", "extra"),
    [
        ("distributed", ["batch", "IN", "--out", "OUT"], "batch"),
        ("highdicom", ["export-dicom", "run.npz", "--source", "x.dcm", "--out", "OUT"], "pacs"),
        ("matplotlib", ["evaluate-suite", "--out", "OUT"], "plots"),
    ],
)
def test_mrc_stops_before_any_work_without_the_extra(monkeypatch, tmp_path, capsys, hidden,
                                                      argv, extra):
    from mrc.cli import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(sys.modules, hidden, None)
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mrc: error: ")
    assert f"pip install 'mrc[{extra}]'" in err[0]
    assert not (tmp_path / "OUT").exists()


@pytest.mark.parametrize(("hidden", "argv", "extra"),
                         [("rerun", ["run", "seq"], "viewer"), ("gradio", ["app"], "app")])
def test_mrc_viewer_names_the_missing_extra(monkeypatch, capsys, hidden, argv, extra):
    from mrc_viewer.cli import main

    monkeypatch.setitem(sys.modules, hidden, None)
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mrc-viewer: error: ")
    assert f"pip install 'mrc[{extra}]'" in err[0]


def test_import_mrc_viewer_loads_no_rerun():
    code = ("import sys, mrc, mrc_viewer; "
            "assert mrc_viewer.__version__ == mrc.__version__; "
            "print(sorted(m for m in ('rerun', 'gradio', 'dask', 'highdicom') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stdout
    assert out.strip() == "[]"
