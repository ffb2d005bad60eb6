"""The app's PACS steps against a real Orthanc: search (no identifiers), open a series into
the session's own cache, run, export SEG/SC/SR and store them back (STOW-RS)."""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import numpy as np
import pytest

from mrc.errors import InputError
from mrc.inputs import build_config
from mrc_viewer.app.controller import AppController
from mrc_viewer.app.live import run_live
from mrc_viewer.app.loading import search_pacs
from mrc_viewer.app.outputs import export_dicom_objects, save_session_review
from mrc_viewer.app.registry import RunQueue, SessionRegistry
from mrc_viewer.app.session import new_session
from tests.conftest import XA_CATHETER as XA
from tests.conftest import require_shared_data


@pytest.fixture(scope="module")
def orthanc(orthanc_xa):
    """The shared fixture's Orthanc holding the XA catheter run (tests/conftest.py)."""
    return orthanc_xa


def test_search_open_run_and_export_to_the_pacs(orthanc, tmp_path):
    import pydicom

    from mrc.pacs.dicom_out import read_segmentation_masks
    from mrc.pacs.dicomweb import find_series

    registry = SessionRegistry(tmp_path)
    ctl = AppController(root=tmp_path, registry=registry, runs=RunQueue())
    request = SimpleNamespace(session_hash="tab")
    s = registry.new("tab")
    s, text, choices = ctl.on_pacs_search(s, orthanc.dicomweb, "", "", request)
    assert "1 XA/RF series found (identifiers hidden)" in text
    label = choices["value"]
    assert label.startswith("XA series") and "12 frames" in label
    shared = pydicom.dcmread(require_shared_data(*XA), stop_before_pixels=True)
    assert str(shared.PatientID) not in label if shared.get("PatientID") else True
    out = ctl.on_pacs_open(s, label, request)
    assert out[0].loaded and out[0].n_frames == 12, out[1]
    assert (s.workdir / "dicomweb-cache").is_dir()  # the cache goes with the session
    assert s.source.startswith("dicomweb:")
    list(run_live(s, "mrc", build_config()))
    save_session_review(s, "dr a", 4.0, "fine")
    before = len(find_series(orthanc.dicomweb, modality=("SEG", "SR", "OT")))
    result = export_dicom_objects(s, "dr a", stow_url=orthanc.dicomweb,
                                  out_dir=tmp_path / "recordings")
    # Stored back on the series' own PACS: filed with the source study, as the CLI does.
    assert not result.deidentified and result.decision.reason == "same-server"
    assert any("filed with the source study" in n for n in result.notes), result.notes
    assert result.stored == len(result.paths) == 3
    with warnings.catch_warnings():  # the shared file's UIDs are not conformant
        warnings.simplefilter("ignore")
        seg = pydicom.dcmread(result.paths[0], stop_before_pixels=True)
        assert str(seg.StudyInstanceUID) == str(shared.StudyInstanceUID)
    np.testing.assert_array_equal(read_segmentation_masks(result.paths[0]), s.run.masks)
    assert len(find_series(orthanc.dicomweb, modality=("SEG", "SR", "OT"))) > before
    # Files only (no store): de-identified.
    files = export_dicom_objects(s, "dr a", out_dir=tmp_path / "files-only")
    assert files.deidentified and files.stored == 0


def test_pacs_panel_errors_are_one_line(tmp_path):
    s = new_session(tmp_path)
    with pytest.raises(InputError, match="no server URL"):
        search_pacs("  ")
    from mrc.errors import MRCError

    with pytest.raises(MRCError) as info:
        search_pacs("http://127.0.0.1:9/dicom-web")  # nothing listens on port 9
    assert "\n" not in str(info.value)
    ctl = AppController(root=tmp_path, registry=SessionRegistry(tmp_path),
                        runs=RunQueue())
    with pytest.warns(UserWarning, match="pick a series first"):
        out = ctl.on_pacs_open(s, None, SimpleNamespace(session_hash=None))
    assert "pick a series first" in out[1]


def test_batch_takes_a_dicomweb_series(orthanc, tmp_path, capsys):
    from mrc.batch import read_table
    from mrc.cli import main
    from mrc.pacs.dicomweb import find_series

    spec = find_series(orthanc.dicomweb)[0].spec
    out = tmp_path / "results"
    argv = ["batch", spec, "--method", "static", "--out", str(out), "--workers", "1"]
    assert main(argv) == 0, capsys.readouterr().err
    rows = read_table(out).to_pylist()
    assert len(rows) == 1 and rows[0]["status"] == "ok" and rows[0]["n_frames"] == 12
    assert rows[0]["run"].startswith("dicomweb/") and "1.2." not in rows[0]["run"]
    capsys.readouterr()
    assert main(argv) == 0  # again: the finished task is skipped
    assert "1 already finished, 0 to run" in capsys.readouterr().err
