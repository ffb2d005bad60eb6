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
- Patient's Name, Patient ID, Study ID, Accession Number, the study date and time and the
  referring physician become empty (action Z of Annex E); every other person name, date,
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
import secrets
from dataclasses import dataclass, field

from pydicom.dataset import Dataset
from pydicom.sequence import Sequence as DicomSequence
from pydicom.uid import UID, generate_uid

__all__ = [
    "DEIDENTIFICATION_METHOD", "UIDMap", "deidentify", "is_deidentified", "mark_deidentified",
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


def deidentify(ds: Dataset, uids: UIDMap | None = None) -> Dataset:
    """A de-identified copy of `ds` (PS3.15 Annex E basic profile); `ds` is not modified.

    Parameters
    ----------
    ds : pydicom.dataset.Dataset
        The source (pixel data may be absent; they are copied as they are when present).
    uids : UIDMap, optional
        Shared by every object of one export; a fresh map otherwise.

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
    mark_deidentified(out)
    return out


def mark_deidentified(ds: Dataset) -> None:
    """Set (0012,0062) Patient Identity Removed and (0012,0063/0064) the method, in place."""
    ds.PatientIdentityRemoved = "YES"
    ds.DeidentificationMethod = DEIDENTIFICATION_METHOD
    code = Dataset()
    code.CodeValue = "113100"
    code.CodingSchemeDesignator = "DCM"
    code.CodeMeaning = "Basic Application Confidentiality Profile"
    ds.DeidentificationMethodCodeSequence = DicomSequence([code])


def is_deidentified(ds: Dataset) -> bool:
    """True when `ds` says its patient identity was removed (0012,0062)."""
    return str(ds.get("PatientIdentityRemoved", "")).upper() == "YES"
