"""DICOM out (mrc/pacs/dicom_out.py, mrc/pacs/deid.py): SEG, SC, SR and de-identification."""

from __future__ import annotations

import copy
import os
import re
import subprocess
import warnings

import numpy as np
import pydicom
import pytest
from pydicom.dataset import Dataset

from mrc.errors import InputError
from mrc.pacs.deid import Pseudonyms, UIDMap, deidentify
from mrc.pacs.dicom_out import (
    build_review_sr,
    build_secondary_capture,
    build_segmentation,
    person_name,
    read_segmentation_masks,
)
from tests._dicom3tools import (
    dicom3tools_missing,
    find_dicom3tools,
    inherited_uids,
    verifier_errors,
)
from tests.conftest import require_shared_data

RUNS = (("xa-rca-fodicom", "HasFragmentSequence.dcm"), ("xa", "XA-MONO2-8-12x-catheter.dcm"))
REVIEW = {"reviewer": "Dr Grey", "grade": 3.5, "method": "mrc", "flagged_frames": [2, 5],
          "comment": "roadmap off on 3 and 6"}


@pytest.fixture(autouse=True)
def site_key(tmp_path, monkeypatch):
    """The pseudonym key file of a throw-away site (never the user's own)."""
    monkeypatch.delenv("MRC_PSEUDONYM_KEY", raising=False)
    path = tmp_path / "site" / "pseudonym.key"
    monkeypatch.setenv("MRC_PSEUDONYM_KEY_FILE", str(path))
    return path


def _source(parts: tuple[str, str]) -> Dataset:
    path = require_shared_data(*parts)
    with warnings.catch_warnings():  # the catheter file's UIDs are not conformant
        warnings.simplefilter("ignore")
        ds = pydicom.dcmread(path, stop_before_pixels=True)
        for elem in [*ds.iterall(), *ds.file_meta.iterall()]:  # convert raw elements now
            _ = elem.value
    return ds


