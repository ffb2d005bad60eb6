"""DICOMweb query/retrieve/store (mrc/pacs/dicomweb.py, mrc/cli/pacs.py) against a real PACS.

The Orthanc tests start Debian's Orthanc with its DICOMweb plugin on 127.0.0.1 (a free port,
a throw-away storage folder; tests/_orthanc.py) and skip with the reason when it is not
installed ('make pacs' installs it as root, as CI does). The error tests use a tiny HTTP
server of their own.
"""

from __future__ import annotations

import http.server
import json
import socket
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from mrc.cli import main
from mrc.errors import MRCError, SequenceError
from mrc.io import load_sequence
from mrc.pacs import PacsError, find_series, parse_address
from mrc.pacs.dicom_out import read_segmentation_masks
from mrc.sources import is_dicomweb, open_sequence
from tests._orthanc import orthanc_missing, patient_copy, patients, running_orthanc, upload
from tests.conftest import require_shared_data

RCA = ("xa-rca-fodicom", "HasFragmentSequence.dcm")
XA = ("xa", "XA-MONO2-8-12x-catheter.dcm")


# --------------------------------------------------------------------------- addresses


def test_parse_address() -> None:
    a = parse_address("dicomweb:https://pacs.example/dicom-web/studies/1.2.3/series/1.2.3.4/")
    assert (a.base_url, a.study_uid, a.series_uid) == (
        "https://pacs.example/dicom-web", "1.2.3", "1.2.3.4")
    assert a.redacted() == "dicomweb:https://pacs.example/dicom-web/studies/<study>/series/<series>"
    assert parse_address(a.spec()) == a


@pytest.mark.parametrize(
    "text",
    ["dicomweb:", "dicomweb:ftp://h/studies/1/series/2", "dicomweb:http://h/studies/1.2.3",
     "dicomweb:http://h/studies/1.2.3.4.5/series/x"],
)
def test_parse_address_refuses_malformed(text) -> None:
    with pytest.raises(SequenceError, match="not a DICOMweb series address; expected") as info:
        parse_address(text)
    assert "1.2.3.4.5" not in str(info.value)  # UIDs are not echoed


def test_is_dicomweb_is_the_one_address_test(tmp_path) -> None:
    assert is_dicomweb(" DICOMweb:http://h/studies/1.2.3/series/1.2.3.4")
    assert not is_dicomweb("cine.dcm") and not is_dicomweb(Path("dicomweb:x"))
    np.save(tmp_path / "cine.npy", np.zeros((3, 8, 8), np.uint8))
    assert open_sequence(tmp_path / "cine.npy").frames.shape == (3, 8, 8)


@pytest.mark.parametrize("bad", [{"pixel_mm": -1.0}, {"memory_limit": "lots"}])
def test_open_sequence_refuses_bad_values_before_any_fetch(bad) -> None:
    # port 9 (discard) is never asked: the values are checked first
    with pytest.raises(MRCError, match=r"pixel_mm must be|memory_limit") as info:
        open_sequence("dicomweb:http://127.0.0.1:9/dicom-web/studies/1.2/series/1.2.3", **bad)
    assert not isinstance(info.value, PacsError)


# --------------------------------------------------------------------------- HTTP errors


