"""Query and retrieve XA/RF series over DICOMweb (QIDO-RS, WADO-RS) and store back (STOW-RS).

A series is named by a ``dicomweb:`` address::

    dicomweb:http://127.0.0.1:8042/dicom-web/studies/<StudyUID>/series/<SeriesUID>

:func:`find_series` lists the XA/RF series of a server (QIDO-RS, through
``dicomweb-client``), de-identified unless asked; :func:`load_dicomweb_sequence` fetches one
series (WADO-RS, original transfer syntax, with progress) into a local cache and reads it
with :func:`mrc.io.load_sequence`, so everything the file reader checks (XA/RF, decoders,
memory limit, spacing, frame time) applies unchanged; :func:`mrc.sources.open_sequence`
sends an address here. :func:`store_datasets` sends derived objects back (STOW-RS).

Authentication comes from the environment: ``MRC_DICOMWEB_TOKEN`` (a bearer token), or
``MRC_DICOMWEB_USER`` and ``MRC_DICOMWEB_PASSWORD`` (HTTP basic); none otherwise.
``MRC_DICOMWEB_URL`` names the default server; ``MRC_DICOMWEB_TIMEOUT`` (seconds, default
30) bounds every request; ``MRC_DICOMWEB_CACHE`` moves the cache (default
``$XDG_CACHE_HOME/mrc/dicomweb`` or ``~/.cache/mrc/dicomweb``).

Privacy: the study and series UIDs of an address are shown as ``<study>``/``<series>`` in
messages, logs and ``Sequence.source`` unless ``keep_identifiers=True``. The cache holds the
instances as the PACS sent them (identifiers included), in a folder only the user can read.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mrc._extras import require
from mrc._progress import progress as show_progress
from mrc.errors import PacsError, SequenceError

__all__ = [
    "DicomwebAddress",
    "PacsError",
    "SeriesInfo",
    "configured_server",
    "connect",
    "default_cache_dir",
    "find_series",
    "load_dicomweb_sequence",
    "parse_address",
    "retrieve_series",
    "store_datasets",
]

LOGGER = logging.getLogger("mrc.pacs")
SCHEME = "dicomweb:"
PROJECTION_MODALITIES = ("XA", "RF")
# XA, Enhanced XA, XRF, Enhanced XRF Image Storage.
_PROJECTION_SOP_CLASSES = frozenset(
    {
        "1.2.840.10008.5.1.4.1.1.12.1",
        "1.2.840.10008.5.1.4.1.1.12.1.1",
        "1.2.840.10008.5.1.4.1.1.12.2",
        "1.2.840.10008.5.1.4.1.1.12.2.1",
    }
)
_DEFAULT_TIMEOUT_S = 30.0
_UID = r"[0-9][0-9.]*"
_ADDRESS = re.compile(
    rf"^(?P<base>https?://[^\s?#]+?)/studies/(?P<study>{_UID})/series/(?P<series>{_UID})/?$"
)
_AUTH_REMEDY = (
    "set MRC_DICOMWEB_TOKEN (bearer token) or MRC_DICOMWEB_USER and MRC_DICOMWEB_PASSWORD "
    "(HTTP basic) to credentials the server accepts"
)

# QIDO-RS attributes of a series listing (tags as the JSON model names them).
_T_STUDY_UID, _T_SERIES_UID = "0020000D", "0020000E"
_T_MODALITY, _T_SERIES_NUMBER = "00080060", "00200011"
_T_N_INSTANCES, _T_N_FRAMES = "00201209", "00280008"
_T_SOP_CLASS, _T_SOP_UID = "00080016", "00080018"
_IDENTIFYING_FIELDS = {
    "PatientName": "00100010",
    "PatientID": "00100020",
    "PatientBirthDate": "00100030",
    "StudyDate": "00080020",
    "StudyTime": "00080030",
    "AccessionNumber": "00080050",
    "StudyDescription": "00081030",
    "SeriesDescription": "0008103E",
    "InstitutionName": "00080080",
}


@dataclass(frozen=True)
class DicomwebAddress:
    """One series on a DICOMweb server.

    Attributes
    ----------
    base_url : str
        The DICOMweb root, e.g. ``http://127.0.0.1:8042/dicom-web``.
    study_uid, series_uid : str
        Study and Series Instance UIDs.
    """

    base_url: str
    study_uid: str
    series_uid: str

    def spec(self) -> str:
        """The ``dicomweb:`` address, UIDs included (what ``mrc compensate`` takes)."""
        return f"{SCHEME}{self.base_url}/studies/{self.study_uid}/series/{self.series_uid}"

    def redacted(self) -> str:
        """The address with the UIDs replaced, for messages and logs."""
        return f"{SCHEME}{self.base_url}/studies/<study>/series/<series>"

    def shown(self, keep_identifiers: bool) -> str:
        """:meth:`spec` when identifiers are kept, else :meth:`redacted`."""
        return self.spec() if keep_identifiers else self.redacted()


@dataclass(frozen=True)
class SeriesInfo:
    """One series of a :func:`find_series` listing.

    ``identifiers`` (patient name and ID, birth date, study date and time, accession,
    descriptions, institution) is empty unless the listing was asked with
    ``keep_identifiers=True``. ``address`` holds the UIDs: it is what opens the series.
    """

    address: DicomwebAddress
    modality: str
    series_number: int | None
    n_instances: int | None
    n_frames: int | None
    identifiers: dict[str, str] = field(default_factory=dict)

    @property
    def spec(self) -> str:
        """The ``dicomweb:`` address to pass to ``mrc compensate`` / ``load_sequence``."""
        return self.address.spec()


# --------------------------------------------------------------------------- addresses


def parse_address(text: str) -> DicomwebAddress:
    """Parse ``dicomweb:URL/studies/S/series/R`` (the ``dicomweb:`` prefix is optional).

    Raises
    ------
    SequenceError
        Not of that form (the message shows the expected form).

    Examples
    --------
    >>> a = parse_address("dicomweb:http://127.0.0.1:8042/dicom-web/studies/1.2/series/1.2.3")
    >>> a.base_url, a.study_uid, a.series_uid
    ('http://127.0.0.1:8042/dicom-web', '1.2', '1.2.3')
    """
    raw = str(text).strip()
    body = raw[len(SCHEME):] if raw.lower().startswith(SCHEME) else raw
    match = _ADDRESS.match(body)
    if match is None:
        shown = _redact_uids(raw)
        raise SequenceError(
            f"{shown}: not a DICOMweb series address; expected "
            "dicomweb:http(s)://HOST[:PORT]/ROOT/studies/STUDY_UID/series/SERIES_UID "
            "(list the series with 'mrc pacs find URL')"
        )
    return DicomwebAddress(match["base"].rstrip("/"), match["study"], match["series"])


def _redact_uids(text: str) -> str:
    return re.sub(r"\d+(\.\d+){3,}", "<uid>", text)


def _check_base_url(url: str) -> str:
    url = str(url).strip().rstrip("/")
    if url.lower().startswith(SCHEME):
        url = url[len(SCHEME):]
    if not re.match(r"^https?://[^\s/?#]+", url):
        raise PacsError(
            f"{url or 'URL'}: not a DICOMweb server URL; expected http(s)://HOST[:PORT]/ROOT, "
            "e.g. http://127.0.0.1:8042/dicom-web"
        )
    return url


# --------------------------------------------------------------------------- connection


def _timeout_s(timeout_s: float | None) -> float:
    if timeout_s is not None:
        try:
            value = float(timeout_s)
        except (TypeError, ValueError):
            raise PacsError(
                f"timeout: expected a number of seconds, got {timeout_s!r}"
            ) from None
    else:
        text = os.environ.get("MRC_DICOMWEB_TIMEOUT", "")
        try:
            value = float(text) if text.strip() else _DEFAULT_TIMEOUT_S
        except ValueError:
            raise PacsError(
                f"MRC_DICOMWEB_TIMEOUT: expected a number of seconds, got {text!r}; "
                "unset it or give e.g. 30"
            ) from None
    if not value > 0:
        raise PacsError(f"timeout: expected a positive number of seconds, got {value!r}")
    return value


def _session(base_url: str):
    import requests

    session = requests.Session()
    token = os.environ.get("MRC_DICOMWEB_TOKEN", "").strip()
    user = os.environ.get("MRC_DICOMWEB_USER", "")
    if token:
        session.headers["Authorization"] = f"Bearer {token}"
    elif user:
        session.auth = (user, os.environ.get("MRC_DICOMWEB_PASSWORD", ""))
    # trust_env stays on: REQUESTS_CA_BUNDLE (a hospital CA), HTTPS_PROXY and NO_PROXY apply.
    return session


@dataclass(frozen=True)
class _Connection:
    base_url: str
    client: Any
    session: Any
    timeout_s: float


class _DropChatter(logging.Filter):
    """dicomweb-client logs every query with its UIDs at INFO; keep only its warnings."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING


