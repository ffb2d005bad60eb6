"""De-identification for derived DICOM objects: PS3.15 Annex E, Basic Application Profile.

:func:`deidentify` returns a cleaned copy of a source dataset (the source is never
modified); the derived objects (SEG, SC, SR) are then built from that copy, so they inherit
only the cleaned patient and study modules and reference the source under its new UIDs.

What it does, over every element (nested sequences included):

- private elements, curves (50xx) and overlays (60xx) are removed;
- every UID that is not a standard one (``1.2.840.10008.*``: SOP classes, transfer syntaxes,
  coding schemes) is replaced by a new one through a :class:`UIDMap`, the same old UID
  giving the same new UID throughout one export (the SEG, SC and SR reference the
  de-identified source consistently);
- Patient's Name and Patient ID become a pseudonym when a :class:`Pseudonyms` is given
  (what the exports do): ``MRC-`` and 24 hex digits of an HMAC-SHA256, under a key the
  site owns, of the source's Patient ID and its issuer, so that one patient keeps one
  pseudonym across exports and two patients get two (PS3.15 E.1: a consistent
  replacement); without one they become empty;
- Study ID, Accession Number, the study date and time and the referring physician become
  empty (action Z of Annex E); every other person name, date,
  time and date-time is removed (X), as are the free-text and identifying attributes of
  the profile's table (institution, station, descriptions, device serial number, comments,
  other patient IDs...);
- Patient Identity Removed (0012,0062) is set to ``YES`` and De-identification Method
  (0012,0063) and its code sequence (0012,0064; DCM 113100) say how.

References
----------
DICOM PS3.15 Annex E, Table E.1-1 (Application Level Confidentiality Profile Attributes).
"""

from __future__ import annotations

import copy
import hashlib
import hmac
import os
import secrets
import stat
from dataclasses import dataclass, field
from pathlib import Path

from pydicom.dataset import Dataset
from pydicom.sequence import Sequence as DicomSequence
from pydicom.uid import UID, generate_uid

from mrc.errors import InputError

__all__ = [
    "DEIDENTIFICATION_METHOD", "PSEUDONYM_KEY_ENV", "PSEUDONYM_KEY_FILE_ENV", "Pseudonyms",
    "UIDMap", "default_key_file", "deidentify", "is_deidentified", "mark_deidentified",
]

DEIDENTIFICATION_METHOD = "PS3.15 Annex E Basic Application Confidentiality Profile"  # LO: 64
_STANDARD_UID_ROOT = "1.2.840.10008."

# Action Z (kept, emptied): Type 2 attributes of the patient and study modules.
_EMPTIED = frozenset(
    {"PatientName", "PatientID", "PatientBirthDate", "PatientSex", "StudyID",
     "AccessionNumber", "StudyDate", "StudyTime", "ReferringPhysicianName"}
)
# Action X (removed): text attributes of Table E.1-1 that can identify (dates, times and
# person names are removed by VR as well).
_REMOVED = frozenset(
    {
        "OtherPatientIDs", "OtherPatientIDsSequence", "OtherPatientNames", "PatientAge",
        "PatientAddress", "PatientTelephoneNumbers", "PatientMotherBirthName",
        "PatientBirthName", "PatientSize", "PatientWeight", "MilitaryRank", "BranchOfService",
        "MedicalRecordLocator", "EthnicGroup", "Occupation", "AdditionalPatientHistory",
        "PatientComments", "PatientReligiousPreference", "PatientInsurancePlanCodeSequence",
        "IssuerOfPatientID", "InstitutionName", "InstitutionAddress",
        "InstitutionalDepartmentName", "InstitutionCodeSequence", "StationName",
        "StudyDescription", "SeriesDescription", "DerivationDescription",
        "ImageComments", "RequestAttributesSequence", "PerformedProcedureStepID",
        "PerformedProcedureStepDescription", "PerformedProcedureStepStartDate",
        "RequestedProcedureDescription", "ScheduledProcedureStepDescription",
        "AdmittingDiagnosesDescription", "AdmissionID", "ProtocolName", "DeviceSerialNumber",
        "DetectorID", "PlateID", "GantryID", "OperatorIdentificationSequence",
        "PhysiciansOfRecord", "PerformingPhysicianIdentificationSequence",
        "ReferencedPatientSequence", "ReferencedStudySequence", "ReferringPhysicianAddress",
        "ReferringPhysicianTelephoneNumbers", "RequestingPhysician",
        "ScheduledPatientInstitutionResidence",
        "ContentCreatorName", "VerifyingObserverName", "PersonName", "TextValue",
        "ResponsibleOrganization", "ResponsiblePerson", "PatientTransportArrangements",
        "CountryOfResidence", "RegionOfResidence", "CurrentPatientLocation",
        "AcquisitionDeviceProcessingDescription", "FrameComments", "DataSetTrailingPadding",
    }
)
_REMOVED_VRS = frozenset({"PN", "DA", "DT", "TM"})