class _Handler(http.server.BaseHTTPRequestHandler):
    status = 200
    delay_s = 0.0
    seen: ClassVar[list[str]] = []

    def do_GET(self) -> None:
        type(self).seen.append(self.headers.get("Authorization", ""))
        time.sleep(self.delay_s)
        body = b"[]"
        try:
            self.send_response(self.status)
            self.send_header("Content-Type", "application/dicom+json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
        except OSError:  # the client gave up (the timeout test)
            pass

    def log_message(self, *args) -> None:
        pass


@pytest.fixture
def fake_server() -> Iterator[tuple[str, type[_Handler]]]:
    handler = type("H", (_Handler,), {"seen": [], "status": 200, "delay_s": 0.0})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/dicom-web", handler
    finally:
        server.shutdown()
        server.server_close()


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_unreachable_server_is_one_clear_line(capsys) -> None:
    url = f"http://127.0.0.1:{_closed_port()}/dicom-web"
    with pytest.raises(PacsError, match=r"cannot reach the DICOMweb server .* check the URL"):
        find_series(url)
    assert main(["pacs", "find", url]) == 1
    err = capsys.readouterr().err
    assert err.startswith("mrc: error: ") and err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize(("status", "word"), [(401, "authentication required"),
                                              (403, "access refused")])
def test_401_403_name_the_remedy(fake_server, status, word) -> None:
    url, handler = fake_server
    handler.status = status
    with pytest.raises(PacsError, match=rf"{word} \(HTTP {status}\).*MRC_DICOMWEB_TOKEN"):
        find_series(url)


def test_bearer_token_and_basic_auth_from_environment(fake_server, monkeypatch) -> None:
    url, handler = fake_server
    monkeypatch.setenv("MRC_DICOMWEB_TOKEN", "t0ken")
    assert find_series(url, modality="XA") == []
    monkeypatch.delenv("MRC_DICOMWEB_TOKEN")
    monkeypatch.setenv("MRC_DICOMWEB_USER", "ann")
    monkeypatch.setenv("MRC_DICOMWEB_PASSWORD", "pw")
    find_series(url, modality="XA")
    monkeypatch.delenv("MRC_DICOMWEB_USER")
    find_series(url, modality="XA")
    assert handler.seen == ["Bearer t0ken", "Basic YW5uOnB3", ""]


class _SeriesHandler(_Handler):
    """A QIDO-RS server with two series and no series-level NumberOfFrames: one of four
    single-frame instances (no NumberOfFrames at all), one of a 12-frame instance."""

    def do_GET(self) -> None:
        def tag(vr, value):
            return {"vr": vr, "Value": [value]}

        def series(uid, number, n):
            return {"0020000D": tag("UI", "1.2.3"), "0020000E": tag("UI", uid),
                    "00080060": tag("CS", "XA"), "00200011": tag("IS", number),
                    "00201209": tag("IS", n)}

        if "/instances" in self.path:
            multi = "/series/1.2.3.2/" in self.path
            items = ([{"00280008": tag("IS", 12)}] if multi else [{} for _ in range(4)])
        elif "Modality=XA" in self.path:
            items = [series("1.2.3.1", 1, 4), series("1.2.3.2", 2, 1)]
        else:
            items = []
        body = json.dumps(items).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/dicom+json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)


def test_find_counts_the_frames_of_single_frame_instances(capsys) -> None:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _SeriesHandler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/dicom-web"
        found = find_series(url)
        assert [(s.series_number, s.n_instances, s.n_frames) for s in found] == [
            (1, 4, 4), (2, 1, 12)]
        assert main(["pacs", "find", url]) == 0
    finally:
        server.shutdown()
        server.server_close()
    out = capsys.readouterr().out
    assert "4 instance(s), 4 frames" in out and "1 instance(s), 12 frames" in out
    assert "? frames" not in out


def test_timeout_is_one_clear_line(fake_server) -> None:
    url, handler = fake_server
    handler.delay_s = 1.5
    with pytest.raises(PacsError, match=r"no answer .* within 0.3 s.*MRC_DICOMWEB_TIMEOUT"):
        find_series(url, timeout_s=0.3)


def test_bad_study_date_is_refused(fake_server) -> None:
    with pytest.raises(PacsError, match="study date: expected YYYYMMDD"):
        find_series(fake_server[0], study_date="13/10/1994")


# --------------------------------------------------------------------------- Orthanc


@pytest.fixture(scope="module")
def orthanc(tmp_path_factory):
    reason = orthanc_missing()
    if reason:
        pytest.skip(reason)
    rca, xa = require_shared_data(*RCA), require_shared_data(*XA)
    with running_orthanc(tmp_path_factory.mktemp("orthanc")) as server:
        for path in (rca, xa):
            upload(server, path)
        yield server


@pytest.fixture(autouse=True)
def site_key(tmp_path, monkeypatch) -> Path:
    """The pseudonym key file of a throw-away site (never the user's own)."""
    monkeypatch.delenv("MRC_PSEUDONYM_KEY", raising=False)
    path = tmp_path / "site" / "pseudonym.key"
    monkeypatch.setenv("MRC_PSEUDONYM_KEY_FILE", str(path))
    return path


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    folder = tmp_path / "cache"
    monkeypatch.setenv("MRC_DICOMWEB_CACHE", str(folder))
    return folder


def _series(orthanc, n_frames: int):
    return next(s for s in find_series(orthanc.dicomweb) if s.n_frames == n_frames)