_CHATTER = _DropChatter()


def connect(url: str, *, timeout_s: float | None = None) -> _Connection:
    """A DICOMweb connection to `url` (its root), authenticated from the environment."""
    DICOMwebClient = require("pacs", "dicomweb_client").DICOMwebClient

    chatty = logging.getLogger("dicomweb_client")
    if _CHATTER not in chatty.filters:
        chatty.addFilter(_CHATTER)

    base = _check_base_url(url)
    timeout = _timeout_s(timeout_s)
    session = _session(base)
    client = DICOMwebClient(base, session=session, timeout=timeout, permissive_uid=True)
    # Its default retries every failure 5 times with exponential back-off (a refused
    # connection took a minute to report); one attempt, then a clear message.
    client.set_http_retry_params(retry=False)
    return _Connection(base, client, session, timeout)


def _http_error(exc: BaseException, base_url: str, what: str, timeout_s: float) -> PacsError:
    """One-line error for a failed request: unreachable, timeout, 401/403, other status."""
    import requests

    if isinstance(exc, requests.exceptions.Timeout):
        return PacsError(
            f"{base_url}: no answer to the {what} within {timeout_s:g} s; check the server, "
            "or raise MRC_DICOMWEB_TIMEOUT"
        )
    if isinstance(exc, requests.exceptions.SSLError):
        return PacsError(
            f"{base_url}: the server's TLS certificate is not trusted ({what}); set "
            "REQUESTS_CA_BUNDLE to the hospital's CA bundle, or check the URL"
        )
    if isinstance(exc, requests.exceptions.ConnectionError):
        return PacsError(
            f"{base_url}: cannot reach the DICOMweb server ({what}: connection failed); "
            "check the URL, the port and that the server is running"
        )
    response = getattr(exc, "response", None)
    status = getattr(response, "status_code", None)
    if status in (401, 403):
        word = "authentication required" if status == 401 else "access refused"
        return PacsError(f"{base_url}: {word} (HTTP {status}) for the {what}; {_AUTH_REMEDY}")
    if status is not None:
        return PacsError(
            f"{base_url}: the server answered HTTP {status} to the {what}; check the URL "
            "(its DICOMweb root, e.g. .../dicom-web) and the server's log"
        )
    return PacsError(f"{base_url}: the {what} failed ({type(exc).__name__}); check the server")