PSEUDONYM_KEY_ENV = "MRC_PSEUDONYM_KEY"
PSEUDONYM_KEY_FILE_ENV = "MRC_PSEUDONYM_KEY_FILE"
PSEUDONYM_METHOD = "Patient ID and Name: HMAC-SHA256 pseudonym, site key"  # LO: 64
_MIN_KEY_CHARS = 16
_PSEUDONYM_HEX = 24  # 96 bits: two patients of one site share one with odds of ~n^2/2^97


def default_key_file() -> Path:
    """``MRC_PSEUDONYM_KEY_FILE``, else ``$XDG_CONFIG_HOME/mrc/pseudonym.key``
    (``~/.config/mrc/pseudonym.key``)."""
    env = os.environ.get(PSEUDONYM_KEY_FILE_ENV, "").strip()
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME", "").strip() or str(Path.home() / ".config")
    return Path(base) / "mrc" / "pseudonym.key"


def _check_key(key: str, where: str) -> bytes:
    key = key.strip()
    if len(key) < _MIN_KEY_CHARS:
        raise InputError(
            f"{where}: the pseudonym key has {len(key)} characters, expected at least "
            f"{_MIN_KEY_CHARS} (a secret of the site, e.g. the output of "
            "'python -c \"import secrets; print(secrets.token_hex(32))\"')"
        )
    return key.encode()