def _masks(ds: Dataset, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.random((int(ds.NumberOfFrames), int(ds.Rows), int(ds.Columns))) < 0.05


def _roundtrip(ds: Dataset, tmp_path, name: str) -> Dataset:
    path = tmp_path / name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds.save_as(path, enforce_file_format=True)
        return pydicom.dcmread(path)


@pytest.mark.parametrize("parts", RUNS, ids=["rca96", "xa12"])
def test_segmentation_round_trip_frame_by_frame(parts, tmp_path) -> None:
    import highdicom as hd

    ds = _source(parts)
    masks = _masks(ds)
    seg = _roundtrip(build_segmentation(ds, masks, pixel_spacing_mm=0.25), tmp_path, "seg.dcm")
    assert seg.SOPClassUID == "1.2.840.10008.5.1.4.1.1.66.4"
    assert seg.SegmentationType == "BINARY"
    assert (int(seg.NumberOfFrames), seg.Rows, seg.Columns) == masks.shape
    pm = seg.SharedFunctionalGroupsSequence[0].PixelMeasuresSequence[0]
    assert [float(v) for v in pm.PixelSpacing] == [0.25, 0.25]
    assert "SliceThickness" not in pm  # Type 1C: only with a Frame of Reference
    refs = [item.DerivationImageSequence[0].SourceImageSequence[0]
            for item in seg.PerFrameFunctionalGroupsSequence]
    assert [int(r.ReferencedFrameNumber) for r in refs] == list(range(1, masks.shape[0] + 1))
    assert {r.ReferencedSOPClassUID for r in refs} == {ds.SOPClassUID}
    np.testing.assert_array_equal(read_segmentation_masks(seg), masks)
    # pydicom decodes the 1-bit frames the same way
    np.testing.assert_array_equal(seg.pixel_array.astype(bool), masks)
    # highdicom reads it back and maps the frames to the source frames; highdicom 0.28's
    # reader wants a Slice Thickness in Pixel Measures, which the standard leaves out here,
    # so it is given one on a copy (docs/PACS.md)
    seg_for_highdicom = copy.deepcopy(seg)
    seg_for_highdicom.SharedFunctionalGroupsSequence[0].PixelMeasuresSequence[0] \
        .SliceThickness = 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        back = hd.seg.Segmentation.from_dataset(seg_for_highdicom)
        arr = back.get_pixels_by_source_frame(
            source_sop_instance_uid=refs[0].ReferencedSOPInstanceUID,
            source_frame_numbers=list(range(1, masks.shape[0] + 1)), segment_numbers=[1],
        )
    np.testing.assert_array_equal(arr[..., 0].astype(bool), masks)


def test_segmentation_without_spacing_has_no_pixel_measures(tmp_path) -> None:
    import highdicom as hd

    ds = _source(RUNS[1])
    masks = _masks(ds)
    seg = _roundtrip(build_segmentation(ds, masks), tmp_path, "seg.dcm")
    assert "PixelMeasuresSequence" not in seg.SharedFunctionalGroupsSequence[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        back = hd.seg.Segmentation.from_dataset(seg)  # as it is, no copy needed
        arr = back.get_pixels_by_source_frame(
            source_sop_instance_uid=seg.PerFrameFunctionalGroupsSequence[0]
            .DerivationImageSequence[0].SourceImageSequence[0].ReferencedSOPInstanceUID,
            source_frame_numbers=list(range(1, masks.shape[0] + 1)), segment_numbers=[1],
        )
    np.testing.assert_array_equal(arr[..., 0].astype(bool), masks)


def test_segmentation_of_96_frames_is_fast(tmp_path) -> None:
    """The target is < 2 s (benchmarks/bench_pacs.py measures it); tests never assert time."""
    ds = _source(RUNS[0])
    seg = build_segmentation(ds, _masks(ds))
    assert int(seg.NumberOfFrames) == 96


@pytest.mark.parametrize(
    ("shape", "match"),
    [((5, 512, 512), r"masks: shape \(5, 512, 512\) does not match the source \(96 frames"),
     ((96, 256, 512), r"masks: shape .* does not match")],
)
def test_segmentation_refuses_masks_of_another_run(shape, match) -> None:
    ds = _source(RUNS[0])
    with pytest.raises(InputError, match=match):
        build_segmentation(ds, np.zeros(shape, bool))


def test_secondary_capture_burns_the_roadmap_in(tmp_path) -> None:
    ds = _source(RUNS[1])
    masks = _masks(ds)
    frames = np.full(masks.shape, 100, np.uint8)
    sc = _roundtrip(build_secondary_capture(ds, frames, masks), tmp_path, "sc.dcm")
    rgb = sc.pixel_array
    assert rgb.shape == (*masks.shape, 3)
    assert (rgb[~masks] == 100).all()
    assert (rgb[masks][:, 0] > rgb[masks][:, 1]).all()  # tinted red where the roadmap is


def test_review_sr_references_source_and_seg(tmp_path) -> None:
    import highdicom as hd

    ds = _source(RUNS[0])
    uids = UIDMap()
    seg = build_segmentation(ds, _masks(ds), uids=uids)
    sr = _roundtrip(build_review_sr(ds, REVIEW, segmentation=seg, uids=uids), tmp_path, "sr.dcm")
    assert sr.SOPClassUID == "1.2.840.10008.5.1.4.1.1.88.33"  # Comprehensive SR
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hd.sr.ComprehensiveSR.from_dataset(sr)
    items = {it.ConceptNameCodeSequence[0].CodeMeaning: it for it in sr.ContentSequence}
    assert float(items["Roadmap grade (0-5)"].MeasuredValueSequence[0].NumericValue) == 3.5
    assert items["Frames with the roadmap off"].TextValue == "3, 6"
    assert items["Comment"].TextValue == REVIEW["comment"]
    src_ref = items["Source of Measurement"].ReferencedSOPSequence[0]
    seg_ref = items["Roadmap segmentation"].ReferencedSOPSequence[0]
    seg_source = seg.PerFrameFunctionalGroupsSequence[0].DerivationImageSequence[0]
    assert src_ref.ReferencedSOPInstanceUID == (
        seg_source.SourceImageSequence[0].ReferencedSOPInstanceUID
    )
    assert seg_ref.ReferencedSOPInstanceUID == seg.SOPInstanceUID
    assert sr.StudyInstanceUID == seg.StudyInstanceUID  # one de-identified study


@pytest.mark.parametrize("grade", [7, "good", -1])
def test_review_sr_refuses_a_bad_grade(grade) -> None:
    with pytest.raises(InputError, match="review grade: expected"):
        build_review_sr(_source(RUNS[1]), {**REVIEW, "grade": grade})


# --------------------------------------------------------------------------- privacy


_STANDARD = "1.2.840.10008."
_IDENTIFYING = ("PatientName", "PatientID", "PatientBirthDate", "AccessionNumber",
                "InstitutionName", "InstitutionAddress", "ReferringPhysicianName",
                "PerformingPhysicianName", "StudyDescription", "SeriesDescription",
                "StudyID", "StudyDate", "StudyTime", "ContentDate", "OtherPatientIDs")


def _identifying_values(ds: Dataset) -> set[str]:
    """Every value of the source that identifies: non-standard UIDs, names, dates, times,
    the identifying attributes of PS3.15 Table E.1-1, private text."""
    values: set[str] = set()
    for elem in ds.iterall():
        if elem.VR in ("UI", "PN", "DA", "TM", "DT") or elem.keyword in _IDENTIFYING or (
            elem.tag.is_private and elem.VR in ("LO", "SH", "LT", "ST", "UT")
        ):
            items = elem.value if isinstance(elem.value, list | pydicom.multival.MultiValue) \
                else [elem.value]
            for v in items:
                text = str(v or "").strip()
                if elem.VR == "UI" and text.startswith(_STANDARD):
                    continue
                if len(text) >= 4 and text.lower() not in ("none", "anonymized"):
                    values.add(text)
    for meta in (getattr(ds, "file_meta", None),):
        if meta is not None and "MediaStorageSOPInstanceUID" in meta:
            values.add(str(meta.MediaStorageSOPInstanceUID))
    return values


def _all_text(ds: Dataset) -> list[tuple[str, str]]:
    """(element, text) for every element of `ds`, nested sequences and file meta included."""
    out = []
    datasets = [ds] + ([ds.file_meta] if getattr(ds, "file_meta", None) is not None else [])
    for d in datasets:
        for elem in d.iterall():
            if elem.VR == "SQ" or elem.keyword in ("PixelData",):
                continue
            value = elem.value
            if isinstance(value, bytes):
                text = value.decode("latin-1", "replace")
            else:
                text = str(value)
            out.append((f"{elem.tag} {elem.keyword}", text))
    return out


def _exports(ds: Dataset, keep: bool) -> list[Dataset]:
    uids = UIDMap()
    masks = _masks(ds)
    seg = build_segmentation(ds, masks, keep_identifiers=keep, uids=uids)
    frames = np.zeros(masks.shape, np.uint8)
    sc = build_secondary_capture(ds, frames, masks, keep_identifiers=keep, uids=uids)
    review = {**REVIEW, "comment": f"patient {ds.get('PatientName', '')} looks fine"}
    sr = build_review_sr(ds, review, segmentation=seg, keep_identifiers=keep, uids=uids)
    return [seg, sc, sr]


@pytest.mark.parametrize("parts", RUNS, ids=["rca96", "xa12"])
def test_no_source_identifier_in_any_exported_element(parts, tmp_path) -> None:
    ds = _source(parts)
    secrets = _identifying_values(ds)
    assert secrets  # the test data do carry identifiers (names, UIDs, dates)
    for i, obj in enumerate(_exports(ds, keep=False)):
        back = _roundtrip(obj, tmp_path, f"obj{i}.dcm")  # what a PACS would receive
        assert back.PatientIdentityRemoved == "YES"
        assert back.DeidentificationMethodCodeSequence[0].CodeValue == "113100"
        for where, text in _all_text(back):
            for secret in secrets:
                assert secret not in text, f"{back.SOPClassUID.name}: {where} leaks a value"


def test_identifiers_kept_on_request() -> None:
    ds = _source(RUNS[0])
    for obj in _exports(ds, keep=True):
        assert obj.PatientID == ds.PatientID
        assert obj.StudyInstanceUID == ds.StudyInstanceUID
        assert "PatientIdentityRemoved" not in obj


def test_deidentify_is_consistent_and_leaves_the_source_alone() -> None:
    ds = _source(RUNS[0])
    before = ds.PatientName, ds.StudyInstanceUID, ds.SOPInstanceUID
    uids = UIDMap(salt="fixed")
    a, b = deidentify(ds, uids), deidentify(ds, UIDMap(salt="fixed"))
    assert (ds.PatientName, ds.StudyInstanceUID, ds.SOPInstanceUID) == before
    assert a.StudyInstanceUID == b.StudyInstanceUID != ds.StudyInstanceUID
    assert a.SOPInstanceUID == uids(ds.SOPInstanceUID)
    assert a.SOPClassUID == ds.SOPClassUID  # standard UIDs kept
    assert not any(e.tag.is_private for e in a.iterall())
    assert not a.PatientName and "PatientBirthDate" in a
    assert deidentify(ds).StudyInstanceUID != a.StudyInstanceUID  # a fresh salt by default


# --------------------------------------------------------------------------- export-dicom


@pytest.fixture(scope="module")
def xa_run(tmp_path_factory):
    from mrc.cli import main

    source = require_shared_data(*RUNS[1])
    run = tmp_path_factory.mktemp("run") / "OUT.npz"
    assert main(["compensate", str(source), "--reference", "auto", "--mask", "auto",
                 "--contrast-frames", "auto", "--out", str(run)]) == 0
    return run, source


def test_export_dicom_writes_seg_sc_sr(xa_run, tmp_path, capsys) -> None:
    import json

    from mrc.cli import main

    run, source = xa_run
    review = tmp_path / "review.json"
    review.write_text(json.dumps({"format": "mrc-review", "reviewer": "Dr Grey",
                                  "grade": 2.5, "method": "mrc", "flagged_frames": []}))
    out = tmp_path / "dicom"
    capsys.readouterr()
    assert main(["export-dicom", str(run), "--source", str(source), "--out", str(out),
                 "--secondary-capture", "--review", str(review)]) == 0
    printed = capsys.readouterr().out
    assert "wrote roadmap-seg.dcm, roadmap-sc.dcm, review-sr.dcm" in printed
    line = next(n for n in printed.splitlines() if n.startswith("de-identified as MRC-"))
    assert "(PS3.15 Annex E basic profile" in line and "files are de-identified unless" in line
    assert "filed with" not in printed
    assert "pseudonymous Patient ID and Name (HMAC-SHA256 with the site key" in printed
    assert sorted(p.name for p in out.iterdir()) == [
        "review-sr.dcm", "roadmap-sc.dcm", "roadmap-seg.dcm"]  # no temporary file left
    masks = np.load(run)["masks"].astype(bool)
    np.testing.assert_array_equal(read_segmentation_masks(out / "roadmap-seg.dcm"), masks)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        study = {pydicom.dcmread(p).StudyInstanceUID for p in out.iterdir()}
    assert len(study) == 1  # one consistent de-identified study


def test_export_dicom_errors_are_one_line(xa_run, tmp_path, capsys) -> None:
    from mrc.cli import main

    run, _ = xa_run
    rca = require_shared_data(*RUNS[0])
    cases = [
        (["--source", str(rca)], r"masks: shape \(12, 512, 512\) does not match the source "
                                 r"\(96 frames of 512x512\); give the source"),
        (["--source", str(tmp_path / "nope.dcm")], "source not found, or a folder without"),
        (["--source", str(run)], "not a readable DICOM file"),
        (["--source", str(rca), "--review", str(run)], "cannot read the review"),
    ]
    import re

    for extra, match in cases:
        capsys.readouterr()
        code = main(["export-dicom", str(run), "--out", str(tmp_path / "o"), *extra])
        err = capsys.readouterr().err
        assert code == 1 and err.count("\n") == 1 and "Traceback" not in err, err
        assert re.search(match, err), err


_SRC = "dicomweb:http://127.0.0.1:8042/dicom-web/studies/1.2.3/series/1.2.3.4"


@pytest.mark.parametrize(("source", "stow", "keep", "expected", "reason"), [
    # stored back where the run came from, however the root is spelt
    (_SRC, "http://127.0.0.1:8042/dicom-web", None, True, "same-server"),
    (_SRC, "dicomweb:HTTP://127.0.0.1:8042//dicom-web/", None, True, "same-server"),
    (_SRC.replace("8042", "80"), "http://127.0.0.1/dicom-web", None, True, "same-server"),
    (_SRC, "http://user:secret@127.0.0.1:8042/dicom-web", None, True, "same-server"),
    # another server, port, root or scheme: to share, so de-identified
    (_SRC, "http://127.0.0.1:8043/dicom-web", None, False, "other-server"),
    (_SRC, "http://127.0.0.1:8042/other-web", None, False, "other-server"),
    (_SRC, "http://127.0.0.1:8042/DICOM-WEB", None, False, "other-server"),
    (_SRC, "https://127.0.0.1:8042/dicom-web", None, False, "other-server"),
    (_SRC, "http://localhost:8042/dicom-web", None, False, "other-server"),
    (_SRC, "http://pacs.example/dicom-web", None, False, "other-server"),
    # files only, or a source that is a file
    (_SRC, None, None, False, "files"),
    ("cine.dcm", None, None, False, "files"),
    ("cine.dcm", "http://127.0.0.1:8042/dicom-web", None, False, "file-source"),
    # the user's choice wins
    (_SRC, "http://127.0.0.1:8042/dicom-web", False, False, "asked"),
    (_SRC, "http://pacs.example/dicom-web", True, True, "asked"),
    ("cine.dcm", None, True, True, "asked"),
], ids=["same", "same-spelt-otherwise", "same-default-port", "same-credentials",
        "other-port", "other-root", "other-root-case", "other-scheme", "localhost",
        "other-host", "files", "file-files", "file-source", "deidentify", "keep-other",
        "keep-files"])
def test_decide_identifiers(source, stow, keep, expected, reason) -> None:
    from mrc.pacs.dicom_out import decide_identifiers

    decision = decide_identifiers(source, stow, keep)
    assert (decision.keep, decision.reason) == (expected, reason)
    if stow is not None:
        assert "secret" not in decision.stow_server and "@" not in decision.stow_server
    if source == _SRC:
        assert decision.source_server == "http://127.0.0.1:8042/dicom-web"
        assert decision.study_uid == "1.2.3"


@pytest.mark.parametrize(("stow", "match"), [
    ("ftp://127.0.0.1/dicom-web", r"--stow: ftp://127.0.0.1/dicom-web is not a DICOMweb "
                                  r"server URL; expected a DICOMweb root http\(s\)://HOST"),
    ("127.0.0.1:8042/dicom-web", "is not a DICOMweb server URL"),
    ("http://127.0.0.1:port/dicom-web", "is not a DICOMweb server URL"),
    ("http://user:secret@/dicom-web", r"--stow: http:///dicom-web is not"),
    ("http://127.0.0.1:8042/dicom-web?x=1", r"--stow: a DICOMweb root has no \?query"),
])
def test_decide_identifiers_refuses_a_bad_stow_url(stow, match) -> None:
    from mrc.pacs.dicom_out import decide_identifiers

    with pytest.raises(InputError, match=match):
        decide_identifiers(_SRC, stow, None, name="--stow")


def test_export_dicom_identifier_flags(xa_run, tmp_path, capsys) -> None:
    """--keep-identifiers and --deidentify exclude each other; a bad --stow is one line
    naming the flag, before anything is written; --deidentify and --keep-identifiers say
    which they did."""
    from mrc.cli import main

    run, source = xa_run
    base = ["export-dicom", str(run), "--source", str(source)]
    with pytest.raises(SystemExit) as exit_info:
        main([*base, "--out", str(tmp_path / "a"), "--keep-identifiers", "--deidentify"])
    assert exit_info.value.code == 2
    assert "--deidentify: not allowed with argument --keep-identifiers" in (
        capsys.readouterr().err)
    assert main([*base, "--out", str(tmp_path / "b"), "--stow", "ftp://pacs"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--stow: ftp://pacs is not a DICOMweb server URL" in err
    assert not (tmp_path / "b").exists()
    assert main([*base, "--out", str(tmp_path / "c"), "--deidentify"]) == 0
    assert "as asked (keep_identifiers=False / --deidentify)" in capsys.readouterr().out
    assert main([*base, "--out", str(tmp_path / "d"), "--keep-identifiers"]) == 0
    printed = capsys.readouterr().out
    assert ("identifiers kept, as asked (keep_identifiers / --keep-identifiers): the objects "
            "belong to the source's patient and study 999.999.1.19941016.083000") in printed
    assert "filed with" not in printed and "de-identified" not in printed


def _single_frame_series(folder, n: int = 6):
    """A folder of single-frame XA instances (uncompressed), named against their order."""
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    folder.mkdir()
    series, study = generate_uid(), generate_uid()
    frames = np.random.default_rng(1).integers(0, 255, (n, 64, 80), dtype=np.uint8)
    for i in range(n):
        ds = Dataset()
        ds.file_meta = pydicom.dataset.FileMetaDataset()
        ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds.SOPClassUID = "1.2.840.10008.5.1.4.1.1.12.1"
        ds.SOPInstanceUID = generate_uid()
        ds.file_meta.MediaStorageSOPClassUID = ds.SOPClassUID
        ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
        ds.StudyInstanceUID, ds.SeriesInstanceUID = study, series
        ds.PatientName, ds.PatientID, ds.Modality = "Doe^Jane", "ID-7788", "XA"
        ds.InstanceNumber = i + 1
        ds.Rows, ds.Columns = frames.shape[1:]
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
        ds.PixelData = frames[i].tobytes()
        ds.save_as(folder / f"img{n - i:02d}.dcm", enforce_file_format=True)
    return frames


def test_series_of_single_frame_instances(tmp_path) -> None:
    from mrc.pacs.dicom_out import export_masks, read_source_datasets

    folder = tmp_path / "series"
    frames = _single_frame_series(folder)
    sources = read_source_datasets(folder)
    assert [int(d.InstanceNumber) for d in sources] == list(range(1, 7))  # frame order
    masks = frames > 200
    seg = build_segmentation(sources, masks, keep_identifiers=True)
    refs = [item.DerivationImageSequence[0].SourceImageSequence[0].ReferencedSOPInstanceUID
            for item in seg.PerFrameFunctionalGroupsSequence]
    assert refs == [d.SOPInstanceUID for d in sources]
    assert len(seg.ReferencedSeriesSequence[0].ReferencedInstanceSequence) == 6
    np.testing.assert_array_equal(read_segmentation_masks(seg), masks)
    result = export_masks(masks, folder, tmp_path / "out", secondary_capture=True,
                          review=REVIEW)
    assert result.deidentified and len(result.paths) == 3
    for path in result.paths:
        text = path.read_bytes()
        assert b"ID-7788" not in text and b"Doe" not in text
        for d in sources:
            assert d.SOPInstanceUID.encode() not in text
    with pytest.raises(InputError, match=r"does not match the source \(6 single-frame"):
        build_segmentation(sources, masks[:5])


# --------------------------------------------------------------------------- conformance


@pytest.fixture(scope="session")
def dicom3tools() -> dict[str, str]:
    """dciodvfy and dcentvfy (Debian's dicom3tools, installed by 'make test' as root)."""
    reason = dicom3tools_missing()
    if reason:
        pytest.skip(reason)
    return find_dicom3tools()


@pytest.mark.parametrize("spacing", [None, 0.25], ids=["no-spacing", "spacing"])
@pytest.mark.parametrize("keep", [False, True], ids=["deid", "keep"])
@pytest.mark.parametrize("parts", RUNS, ids=["rca96", "xa12"])
def test_every_object_passes_dciodvfy_and_the_set_dcentvfy(dicom3tools, parts, keep,
                                                           spacing, tmp_path) -> None:
    ds = _source(parts)
    uids = UIDMap()
    masks = _masks(ds)
    seg = build_segmentation(ds, masks, pixel_spacing_mm=spacing, keep_identifiers=keep,
                             uids=uids)
    sc = build_secondary_capture(ds, np.zeros(masks.shape, np.uint8), masks,
                                 keep_identifiers=keep, uids=uids)
    sr = build_review_sr(ds, REVIEW, segmentation=seg, keep_identifiers=keep, uids=uids)
    allowed = (inherited_uids(dicom3tools["dciodvfy"], require_shared_data(*parts)) if keep
               else set())
    paths = []
    for name, obj in (("seg.dcm", seg), ("sc.dcm", sc), ("sr.dcm", sr)):
        _roundtrip(obj, tmp_path, name)
        paths.append(tmp_path / name)
        errors = [e for e in verifier_errors(dicom3tools["dciodvfy"], tmp_path / name)
                  if not any(f"<{uid}>" in e for uid in allowed)]
        assert errors == [], f"{name}: dciodvfy: {errors}"
    assert verifier_errors(dicom3tools["dcentvfy"], *paths) == []


def test_a_single_frame_series_export_passes_dciodvfy(dicom3tools, tmp_path) -> None:
    from mrc.pacs.dicom_out import export_masks

    frames = _single_frame_series(tmp_path / "series")
    for keep in (False, True):
        result = export_masks(frames > 200, tmp_path / "series", tmp_path / f"out-{keep}",
                              pixel_spacing_mm=0.3, secondary_capture=True, review=REVIEW,
                              keep_identifiers=keep)
        for path in result.paths:
            assert verifier_errors(dicom3tools["dciodvfy"], path) == [], path.name
        assert verifier_errors(dicom3tools["dcentvfy"], *result.paths) == []


def test_conditional_attributes_of_the_derived_objects() -> None:
    """Patient Orientation (Type 2C) on SEG and SC, Laterality on the SC, the study's
    description on all, the private coding scheme identified in the SR."""
    ds = _source(RUNS[1])  # the catheter run has a Study Description
    masks = _masks(ds)
    seg = build_segmentation(ds, masks, keep_identifiers=True)
    sc = build_secondary_capture(ds, np.zeros(masks.shape, np.uint8), masks,
                                 keep_identifiers=True)
    sr = build_review_sr(ds, REVIEW, segmentation=seg, keep_identifiers=True)
    for obj in (seg, sc):
        assert "PatientOrientation" in obj
    assert "Laterality" in sc
    assert {o.StudyDescription for o in (seg, sc, sr)} == {ds.StudyDescription}
    (scheme,) = sr.CodingSchemeIdentificationSequence
    used = {it.ConceptNameCodeSequence[0].CodingSchemeDesignator for it in sr.ContentSequence}
    assert scheme.CodingSchemeDesignator == "99MRC" and "99MRC" in used
    assert scheme.CodingSchemeName


@pytest.mark.parametrize(("parts", "flag", "method"),
                         [(RUNS[0], "01", ["ISO_10918_1"]), (RUNS[1], "00", None)],
                         ids=["jpeg-baseline", "jpeg-lossless"])
def test_secondary_capture_of_a_lossy_source_says_lossy(parts, flag, method) -> None:
    ds = _source(parts)
    masks = _masks(ds)
    sc = build_secondary_capture(ds, np.zeros(masks.shape, np.uint8), masks)
    assert sc.LossyImageCompression == flag
    got = sc.get("LossyImageCompressionMethod")
    assert (list(got) if isinstance(got, pydicom.multival.MultiValue) else
            [got] if got else None) == method
    with warnings.catch_warnings():  # the catheter file's UIDs are not conformant
        warnings.simplefilter("ignore")
        said = copy.deepcopy(ds)  # the source's own statement wins, ratio included
    said.LossyImageCompression, said.LossyImageCompressionRatio = "01", "8.5"
    said.LossyImageCompressionMethod = "ISO_15444_1"
    sc = build_secondary_capture(said, np.zeros(masks.shape, np.uint8), masks)
    assert sc.LossyImageCompression == "01" and float(sc.LossyImageCompressionRatio) == 8.5
    assert sc.LossyImageCompressionMethod == "ISO_15444_1"


# --------------------------------------------------------------------------- pseudonyms


def _other_patient(ds: Dataset, patient_id: str, issuer: str | None = None) -> Dataset:
    other = copy.deepcopy(ds)
    other.PatientID = patient_id
    if issuer is not None:
        other.IssuerOfPatientID = issuer
    return other


def test_one_patient_one_pseudonym_two_patients_two(site_key) -> None:
    ds = _source(RUNS[0])
    masks = _masks(ds)
    first = build_segmentation(ds, masks)
    again = build_segmentation(ds, masks, uids=UIDMap())  # another export, another day
    other = build_segmentation(_other_patient(ds, "556342C"), masks)
    assert re.fullmatch(r"MRC-[0-9A-F]{24}", first.PatientID)
    assert str(first.PatientName) == first.PatientID
    assert again.PatientID == first.PatientID != other.PatientID
    assert again.StudyInstanceUID != first.StudyInstanceUID  # UIDs stay new per export
    assert ds.PatientID not in first.PatientID
    assert list(first.DeidentificationMethod)[1].startswith("Patient ID and Name: HMAC")
    assert site_key.is_file() and (site_key.stat().st_mode & 0o777) == 0o600


def test_pseudonyms_depend_on_issuer_and_key(monkeypatch) -> None:
    ds = _source(RUNS[0])
    key = Pseudonyms(b"0123456789abcdef-site-a", "test")
    same = _other_patient(ds, ds.PatientID, issuer="Hospital B")
    assert key.patient_id(ds) != key.patient_id(same)  # the same number, another issuer
    assert Pseudonyms(b"0123456789abcdef-site-b", "t").patient_id(ds) != key.patient_id(ds)
    monkeypatch.setenv("MRC_PSEUDONYM_KEY", "0123456789abcdef-site-a")
    site = Pseudonyms.from_site()
    assert site.origin == "MRC_PSEUDONYM_KEY" and site.patient_id(ds) == key.patient_id(ds)
    assert "site-a" not in repr(site)
    out = deidentify(ds, pseudonyms=site)
    assert out.PatientID == key.patient_id(ds) and ds.PatientID == "556342B"
    assert deidentify(ds).PatientID == ""  # no pseudonyms asked: emptied
    nobody = Dataset()
    nobody.PatientID, nobody.PatientName = "", ""
    assert key.patient_id(nobody) is None
    anonymous = _source(RUNS[1])  # no Patient ID: keyed on name and birth date
    assert key.patient_id(anonymous).startswith("MRC-")


def test_the_site_key_file_is_created_once_and_kept_private(site_key, monkeypatch) -> None:
    first = Pseudonyms.from_site()
    assert first.created and first.origin == str(site_key)
    assert "created now: keep it and back it up" in first.note()
    again = Pseudonyms.from_site()
    assert not again.created and again.key == first.key
    site_key.chmod(0o644)
    with pytest.raises(InputError, match=r"readable by other users \(mode 644\); run 'chmod 600 "):
        Pseudonyms.from_site()
    site_key.chmod(0o600)
    monkeypatch.setenv("MRC_PSEUDONYM_KEY", "short")
    with pytest.raises(InputError, match=r"MRC_PSEUDONYM_KEY: the pseudonym key has 5 "
                                         r"characters, expected at least 16"):
        Pseudonyms.from_site()


# --------------------------------------------------------------------------- names, text


@pytest.mark.parametrize(("given", "expected"), [
    ("Dr Jane Grey", "Grey^Jane^^Dr"),
    ("Jane Grey", "Grey^Jane"),
    ("Grey, Jane", "Grey^Jane"),
    ("Jane Grey, MD", "Grey^Jane^^^MD"),
    ("Prof. Anna Maria van der Berg PhD", "van der Berg^Anna^Maria^Prof.^PhD"),
    ("Grey", "Grey"),
    ("Grey^Jane^^Dr", "Grey^Jane^^Dr"),  # already split: kept
    ({"family": "Grey", "given": "Jane", "prefix": "Dr"}, "Grey^Jane^^Dr"),
    ("  Jane   Grey ", "Grey^Jane"),
])
def test_person_names_by_the_ps3_5_components(given, expected) -> None:
    assert person_name(given) == expected


@pytest.mark.parametrize(("given", "match"), [
    ("a^b^c^d^e^f", r"person name: 6 components"),
    ("x" * 70, r"the longest 70 characters"),
    ({"surname": "Grey"}, r"unknown components \['surname'\]"),
])
def test_person_names_refused(given, match) -> None:
    with pytest.raises(InputError, match=match):
        person_name(given)


def test_review_sr_stores_the_reviewer_by_components() -> None:
    ds = _source(RUNS[0])
    sr = build_review_sr(ds, {**REVIEW, "reviewer": "Dr Jane Grey"})
    observer = next(it for it in sr.ContentSequence if it.ValueType == "PNAME")
    name = observer.PersonName
    assert (name.family_name, name.given_name, name.name_prefix) == ("Grey", "Jane", "Dr")


_DATED = [  # the RCA run: born 19951025, studied 19941013
    "1995-10-25", "25.10.1995", "19941013", "1994-10-13", "13.10.1994", "13/10/1994",
    "10/13/1994", "13.10.94", "13 Oct 1994", "October 13, 1994", "13th of October 1994",
    "1994.10.13", "2021-03-04", "04.03.2021",  # any date, not only the source's
]


@pytest.mark.parametrize("date", _DATED)
def test_the_comment_loses_every_form_of_a_date(date) -> None:
    ds = _source(RUNS[0])
    comment = f"seen on {date}: roadmap off on frames 3-6 at 7.5 fps, v1.2"
    sr = build_review_sr(ds, {**REVIEW, "comment": comment})
    text = next(it.TextValue for it in sr.ContentSequence
                if it.ConceptNameCodeSequence[0].CodeMeaning == "Comment")
    assert date not in text and "[removed]" in text, text
    assert "frames 3-6 at 7.5 fps, v1.2" in text  # no other number is touched
    kept = build_review_sr(ds, {**REVIEW, "comment": comment}, keep_identifiers=True)
    assert any(date in str(it.get("TextValue", "")) for it in kept.ContentSequence)


def test_the_comment_loses_the_source_acr_nema_dates() -> None:
    ds = _source(RUNS[1])  # StudyDate and ContentDate 1994.10.16
    comment = "study of 16.10.1994 (1994.10.16, 16 Oct 94, 941016 no: 19941016)"
    sr = build_review_sr(ds, {**REVIEW, "comment": comment})
    text = next(it.TextValue for it in sr.ContentSequence
                if it.ConceptNameCodeSequence[0].CodeMeaning == "Comment")
    assert not re.search(r"16\.10\.1994|1994\.10\.16|16 Oct 94|941016", text), text


# --------------------------------------------------------------------------- export sets


def _dead_pid() -> int:
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_re_export_leaves_only_its_own_set(tmp_path) -> None:
    from mrc.pacs.dicom_out import export_masks

    frames = _single_frame_series(tmp_path / "series")
    masks = frames > 200
    out = tmp_path / "out"
    first = export_masks(masks, tmp_path / "series", out, secondary_capture=True,
                         review=REVIEW)
    assert sorted(p.name for p in out.iterdir()) == [
        "review-sr.dcm", "roadmap-sc.dcm", "roadmap-seg.dcm"]
    assert not [n for n in first.notes if n.startswith("removed")]
    (out / "notes.txt").write_text("mine")
    again = export_masks(masks, tmp_path / "series", out)  # the SEG alone
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "roadmap-seg.dcm"]
    assert "removed roadmap-sc.dcm, review-sr.dcm of an earlier export (not in this set)" \
        in again.notes
    seg = pydicom.dcmread(out / "roadmap-seg.dcm")
    assert seg.SOPInstanceUID == again.datasets[0].SOPInstanceUID


@pytest.mark.parametrize("fresh", [True, False], ids=["fresh-folder", "earlier-set"])
def test_a_failed_export_leaves_the_folder_as_it_was(tmp_path, monkeypatch, fresh) -> None:
    import mrc.pacs.dicom_out as dicom_out

    frames = _single_frame_series(tmp_path / "series")
    masks = frames > 200
    out = tmp_path / "out"
    if not fresh:
        dicom_out.export_masks(masks, tmp_path / "series", out, secondary_capture=True)
    before = {p.name: p.read_bytes() for p in out.iterdir()} if not fresh else None
    real, calls = dicom_out._save, []

    def fail_second(ds, path):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        real(ds, path)

    monkeypatch.setattr(dicom_out, "_save", fail_second)
    from mrc.io.paths import OutputError

    with pytest.raises(OutputError, match=r"out: cannot write \(disk full"):
        dicom_out.export_masks(masks, tmp_path / "series", out, secondary_capture=True,
                               review=REVIEW)
    if fresh:
        assert not out.exists()
    else:
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_stale_temporaries_of_an_interrupted_export_are_removed(tmp_path) -> None:
    from mrc.pacs.dicom_out import export_masks

    frames = _single_frame_series(tmp_path / "series")
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    dead, alive = _dead_pid(), os.getppid()
    stale = [out / f".roadmap-seg.dcm.{dead}.0a1b2c3d.tmp",
             tmp_path / f".out.{dead}.0a1b2c3d.partial"]
    stale[0].write_bytes(b"half")
    stale[1].mkdir()
    running = out / f".roadmap-sc.dcm.{alive}.0a1b2c3d.tmp"  # another export, still running
    running.write_bytes(b"busy")
    result = export_masks(frames > 200, tmp_path / "series", out)
    assert "removed 2 temporary file(s) of an interrupted export" in result.notes
    assert not any(p.exists() for p in stale) and running.exists()