def _request(conn: _Connection, what: str, call: Callable[[], Any]) -> Any:
    import requests

    from mrc.io._common import _quiet_pydicom

    try:
        # pydicom warns and logs about non-conformant UIDs in the answers, quoting them.
        with _quiet_pydicom(conn.base_url):
            return call()
    except requests.exceptions.RequestException as exc:
        raise _http_error(exc, conn.base_url, what, conn.timeout_s) from exc
    except (ValueError, KeyError, TypeError) as exc:  # an answer that is not DICOM JSON
        raise PacsError(
            f"{conn.base_url}: unusable answer to the {what} ({type(exc).__name__}); check "
            "that the URL is the server's DICOMweb root"
        ) from exc


# --------------------------------------------------------------------------- QIDO-RS


def _value(item: dict, tag: str) -> Any:
    values = (item.get(tag) or {}).get("Value") or []
    if not values:
        return None
    first = values[0]
    if isinstance(first, dict):  # a PN in the JSON model
        return first.get("Alphabetic")
    return first


def _int_or_none(value: Any) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


def _check_date(study_date: str | None) -> str | None:
    if study_date is None or not str(study_date).strip():
        return None
    text = str(study_date).strip()
    if not re.fullmatch(r"(\d{8})?(-(\d{8})?)?", text) or text == "-":
        raise PacsError(
            f"study date: expected YYYYMMDD or a range YYYYMMDD-YYYYMMDD, got {text!r}"
        )
    return text