@dataclass(frozen=True)
class Pseudonyms:
    """The site's pseudonyms of patients: HMAC-SHA256 of the source's Patient ID.

    The key is the site's: ``MRC_PSEUDONYM_KEY`` (the key itself), else the key file
    (:func:`default_key_file`), which :meth:`from_site` creates once, with 32 random bytes
    and mode 0600, when there is none. The same key gives the same pseudonym to the same
    patient on every export and machine; another key gives other pseudonyms (so keep it,
    back it up, and give it to every machine that exports for the site); whoever holds the
    key can test whether a given Patient ID is behind a pseudonym, so keep it secret.

    Attributes
    ----------
    key : bytes
        The HMAC key (not shown by ``repr``).
    origin : str
        Where it came from: ``MRC_PSEUDONYM_KEY`` or the key file's path.
    created : bool
        True when :meth:`from_site` has just created the key file.

    Examples
    --------
    >>> from pydicom.dataset import Dataset
    >>> p = Pseudonyms(b"a site secret of 16+ chars", "test")
    >>> a, b = Dataset(), Dataset()
    >>> a.PatientID, b.PatientID = "12345", "12346"
    >>> p.patient_id(a) == p.patient_id(a), p.patient_id(a) == p.patient_id(b)
    (True, False)
    >>> p.patient_id(a)[:4], len(p.patient_id(a))
    ('MRC-', 28)
    """

    key: bytes = field(repr=False)
    origin: str
    created: bool = False

    @classmethod
    def from_site(cls) -> Pseudonyms:
        """The site's key: ``MRC_PSEUDONYM_KEY``, else the key file (created if absent).

        Raises
        ------
        InputError
            A key shorter than 16 characters, a key file others can read (``chmod 600``),
            or one that cannot be read or created (the remedy is named).
        """
        env = os.environ.get(PSEUDONYM_KEY_ENV, "")
        if env.strip():
            return cls(_check_key(env, PSEUDONYM_KEY_ENV), PSEUDONYM_KEY_ENV)
        path = default_key_file()
        remedy = (f"set {PSEUDONYM_KEY_ENV} (the key) or {PSEUDONYM_KEY_FILE_ENV} (a file "
                  "holding it) to the site's pseudonym key")
        created = False
        try:
            if not path.exists():
                path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
                try:
                    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
                except FileExistsError:  # another export created it meanwhile
                    pass
                else:
                    with os.fdopen(fd, "w", encoding="ascii") as f:
                        f.write(secrets.token_hex(32) + "\n")
                    created = True
            mode = path.stat().st_mode
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            reason = getattr(exc, "strerror", None) or type(exc).__name__
            raise InputError(f"{path}: cannot read or create the pseudonym key ({reason}); "
                             f"{remedy}") from exc
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise InputError(
                f"{path}: the pseudonym key is readable by other users (mode "
                f"{stat.S_IMODE(mode):03o}); run 'chmod 600 {path}'"
            )
        return cls(_check_key(text, str(path)), str(path), created)

    def _digest(self, *parts: str) -> str:
        message = "\x00".join(parts).encode("utf-8")
        return hmac.new(self.key, message, hashlib.sha256).hexdigest().upper()

    def patient_id(self, ds: Dataset) -> str | None:
        """The pseudonym of the patient of `ds` (``MRC-`` + 24 hex digits), or None when
        `ds` names no patient (empty Patient ID, Name and Birth Date).

        Keyed on Patient ID with Issuer of Patient ID (and its Universal Entity ID, when
        given); a source without a Patient ID is keyed on Patient's Name and Birth Date.
        """
        pid = str(ds.get("PatientID", "") or "").strip()
        if pid:
            issuer = str(ds.get("IssuerOfPatientID", "") or "").strip()
            qualifiers = ds.get("IssuerOfPatientIDQualifiersSequence") or []
            universal = str(qualifiers[0].get("UniversalEntityID", "") or "").strip() \
                if len(qualifiers) else ""
            digest = self._digest("id", pid, issuer, universal)
        else:
            name = str(ds.get("PatientName", "") or "").strip()
            birth = str(ds.get("PatientBirthDate", "") or "").strip()
            if not name and not birth:
                return None
            digest = self._digest("name", name, birth)
        return f"MRC-{digest[:_PSEUDONYM_HEX]}"

    def note(self) -> str:
        """One line for the user: which key made the pseudonyms."""
        where = (f"the key in {PSEUDONYM_KEY_ENV}" if self.origin == PSEUDONYM_KEY_ENV
                 else f"the site key {self.origin}")
        made = (" (created now: keep it and back it up; another key gives other "
                "pseudonyms)" if self.created else "")
        return f"pseudonymous Patient ID and Name (HMAC-SHA256 with {where}){made}"


@dataclass
class UIDMap:
    """Old UID -> new UID, the same for one export (or for every export sharing a salt).

    With a `salt` the mapping is deterministic (a hash of salt and UID), so objects
    exported on different days for the same source still reference one de-identified
    study; keep the salt secret. Without one a random salt is drawn.
    """

    salt: str = field(default_factory=lambda: secrets.token_hex(16))
    mapping: dict[str, str] = field(default_factory=dict)

    def __call__(self, uid: str) -> str:
        """The new UID of `uid` (a standard UID is returned unchanged)."""
        uid = str(uid).strip()
        if not uid or uid.startswith(_STANDARD_UID_ROOT):
            return uid
        if uid not in self.mapping:
            digest = hashlib.sha256(f"{self.salt}\x00{uid}".encode()).hexdigest()
            self.mapping[uid] = str(generate_uid(entropy_srcs=[digest]))
        return self.mapping[uid]