def test_find_lists_xa_series_deidentified(orthanc, capsys) -> None:
    series = find_series(orthanc.dicomweb)
    assert sorted(s.n_frames for s in series) == [12, 96]
    assert {s.modality for s in series} == {"XA"}
    assert all(s.identifiers == {} for s in series)
    assert main(["pacs", "find", orthanc.dicomweb]) == 0
    out = capsys.readouterr().out
    assert out.count("dicomweb:http://127.0.0.1:") == 2
    for secret in ("Rubo", "556342B", "19951025", "Community Hospital", "1994.10.16",
                   "19941013", "Cardiac Catheterization"):
        assert secret not in out.replace(orthanc.dicomweb, "")
    assert main(["pacs", "find", orthanc.dicomweb, "--show-identifiers"]) == 0
    assert "556342B" in capsys.readouterr().out
    assert find_series(orthanc.dicomweb, patient_id="556342B")[0].n_frames == 96
    assert find_series(orthanc.dicomweb, modality="CT") == []


def test_dicomweb_series_loads_like_the_file(orthanc, cache) -> None:
    series = _series(orthanc, 96)
    calls: list[tuple[int, int, int]] = []
    from mrc.pacs import load_dicomweb_sequence

    seq = load_dicomweb_sequence(series.spec, progress=lambda *a: calls.append(a))
    disk = load_sequence(require_shared_data(*RCA))
    np.testing.assert_array_equal(seq.frames, disk.frames)
    assert seq.frame_time_ms == disk.frame_time_ms
    assert seq.metadata["format"] == "dicomweb"
    assert "<study>" in seq.source and series.address.study_uid not in seq.source
    assert "identifiers" not in seq.metadata
    assert calls and calls[-1][2] > 1_000_000  # progress in bytes
    calls.clear()
    again = load_dicomweb_sequence(series.spec, progress=lambda *a: calls.append(a))
    np.testing.assert_array_equal(again.frames, disk.frames)
    assert calls == []  # from the cache: nothing fetched
    kept = open_sequence(series.spec, keep_identifiers=True)
    assert kept.metadata["identifiers"]["PatientID"] == "556342B"
    assert len(list(cache.rglob("*.dcm"))) == 1


def test_missing_series_and_non_xa_series(orthanc, cache, tmp_path) -> None:
    series = _series(orthanc, 12)
    missing = series.address.spec().replace(series.address.series_uid, "1.2.3.4.5.6")
    with pytest.raises(SequenceError, match="no such series on the server; list the series"):
        open_sequence(missing)
    # a SEG series (stored back by the export) is not a run to compensate; de-identified,
    # so that it stays out of the source study the round trip below counts the SEGs of
    run = tmp_path / "run.npz"
    _compensate(series.spec, run)
    assert main(["export-dicom", str(run), "--source", series.spec, "--out",
                 str(tmp_path / "dcm"), "--stow", orthanc.dicomweb, "--deidentify"]) == 0
    seg = next(s for s in find_series(orthanc.dicomweb, modality="SEG"))
    with pytest.raises(SequenceError, match=r"Modality is 'SEG', expected XA or RF"):
        open_sequence(seg.spec)


def test_series_above_the_memory_limit_is_refused_before_fetching(orthanc, cache) -> None:
    series = _series(orthanc, 96)
    with pytest.raises(SequenceError, match=r"<study>.*96 declared frames would take .* "
                                            r"above the limit"):
        open_sequence(series.spec, memory_limit="1M")
    assert not list(cache.rglob("*.dcm"))


def _compensate(spec: str, out: Path) -> None:
    assert main(["compensate", spec, "--reference", "auto", "--mask", "auto",
                 "--contrast-frames", "auto", "--out", str(out)]) == 0