def find_series(
    url: str,
    *,
    patient_id: str | None = None,
    study_date: str | None = None,
    modality: str | Iterable[str] | None = None,
    keep_identifiers: bool = False,
    limit: int | None = None,
    timeout_s: float | None = None,
) -> list[SeriesInfo]:
    """List the series of a DICOMweb server (QIDO-RS ``/series``).

    Parameters
    ----------
    url : str
        The DICOMweb root, e.g. ``http://127.0.0.1:8042/dicom-web``.
    patient_id : str, optional
        Only this Patient ID.
    study_date : str, optional
        ``YYYYMMDD`` or a range ``YYYYMMDD-YYYYMMDD``.
    modality : str or iterable of str, optional
        Default ``("XA", "RF")``, the projection X-ray modalities MRC reads.
    keep_identifiers : bool
        Explicit opt-in: fill :attr:`SeriesInfo.identifiers`.
    limit : int, optional
        At most this many series per modality.
    timeout_s : float, optional
        Per request; default ``MRC_DICOMWEB_TIMEOUT`` or 30 s.

    Returns
    -------
    list of SeriesInfo
        Ordered by modality, then study, then series number.

    Raises
    ------
    PacsError
        Unreachable server, timeout, HTTP 401/403 (with the remedy), other HTTP errors, a
        malformed date.
    """
    conn = connect(url, timeout_s=timeout_s)
    modalities = (
        PROJECTION_MODALITIES if modality is None
        else (modality,) if isinstance(modality, str) else tuple(modality)
    )
    modalities = tuple(m.strip().upper() for m in modalities if m and m.strip())
    date = _check_date(study_date)
    fields = ["NumberOfFrames", "NumberOfSeriesRelatedInstances"]
    if keep_identifiers:  # asked for only when they will be shown
        fields += list(_IDENTIFYING_FIELDS)
    found: list[SeriesInfo] = []
    for mod in modalities:
        filters: dict[str, Any] = {"Modality": mod}
        if patient_id:
            filters["PatientID"] = patient_id
        if date:
            filters["StudyDate"] = date
        items = _request(
            conn, "series query (QIDO-RS)",
            lambda filters=filters: conn.client.search_for_series(
                search_filters=filters, fields=fields, limit=limit
            ),
        )
        for item in items or []:
            study, series = _value(item, _T_STUDY_UID), _value(item, _T_SERIES_UID)
            if not study or not series:
                continue
            ids: dict[str, str] = {}
            if keep_identifiers:
                for kw, tag in _IDENTIFYING_FIELDS.items():
                    val = _value(item, tag)
                    if val not in (None, ""):
                        ids[kw] = str(val)
            found.append(
                SeriesInfo(
                    address=DicomwebAddress(conn.base_url, str(study), str(series)),
                    modality=str(_value(item, _T_MODALITY) or mod),
                    series_number=_int_or_none(_value(item, _T_SERIES_NUMBER)),
                    n_instances=_int_or_none(_value(item, _T_N_INSTANCES)),
                    n_frames=_int_or_none(_value(item, _T_N_FRAMES)),
                    identifiers=ids,
                )
            )
    found = [_count_frames(conn, s) if s.n_frames is None else s for s in found]
    found.sort(key=lambda s: (s.modality, s.address.study_uid, s.series_number or 0))
    return found


def _count_frames(conn: _Connection, info: SeriesInfo) -> SeriesInfo:
    """``info`` with its frames counted over its instances (QIDO-RS, one request).

    (0028,0008) NumberOfFrames is an instance attribute: most servers give none at the
    series level, and a series of single-frame instances has none at all (one frame each).
    Left unknown (None) when the query fails.
    """
    import dataclasses

    a = info.address
    try:
        instances = conn.client.search_for_instances(
            study_instance_uid=a.study_uid, series_instance_uid=a.series_uid,
            fields=["NumberOfFrames"],
        )
    except Exception:  # a listing must not fail on one series' count
        return info
    if not instances:
        return info
    n = sum(max(1, _int_or_none(_value(item, _T_N_FRAMES)) or 1) for item in instances)
    return dataclasses.replace(info, n_frames=n, n_instances=info.n_instances or len(instances))