def _clean(ds: Dataset, uids: UIDMap) -> None:
    for elem in list(ds):
        tag = elem.tag
        if tag.is_private or (tag.group & 0xFF00) in (0x5000, 0x6000):
            del ds[tag]
            continue
        keyword = elem.keyword
        if keyword in _EMPTIED:
            elem.value = "" if elem.VR != "SQ" else DicomSequence()
            continue
        if keyword in _REMOVED or (elem.VR in _REMOVED_VRS and tag.group != 0x0002):
            del ds[tag]
            continue
        if elem.VR == "UI" and elem.value:
            values = elem.value if elem.VM > 1 else [elem.value]
            new = [UID(uids(str(v))) for v in values]
            elem.value = new if elem.VM > 1 else new[0]
        elif elem.VR == "SQ":
            for item in elem.value:
                _clean(item, uids)


def deidentify(ds: Dataset, uids: UIDMap | None = None, *,
               pseudonyms: Pseudonyms | None = None) -> Dataset:
    """A de-identified copy of `ds` (PS3.15 Annex E basic profile); `ds` is not modified.

    Parameters
    ----------
    ds : pydicom.dataset.Dataset
        The source (pixel data may be absent; they are copied as they are when present).
    uids : UIDMap, optional
        Shared by every object of one export; a fresh map otherwise.
    pseudonyms : Pseudonyms, optional
        Gives Patient ID and Patient's Name the patient's pseudonym; without it (or for a
        source that names no patient) they are empty.

    Returns
    -------
    pydicom.dataset.Dataset
        With ``PatientIdentityRemoved = "YES"`` and the method recorded.

    Examples
    --------
    >>> from pydicom.dataset import Dataset
    >>> ds = Dataset()
    >>> ds.PatientName, ds.PatientID, ds.StudyInstanceUID = "Doe^Jane", "12345", "1.2.3.4"
    >>> ds.InstitutionName = "General Hospital"
    >>> out = deidentify(ds)
    >>> str(out.PatientName), "InstitutionName" in out, out.StudyInstanceUID != "1.2.3.4"
    ('', False, True)
    >>> str(ds.PatientName)
    'Doe^Jane'
    """
    uids = uids if uids is not None else UIDMap()
    out = copy.deepcopy(ds)
    _clean(out, uids)
    meta = getattr(out, "file_meta", None)
    if meta is not None and "MediaStorageSOPInstanceUID" in meta:
        meta.MediaStorageSOPInstanceUID = uids(str(meta.MediaStorageSOPInstanceUID))
    pseudonym = pseudonyms.patient_id(ds) if pseudonyms is not None else None
    if pseudonym is not None:
        out.PatientID = pseudonym
        out.PatientName = pseudonym
    mark_deidentified(out)
    return out


def mark_deidentified(ds: Dataset) -> None:
    """Set (0012,0062) Patient Identity Removed and (0012,0063/0064) the method, in place;
    a pseudonymous Patient ID (``MRC-...``) is named in the method."""
    ds.PatientIdentityRemoved = "YES"
    pseudonymous = str(ds.get("PatientID", "") or "").startswith("MRC-")
    ds.DeidentificationMethod = (
        [DEIDENTIFICATION_METHOD, PSEUDONYM_METHOD] if pseudonymous
        else DEIDENTIFICATION_METHOD
    )
    code = Dataset()
    code.CodeValue = "113100"
    code.CodingSchemeDesignator = "DCM"
    code.CodeMeaning = "Basic Application Confidentiality Profile"
    ds.DeidentificationMethodCodeSequence = DicomSequence([code])


def is_deidentified(ds: Dataset) -> bool:
    """True when `ds` says its patient identity was removed (0012,0062)."""
    return str(ds.get("PatientIdentityRemoved", "")).upper() == "YES"
