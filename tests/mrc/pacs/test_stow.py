"""Results stored back where they belong (issue 27, item 10; mrc/pacs/dicom_out.py).

A result stored (``--stow``) on the DICOMweb server its ``dicomweb:`` source came from is
filed with the source study, under the patient's own ID; stored elsewhere, or written as
files only, it is de-identified; the command says which it did. Against a real Orthanc with
its DICOMweb plugin on 127.0.0.1 (tests/_orthanc.py; skipped with the reason when it is not
installed), the objects checked with dicom3tools' dciodvfy when it is installed. The
decision itself (same server, other server, files) is tested in tests/mrc/pacs/test_dicom_out.py.
"""

from __future__ import annotations

import warnings

import numpy as np
import pydicom
import pytest

from mrc.cli import main
from mrc.pacs import find_series, retrieve_series
from mrc.pacs.dicom_out import read_segmentation_masks
from tests._dicom3tools import (
    dicom3tools_missing,
    find_dicom3tools,
    inherited_uids,
    verifier_errors,
)
from tests._orthanc import (
    orthanc_missing,
    patient_copy,
    patients,
    running_orthanc,
    study_modalities,
    upload,
)
from tests.conftest import require_shared_data

XA = ("xa", "XA-MONO2-8-12x-catheter.dcm")


@pytest.fixture(autouse=True)
def site(tmp_path, monkeypatch) -> None:
    """A throw-away site: its pseudonym key file and DICOMweb cache (never the user's)."""
    monkeypatch.delenv("MRC_PSEUDONYM_KEY", raising=False)
    monkeypatch.setenv("MRC_PSEUDONYM_KEY_FILE", str(tmp_path / "site" / "pseudonym.key"))
    monkeypatch.setenv("MRC_DICOMWEB_CACHE", str(tmp_path / "cache"))


def test_stow_back_files_the_result_with_the_source_study(tmp_path, capsys) -> None:
    """Loaded from a PACS and stored back on it: the SEG and SC join the source study under
    the patient's own ID (no new patient), valid for dciodvfy; --deidentify, or a store on
    another server, de-identifies; the command says which it did."""
    reason = orthanc_missing()
    if reason:
        pytest.skip(reason)
    source_file = patient_copy(require_shared_data(*XA), tmp_path / "src.dcm",
                                "PAT-C-3003", "Poe^Edgar")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        source = pydicom.dcmread(source_file, stop_before_pixels=True)
    with running_orthanc(tmp_path / "pacs") as pacs, \
            running_orthanc(tmp_path / "other") as other:
        upload(pacs, source_file)
        (series,) = find_series(pacs.dicomweb)
        run = tmp_path / "OUT.npz"
        assert main(["compensate", series.spec, "--reference", "auto", "--mask", "auto",
                     "--contrast-frames", "auto", "--out", str(run)]) == 0
        base = ["export-dicom", str(run), "--source", series.spec, "--secondary-capture"]
        capsys.readouterr()
        # the same server, spelt with a trailing slash: filed with the source study
        assert main([*base, "--out", str(tmp_path / "back"), "--stow",
                     pacs.dicomweb + "/"]) == 0
        printed = capsys.readouterr().out
        study = source.StudyInstanceUID
        assert (f"filed with the source study {study} on {pacs.dicomweb}: identifiers "
                "kept, as it is the server the run was loaded from") in printed, printed
        assert not [n for n in printed.splitlines() if n.startswith("de-identified")]
        assert "stored 2 objects" in printed, printed
        assert patients(pacs) == {"PAT-C-3003": 1}  # no new patient, one study
        assert study_modalities(pacs, study) == ["OT", "SEG", "XA"]
        (seg_series,) = find_series(pacs.dicomweb, modality="SEG")
        assert seg_series.address.study_uid == study
        (seg_file,) = retrieve_series(seg_series.address, cache_dir=tmp_path / "got",
                                      projection_only=False)
        seg = pydicom.dcmread(seg_file)
        assert (seg.PatientID, str(seg.PatientName)) == ("PAT-C-3003", "Poe^Edgar")
        assert seg.StudyInstanceUID == study and "PatientIdentityRemoved" not in seg
        assert seg.ReferencedSeriesSequence[0].SeriesInstanceUID == source.SeriesInstanceUID
        assert seg.get("FrameOfReferenceUID") == source.get("FrameOfReferenceUID")
        ref = seg.PerFrameFunctionalGroupsSequence[0].DerivationImageSequence[0]
        assert ref.SourceImageSequence[0].ReferencedSOPInstanceUID == source.SOPInstanceUID
        masks = np.load(run)["masks"].astype(bool)
        np.testing.assert_array_equal(read_segmentation_masks(seg), masks)
        if dicom3tools_missing() is None:
            tools = find_dicom3tools()
            # the source's own non-conformant UIDs, which a kept reference passes on
            allowed = inherited_uids(tools["dciodvfy"], source_file)
            for path in (seg_file, tmp_path / "back" / "roadmap-sc.dcm"):
                errors = [e for e in verifier_errors(tools["dciodvfy"], path)
                          if not any(f"<{uid}>" in e for uid in allowed)]
                assert errors == [], f"{path.name}: dciodvfy: {errors}"
            assert verifier_errors(tools["dcentvfy"], seg_file,
                                   tmp_path / "back" / "roadmap-sc.dcm") == []
        # --deidentify: the same server, a new pseudonymous patient
        assert main([*base, "--out", str(tmp_path / "deid"), "--stow", pacs.dicomweb,
                     "--deidentify"]) == 0
        printed = capsys.readouterr().out
        assert "filed with" not in printed
        line = next(n for n in printed.splitlines() if n.startswith("de-identified as MRC-"))
        pseudonym = line.split()[2]
        assert "as asked (keep_identifiers=False / --deidentify)" in line
        assert patients(pacs) == {"PAT-C-3003": 1, pseudonym: 1}
        # another server: de-identified by default
        assert main([*base, "--out", str(tmp_path / "shared"), "--stow",
                     other.dicomweb]) == 0
        printed = capsys.readouterr().out
        assert f"de-identified as {pseudonym} (" in printed and "filed with" not in printed
        assert (f"{other.dicomweb} is not the server the run was loaded from "
                f"({pacs.dicomweb};") in printed
        assert patients(other) == {pseudonym: 1}
        assert b"PAT-C-3003" not in (tmp_path / "shared" / "roadmap-seg.dcm").read_bytes()