def _series_instances(
    conn: _Connection, address: DicomwebAddress, shown: str, *, projection_only: bool = True
) -> list[dict]:
    """The instances of the series (QIDO-RS), checked to be XA/RF images unless told.

    One instance-level query (the series' Modality included), so that opening a series
    costs one round trip before the retrieval.
    """
    instances = _request(
        conn, "instance query (QIDO-RS)",
        lambda: conn.client.search_for_instances(
            study_instance_uid=address.study_uid, series_instance_uid=address.series_uid,
            fields=["NumberOfFrames", "Modality", "Rows", "Columns", "BitsAllocated"],
        ),
    )
    if not instances:
        raise SequenceError(
            f"{shown}: no such series on the server; list the series with "
            f"'mrc pacs find {conn.base_url}'"
        )
    modality = str(_value(instances[0], _T_MODALITY) or "")
    if projection_only and modality and modality not in PROJECTION_MODALITIES:
        raise SequenceError(
            f"{shown}: (0008,0060) Modality is {modality!r}, expected XA or RF (an X-ray "
            "angiography or fluoroscopy run); pick an XA/RF series ('mrc pacs find')"
        )
    instances = [i for i in instances or [] if _value(i, _T_SOP_UID)]
    if not instances:
        raise SequenceError(f"{shown}: the series has no instances on the server")
    if not projection_only:
        return instances
    images = [i for i in instances if _value(i, _T_SOP_CLASS) in _PROJECTION_SOP_CLASSES]
    if not images:
        classes = sorted({str(_value(i, _T_SOP_CLASS)) for i in instances})
        raise SequenceError(
            f"{shown}: no X-Ray Angiographic or Radiofluoroscopic image in the series "
            f"((0008,0016) SOPClassUID {', '.join(classes[:3])}); pick an XA/RF series"
        )
    return images


def _check_declared_size(instances: list[dict], shown: str, memory_limit) -> None:
    """Refuse a series whose declared frames exceed the memory limit (before fetching)."""
    from mrc.io.limits import check_decoded_size, resolve_memory_limit

    total, frames = 0, 0
    for item in instances:
        n = _int_or_none(_value(item, _T_N_FRAMES)) or 1
        rows = _int_or_none(_value(item, "00280010"))
        cols = _int_or_none(_value(item, "00280011"))
        bits = _int_or_none(_value(item, "00280100"))
        if not rows or not cols or not bits:
            return  # not declared by this server: the reader checks after the retrieval
        total += n * rows * cols * max(1, (bits + 7) // 8)
        frames += n
    check_decoded_size(shown, total, what=f"{frames} declared frames",
                       limit=resolve_memory_limit(memory_limit))


# --------------------------------------------------------------------------- WADO-RS


def configured_server() -> str | None:
    """The DICOMweb root configured for this machine (``MRC_DICOMWEB_URL``), or None.

    What ``mrc pacs find`` uses without a URL and what the app's "Open from PACS" panel
    shows as its default server.
    """
    url = os.environ.get("MRC_DICOMWEB_URL", "").strip()
    return url or None


def default_cache_dir() -> Path:
    """``MRC_DICOMWEB_CACHE``, else ``$XDG_CACHE_HOME/mrc/dicomweb`` (``~/.cache``)."""
    env = os.environ.get("MRC_DICOMWEB_CACHE", "").strip()
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or str(Path.home() / ".cache")
    return Path(base) / "mrc" / "dicomweb"


def _key(*parts: str) -> str:
    return hashlib.sha256("\x00".join(parts).encode()).hexdigest()[:24]


def _split_multipart(body: bytes, content_type: str) -> list[bytes]:
    """The parts of a ``multipart/related`` body (RFC 2046), headers stripped."""
    match = re.search(r'boundary="?([^";]+)"?', content_type)
    if match is None:
        return [body]
    boundary = b"--" + match.group(1).encode()
    parts = []
    for chunk in body.split(boundary)[1:]:
        if chunk.startswith(b"--"):
            break
        _head, sep, payload = chunk.partition(b"\r\n\r\n")
        if not sep:
            continue
        if payload.endswith(b"\r\n"):
            payload = payload[:-2]
        parts.append(payload)
    return parts


def _fetch_instance(
    conn: _Connection,
    address: DicomwebAddress,
    sop_uid: str,
    target: Path,
    progress: Callable[[int, int, int], None] | None,
    index: int,
    count: int,
) -> int:
    """WADO-RS one instance in its stored transfer syntax into `target`; bytes fetched."""
    url = (f"{conn.base_url}/studies/{address.study_uid}/series/{address.series_uid}"
           f"/instances/{sop_uid}")
    accept = 'multipart/related; type="application/dicom"; transfer-syntax=*'

    def get() -> tuple[bytes, str]:
        with conn.session.get(url, headers={"Accept": accept}, stream=True,
                              timeout=conn.timeout_s) as r:
            r.raise_for_status()
            chunks, got = [], 0
            for chunk in r.iter_content(chunk_size=1 << 20):
                chunks.append(chunk)
                got += len(chunk)
                if progress is not None:
                    progress(index, count, got)
            return b"".join(chunks), r.headers.get("Content-Type", "")

    body, ctype = _request(conn, "instance retrieval (WADO-RS)", get)
    parts = _split_multipart(body, ctype) if "multipart" in ctype.lower() else [body]
    if len(parts) != 1 or len(parts[0]) < 132:
        raise PacsError(
            f"{conn.base_url}: the instance retrieval (WADO-RS) gave {len(parts)} parts, "
            "expected one DICOM instance; check the server's DICOMweb plugin"
        )
    data = parts[0]
    if data[128:132] != b"DICM" and data[:2] == b"\x02\x00":
        # File meta without the Part 10 preamble (how some servers store what they got).
        data = b"\x00" * 128 + b"DICM" + data
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, target)
    return len(parts[0])