@pytest.mark.parametrize("n_frames", [12, pytest.param(96, marks=pytest.mark.slow)])
def test_round_trip_compensate_stow_retrieve(orthanc, cache, tmp_path, capsys,
                                             n_frames) -> None:
    """Find the run, compensate it from the PACS, store SEG + SR back, retrieve, compare."""
    assert main(["pacs", "find", orthanc.dicomweb]) == 0
    listing = capsys.readouterr().out
    series = _series(orthanc, n_frames)
    assert series.spec in listing
    run = tmp_path / "OUT.npz"
    _compensate(series.spec, run)
    review = tmp_path / "review.json"
    review.write_text(json.dumps({"format": "mrc-review", "version": 2, "reviewer": "Dr Grey",
                                  "sequence": "xa", "method": "mrc", "grade": 4.0,
                                  "comment": "good", "flagged_frames": [3]}))
    out = tmp_path / "dicom"
    assert main(["export-dicom", str(run), "--source", series.spec, "--out", str(out),
                 "--review", str(review), "--stow", orthanc.dicomweb,
                 "--keep-identifiers"]) == 0
    printed = capsys.readouterr().out
    assert "stored 2 objects" in printed and "identifiers kept" in printed
    # the SEG and SR joined the source's study on the PACS
    study = series.address.study_uid
    seg_series = [s for s in find_series(orthanc.dicomweb, modality="SEG")
                  if s.address.study_uid == study]
    sr_series = [s for s in find_series(orthanc.dicomweb, modality="SR")
                 if s.address.study_uid == study]
    assert len(seg_series) == 1 and len(sr_series) == 1
    import pydicom

    from mrc.pacs import retrieve_series

    (seg_file,) = retrieve_series(seg_series[0].address, cache_dir=tmp_path / "back",
                                  projection_only=False)
    seg = pydicom.dcmread(seg_file)
    masks = np.load(run)["masks"].astype(bool)
    back = read_segmentation_masks(seg)
    assert back.shape == masks.shape
    for i in range(masks.shape[0]):  # frame by frame
        np.testing.assert_array_equal(back[i], masks[i], err_msg=f"frame {i}")
    (source_file,) = retrieve_series(series.address)
    ref = seg.PerFrameFunctionalGroupsSequence[-1].DerivationImageSequence[0]
    with warnings.catch_warnings():  # the catheter file's UIDs are not conformant
        warnings.simplefilter("ignore")
        source = pydicom.dcmread(source_file, stop_before_pixels=True)
        assert ref.SourceImageSequence[0].ReferencedSOPInstanceUID == source.SOPInstanceUID
        assert seg.StudyInstanceUID == source.StudyInstanceUID
    assert int(ref.SourceImageSequence[0].ReferencedFrameNumber) == masks.shape[0]
    (sr_file,) = retrieve_series(sr_series[0].address, cache_dir=tmp_path / "back",
                                 projection_only=False)
    sr = pydicom.dcmread(sr_file)
    assert str(sr.PatientName) == str(source.PatientName)
    grades = [it for it in sr.ContentSequence if it.ValueType == "NUM"]
    assert float(grades[0].MeasuredValueSequence[0].NumericValue) == 4.0


def test_unwritable_cache_is_one_clear_line(orthanc, tmp_path, monkeypatch) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("MRC_DICOMWEB_CACHE", str(blocker))
    with pytest.raises(PacsError, match=r"cannot write the DICOMweb cache .* MRC_DICOMWEB_CACHE"):
        open_sequence(_series(orthanc, 12).spec)


def test_two_deidentified_patients_stay_two_in_the_pacs(orthanc, site_key, tmp_path) -> None:
    """De-identified SEGs of two patients land under two pseudonymous patients; the same
    patient exported twice lands under the same one."""
    from mrc.pacs.dicom_out import export_masks

    rca = require_shared_data(*RCA)
    sources = [patient_copy(rca, tmp_path / f"p{i}.dcm", pid, name) for i, (pid, name) in
               enumerate([("PAT-A-1001", "Doe^Jane"), ("PAT-B-2002", "Roe^Richard")])]
    masks = np.zeros((96, 512, 512), bool)
    before = set(patients(orthanc))
    ids = []
    for i, source in enumerate([*sources, sources[0]]):
        result = export_masks(masks, source, tmp_path / f"out{i}", stow_url=orthanc.dicomweb)
        assert result.deidentified and result.stored == 1
        ids.append(result.datasets[0].PatientID)
    assert ids[0] == ids[2] != ids[1]
    after = patients(orthanc)
    new = {pid: n for pid, n in after.items() if pid not in before}
    assert set(new) == {ids[0], ids[1]}  # two patients, neither under the source's ID
    assert new[ids[0]] == 2 and new[ids[1]] == 1  # each export is its own new study
    assert not {"PAT-A-1001", "PAT-B-2002"} & set(after)
