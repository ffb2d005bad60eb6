"""A throw-away Orthanc PACS with its DICOMweb plugin, on 127.0.0.1 (tests of issue 15).

``running_orthanc(tmp)`` writes a configuration into `tmp` (storage and index there, a free
HTTP port, the DICOM port disabled, no remote access, no authentication), starts
``Orthanc CONFIG.json``, polls ``/system`` until it answers and kills it afterwards.
``orthanc_missing()`` gives the reason to skip when Orthanc or its plugin is not installed
(``make pacs`` installs both as root, as CI does). ``upload`` stores a file (REST),
``patients`` and ``study_modalities`` read what the PACS holds, ``patient_copy`` makes a
file another patient's run.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from tests.conftest import free_port

__all__ = ["Orthanc", "orthanc_missing", "patient_copy", "patients", "running_orthanc",
           "study_modalities", "upload"]

PLUGIN_DIR = Path("/usr/share/orthanc/plugins")
_PLUGIN = PLUGIN_DIR / "libOrthancDicomWeb.so"


@dataclass(frozen=True)
class Orthanc:
    """A running Orthanc: its REST root and its DICOMweb root."""

    url: str
    dicomweb: str


def _binary() -> str | None:
    return shutil.which("Orthanc") or (
        "/usr/sbin/Orthanc" if Path("/usr/sbin/Orthanc").is_file() else None
    )


def orthanc_missing() -> str | None:
    """Why the Orthanc tests cannot run here, or None when they can."""
    if os.environ.get("MRC_SKIP_PACS") == "1":
        return "MRC_SKIP_PACS=1 is set"
    if _binary() is None:
        return "Orthanc is not installed (Debian package 'orthanc'; 'make pacs' as root)"
    if not _PLUGIN.is_file():
        return f"the Orthanc DICOMweb plugin is not installed ({_PLUGIN}; 'orthanc-dicomweb')"
    return None


@contextlib.contextmanager
def running_orthanc(tmp: Path, *, timeout_s: float = 60.0) -> Iterator[Orthanc]:
    """Start Orthanc with a throw-away storage under `tmp`; stop it on exit."""
    binary = _binary()
    if binary is None:
        raise RuntimeError(orthanc_missing())
    tmp.mkdir(parents=True, exist_ok=True)
    port = free_port()
    config = {
        "Name": "MRC-test",
        "StorageDirectory": str(tmp / "storage"),
        "IndexDirectory": str(tmp / "index"),
        "HttpPort": port,
        "DicomServerEnabled": False,
        "DicomPort": free_port(),
        "RemoteAccessAllowed": False,
        "AuthenticationEnabled": False,
        "HttpBindAddress": "127.0.0.1",
        "Plugins": [str(PLUGIN_DIR)],
        "DicomWeb": {"Enable": True, "Root": "/dicom-web/"},
        "StorageCompression": False,
        "HttpCompressionEnabled": False,
    }
    path = tmp / "orthanc.json"
    path.write_text(json.dumps(config), encoding="utf-8")
    log = open(tmp / "orthanc.log", "wb")  # closed in finally
    proc = subprocess.Popen([binary, str(path)], stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                text = (tmp / "orthanc.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"Orthanc exited with {proc.returncode}: {text}")
            try:
                with urllib.request.urlopen(f"{url}/system", timeout=2) as r:
                    if r.status == 200:
                        break
            except (urllib.error.URLError, OSError):
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"Orthanc did not answer on {url} in {timeout_s} s")
            time.sleep(0.2)
        yield Orthanc(url=url, dicomweb=f"{url}/dicom-web")
    finally:
        proc.kill()
        proc.wait(timeout=30)
        log.close()


def upload(orthanc: Orthanc, path: Path) -> dict:
    """Upload one DICOM file through Orthanc's REST ``POST /instances``."""
    req = urllib.request.Request(
        f"{orthanc.url}/instances", data=Path(path).read_bytes(), method="POST",
        headers={"Content-Type": "application/dicom"},
    )
    with urllib.request.urlopen(req, timeout=60) as r:
        return json.loads(r.read())


def patients(orthanc: Orthanc) -> dict[str, int]:
    """PatientID -> number of studies, for every patient record of the Orthanc."""
    with urllib.request.urlopen(f"{orthanc.url}/patients?expand", timeout=30) as r:
        records = json.loads(r.read())
    return {p["MainDicomTags"].get("PatientID", ""): len(p["Studies"]) for p in records}


def study_modalities(orthanc: Orthanc, study_uid: str) -> list[str]:
    """The modalities of the series of the study `study_uid`, sorted (REST
    ``/tools/find``); one study of that UID is expected."""
    query = json.dumps({"Level": "Study", "Query": {"StudyInstanceUID": study_uid}}).encode()
    req = urllib.request.Request(f"{orthanc.url}/tools/find", data=query, method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        (study,) = json.loads(r.read())
    with urllib.request.urlopen(f"{orthanc.url}/studies/{study}/series", timeout=30) as r:
        return sorted(s["MainDicomTags"]["Modality"] for s in json.loads(r.read()))


def patient_copy(source: Path, target: Path, patient_id: str, name: str) -> Path:
    """The source file as another patient's run (new study, series and instance UIDs, the
    same pixels), written to `target`."""
    import warnings

    import pydicom
    from pydicom.uid import generate_uid

    with warnings.catch_warnings():  # the catheter file's UIDs are not conformant
        warnings.simplefilter("ignore")
        ds = pydicom.dcmread(source)
        ds.PatientID, ds.PatientName = patient_id, name
        ds.StudyInstanceUID, ds.SeriesInstanceUID = generate_uid(), generate_uid()
        ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
        ds.save_as(target)
    return target