def retrieve_series(
    address: DicomwebAddress | str,
    *,
    cache_dir: str | os.PathLike | None = None,
    progress: Callable[[int, int, int], None] | None = None,
    timeout_s: float | None = None,
    keep_identifiers: bool = False,
    projection_only: bool = True,
    memory_limit: int | str | None = None,
) -> list[Path]:
    """Fetch the XA/RF instances of a series into the local cache; their files.

    An instance already in the cache (same server, study, series and SOP Instance UID:
    DICOM instances never change under their UID) is not fetched again; files of the
    series' cache folder that the server no longer lists are removed.

    Parameters
    ----------
    address : DicomwebAddress or str
        The series (a ``dicomweb:`` string is parsed).
    cache_dir : path-like, optional
        Default :func:`default_cache_dir`.
    progress : callable, optional
        ``progress(instance_index, n_instances, bytes_of_this_instance)`` while fetching;
        default the instances counted on stderr (:func:`mrc._progress.progress`: a bar on
        a terminal, plain lines elsewhere).
    timeout_s : float, optional
        Per request.
    keep_identifiers : bool
        Show the UIDs in messages (else ``<study>``/``<series>``).
    projection_only : bool
        Refuse a series that is not XA/RF (default); False fetches any series (e.g. the
        SEG and SR stored back).
    memory_limit : int or str, optional
        As in :func:`mrc.io.load_sequence`: when the server declares the frames' sizes
        (NumberOfFrames, Rows, Columns, BitsAllocated), a series above the limit is refused
        before anything is fetched.

    Returns
    -------
    list of Path
        One file per instance, in the server's order.
    """
    if isinstance(address, str):
        address = parse_address(address)
    shown = address.shown(keep_identifiers)
    conn = connect(address.base_url, timeout_s=timeout_s)
    instances = _series_instances(conn, address, shown, projection_only=projection_only)
    if projection_only:
        _check_declared_size(instances, shown, memory_limit)
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    folder = root / _key(address.base_url, address.study_uid, address.series_uid)
    try:
        # Only the user may read the cached instances (they hold the identifiers); a cache
        # root the user chose keeps its own mode.
        root.mkdir(parents=True, exist_ok=True, mode=0o700)
        folder.mkdir(exist_ok=True, mode=0o700)
        if not os.access(folder, os.W_OK):
            raise PermissionError(13, "not writable")
    except OSError as exc:
        raise PacsError(
            f"{root}: cannot write the DICOMweb cache ({exc.strerror or exc}); set "
            "MRC_DICOMWEB_CACHE to a writable folder"
        ) from exc
    files: list[Path] = []
    fetched = n_cached = 0
    start = time.perf_counter()
    # The caller's progress, else ours: instances counted, this one's bytes after the count.
    with show_progress(len(instances), "mrc: DICOMweb retrieve", unit="instance",
                       enabled=progress is None) as bar:

        def show_bytes(index: int, count: int, got: int) -> None:
            bar.status(f"{got / 1e6:.1f} MB")

        report = show_bytes if progress is None else progress
        for i, item in enumerate(instances):
            sop = str(_value(item, _T_SOP_UID))
            target = folder / f"{_key(sop)}.dcm"
            if target.is_file():
                n_cached += 1
            else:
                fetched += _fetch_instance(conn, address, sop, target, report, i,
                                           len(instances))
            files.append(target)
            bar.advance()
    keep = {f.name for f in files}
    for stale in folder.glob("*.dcm"):
        if stale.name not in keep:
            stale.unlink(missing_ok=True)
    LOGGER.info(
        "%s: %d instances (%d bytes fetched, %d from the cache) in %.2f s",
        shown, len(files), fetched, n_cached,
        time.perf_counter() - start,
    )
    return files


def load_dicomweb_sequence(
    spec: str,
    *,
    pixel_mm: float | None = None,
    keep_identifiers: bool = False,
    memory_limit: int | str | None = None,
    cache_dir: str | os.PathLike | None = None,
    progress: Callable[[int, int, int], None] | None = None,
    timeout_s: float | None = None,
):
    """Load a ``dicomweb:`` series as a :class:`~mrc.io.Sequence` (what ``open_sequence`` calls).

    The series is fetched with :func:`retrieve_series` and read by
    :func:`mrc.io.load_sequence` from the cache (one multi-frame instance, or a series of
    single-frame instances). ``metadata["format"]`` is ``"dicomweb"``; ``source`` is the
    address (UIDs redacted unless `keep_identifiers`); ``name`` is ``dicomweb-<hash>``.

    Raises
    ------
    PacsError
        Unreachable server, timeout, HTTP 401/403 or other HTTP errors.
    SequenceError
        Malformed address, missing series, a series that is not XA/RF, and every error of
        reading the DICOM itself.
    """
    from mrc.io.limits import resolve_memory_limit
    from mrc.io.loader import check_pixel_mm, load_sequence

    check_pixel_mm(pixel_mm)  # bad values are refused before anything is fetched
    resolve_memory_limit(memory_limit)
    address = parse_address(spec)
    files = retrieve_series(
        address, cache_dir=cache_dir, progress=progress, timeout_s=timeout_s,
        keep_identifiers=keep_identifiers, memory_limit=memory_limit,
    )
    target = files[0] if len(files) == 1 else files[0].parent
    shown = address.shown(keep_identifiers)
    try:
        seq = load_sequence(
            target, pixel_mm=pixel_mm, keep_identifiers=keep_identifiers,
            memory_limit=memory_limit,
        )
    except SequenceError as exc:
        # The reader names the cache file; the user knows the series by its address.
        raise SequenceError(str(exc).replace(str(target), shown)) from exc
    metadata = dict(seq.metadata)
    metadata["format"] = "dicomweb"
    metadata["n_instances"] = len(files)
    name = "dicomweb-" + _key(address.base_url, address.study_uid, address.series_uid)[:8]
    return dataclasses.replace(seq, name=name, source=shown, metadata=metadata)


# --------------------------------------------------------------------------- STOW-RS


def store_datasets(url: str, datasets: list, *, timeout_s: float | None = None) -> int:
    """Store DICOM datasets on a DICOMweb server (STOW-RS); the number stored.

    Raises
    ------
    PacsError
        Unreachable server, timeout, HTTP 401/403, a refused or partly refused store.
    """
    conn = connect(url, timeout_s=timeout_s)
    for ds in datasets:  # sent as Part 10 files, preamble included
        if getattr(ds, "preamble", None) is None:
            ds.preamble = b"\x00" * 128
    answer = _request(conn, "store (STOW-RS)", lambda: conn.client.store_instances(datasets))
    failed = answer.get("FailedSOPSequence") if answer is not None else None
    if failed:
        raise PacsError(
            f"{conn.base_url}: the server refused {len(failed)} of {len(datasets)} objects "
            "(STOW-RS FailedSOPSequence); check the server's log"
        )
    return len(datasets)
