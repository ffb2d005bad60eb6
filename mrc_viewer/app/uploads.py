"""What an upload or a typed path may be, checked before anything is stored or opened.

:func:`check_upload_name` and :func:`check_upload_size` vet an upload; the ASGI middleware
:class:`UploadGuard` applies them before Gradio stores a byte; :func:`resolve_user_path`
keeps typed paths inside the app's working folder; :func:`discard_uploads` removes
Gradio's temporary copies.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import time
from collections.abc import Sequence
from pathlib import Path

from mrc.errors import InputError, SequenceError
from mrc.frames import safe_name as frame_safe_name
from mrc.io.images import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS
from mrc_viewer.app.session import GRADIO_DIR, SESSIONS_DIR

__all__ = [
    "DEFAULT_MAX_UPLOAD_BYTES", "MASK_SUFFIXES", "UPLOAD_SUFFIXES", "UploadGuard",
    "check_upload_name", "check_upload_size", "discard_uploads", "resolve_user_path",
    "safe_name",
]

log = logging.getLogger("mrc.app")


DEFAULT_MAX_UPLOAD_BYTES = 2 * 1024**3
_DICOM_SUFFIXES = frozenset({".dcm", ".dicom", ".dic", ".ima"})


UPLOAD_SUFFIXES = frozenset(
    _DICOM_SUFFIXES | {".npy", ".npz", ".zip"} | IMAGE_EXTENSIONS | VIDEO_EXTENSIONS | {""})
"""File name endings an upload may have ("" is a DICOM file without an extension; a zip
archive holds a folder of frames or DICOM files)."""


MASK_SUFFIXES = frozenset({".png", ".tif", ".tiff"})
"""File name endings a mask upload may have."""


_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def check_upload_name(name: str, *, suffixes: frozenset[str] = UPLOAD_SUFFIXES) -> str:
    """The file name of an upload, refused when unsafe or of a type the app cannot read.

    Refused: an empty name, a NUL byte or another control character, a path (``/``,
    ``\\``, ``..``) and endings not in ``suffixes``. Returns the name unchanged (it is made
    safe for the disk when stored: leading dots and other characters replaced).
    """
    shown = repr(name)[:80]
    if not name or not name.strip():
        raise InputError("upload: the file has no name; give it one (e.g. run1.dcm)")
    if _CONTROL.search(name):
        raise InputError(f"upload: the file name {shown} holds a NUL byte or a control "
                         "character; rename the file")
    if "/" in name or "\\" in name or name in (".", ".."):
        raise InputError(f"upload: the file name {shown} is a path; upload the file "
                         "itself, under a plain name")
    suffix = Path(name).suffix.lower()
    if suffix not in suffixes:
        kinds = ", ".join(sorted(x for x in suffixes if x))
        raise InputError(f"upload: {shown} is not a type the app reads (got "
                         f"{suffix!r}; expected {kinds} or a DICOM file without extension)")
    return name


def check_upload_size(total: int, max_bytes: int) -> None:
    """Refuse an upload of ``total`` bytes over ``max_bytes``."""
    if total > max_bytes:
        raise InputError(f"upload: {total / 2**20:.0f} MiB is over the limit of "
                         f"{max_bytes / 2**20:.0f} MiB (the app's upload limit): copy the "
                         "file into the app's working folder and open it by its path")


def resolve_user_path(root: str | os.PathLike, text: str) -> Path:
    """A path typed by the user, resolved inside the app's working folder ``root``.

    Relative paths are taken from ``root``; anything that resolves outside it (``..``,
    absolute paths elsewhere, symbolic links leading out) is refused, and so are the
    sessions' folders (``mrc-sessions/``, other sessions' files) and a NUL byte or another
    control character.
    """
    text = (text or "").strip()
    if not text:
        raise InputError("path: type a file or folder inside the app's working folder")
    if _CONTROL.search(text):
        raise InputError(f"path: {repr(text)[:80]} holds a NUL byte or a control character "
                         "(pasted from elsewhere?); type the path again")
    root = Path(root).resolve()
    candidate = Path(text).expanduser()
    resolved = (candidate if candidate.is_absolute() else root / candidate).resolve()
    if resolved != root and root not in resolved.parents:
        raise InputError(
            f"path: {text!r} is outside the app's working folder {root}; "
            "copy the file there or upload it"
        )
    sessions = root / SESSIONS_DIR
    if resolved == sessions or sessions in resolved.parents:
        raise InputError(f"path: {text!r} is inside {SESSIONS_DIR}/, the sessions' own "
                         "folders; open your input from elsewhere in the working folder")
    if not resolved.exists():
        raise SequenceError(f"{text}: no such file or folder in the app's working folder")
    return resolved


def safe_name(name: str) -> str:
    """The name an upload is stored under: its own file name (without the folder Gradio
    kept it in) by :func:`mrc.frames.safe_name`, ``"upload"`` when nothing is left."""
    return frame_safe_name(Path(name).name, default="upload")


def discard_uploads(root: str | os.PathLike, paths: Sequence[str | os.PathLike]) -> int:
    """Delete Gradio's temporary copies of uploads; returns how many files went.

    Only files inside ``<root>/mrc-sessions/.gradio/`` are touched; the folder Gradio made
    for a file goes too once empty.
    """
    gradio = (Path(root).resolve() / SESSIONS_DIR / GRADIO_DIR).resolve()
    n = 0
    for p in paths:
        path = Path(p).resolve()
        if gradio not in path.parents:
            continue
        if path.is_file():
            path.unlink()
            n += 1
        with contextlib.suppress(OSError):  # not empty, or already gone
            if path.parent != gradio:
                path.parent.rmdir()
    return n


_MULTIPART_SLACK = 1 << 20  # multipart headers around the files of one upload request


class UploadGuard:
    """ASGI middleware: an upload is checked before Gradio stores a byte of it.

    On ``POST .../upload`` (Gradio's upload route) a declared ``Content-Length`` over the
    limit is refused at once (413); the multipart body is read part by part and a file
    name refused by :func:`check_upload_name` (NUL, control
    characters, a path, a type the app does not read) or a body growing over the limit
    stops the upload (400 or 413): the part is never handed to Gradio, and files Gradio
    already stored from earlier parts of the same request are deleted.

    Parameters
    ----------
    app : ASGI application
    max_bytes : int
        Largest upload, all files of one request together.
    upload_dir : path
        Gradio's upload folder (where it stores parts as ``tmp*`` files).
    """

    def __init__(self, app, *, max_bytes: int, upload_dir: str | os.PathLike) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)
        self.upload_dir = Path(upload_dir)

    async def __call__(self, scope, receive, send) -> None:
        if (scope["type"] != "http" or scope.get("method") != "POST"
                or not scope.get("path", "").endswith("/upload")):
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length", b"")
        if declared.isdigit() and int(declared) > self.max_bytes + _MULTIPART_SLACK:
            await _plain_response(send, 413, _too_large(int(declared), self.max_bytes))
            return
        scanner = _PartScanner(headers.get(b"content-type", b""), self.max_bytes)
        started = time.time()

        async def guarded_receive():
            message = await receive()
            if message["type"] == "http.request" and scanner.refusal is None:
                scanner.feed(message.get("body", b""))
            return {"type": "http.disconnect"} if scanner.refusal else message

        async def guarded_send(message) -> None:
            if scanner.refusal is None:
                await send(message)

        try:
            await self.app(scope, guarded_receive, guarded_send)
        except Exception:
            if scanner.refusal is None:
                raise
        if scanner.refusal is not None:
            n = _delete_stored_parts(self.upload_dir, scanner.part_sizes, started)
            log.warning("upload refused (%s); %d stored part(s) deleted", scanner.refusal[1], n)
            await _plain_response(send, *scanner.refusal)


def _too_large(n_bytes: int, max_bytes: int) -> str:
    try:
        check_upload_size(n_bytes, max_bytes)
    except InputError as exc:
        return str(exc)
    return "upload: too large"


class _PartScanner:
    """Reads the part headers of a multipart body as it streams; sets ``refusal``."""

    def __init__(self, content_type: bytes, max_bytes: int) -> None:
        from python_multipart.multipart import MultipartParser, parse_options_header

        self.refusal: tuple[int, str] | None = None
        self.part_sizes: list[int] = []
        self.max_bytes = max_bytes
        self._total = 0
        self._field = self._value = b""
        self._disposition = b""
        self._parse_options = parse_options_header
        _, params = parse_options_header(content_type)
        boundary = params.get(b"boundary")
        self._parser = None if not boundary else MultipartParser(boundary, {
            "on_part_begin": self._on_part_begin,
            "on_part_data": self._on_part_data,
            "on_header_field": self._on_header_field,
            "on_header_value": self._on_header_value,
            "on_header_end": self._on_header_end,
            "on_headers_finished": self._on_headers_finished,
        })

    def feed(self, body: bytes) -> None:
        self._total += len(body)
        if self._total > self.max_bytes + _MULTIPART_SLACK:
            self.refusal = (413, _too_large(self._total, self.max_bytes))
            return  # this chunk is not parsed: the sizes are those handed on
        if self._parser is None or not body:
            return
        forwarded = list(self.part_sizes)  # what Gradio has been given of each part
        try:
            self._parser.write(body)
        except InputError as exc:
            self.refusal = (400, str(exc))
            self.part_sizes = forwarded  # this chunk is not handed on
        except Exception:  # a malformed body: Gradio answers it (400)
            self._parser = None

    def _on_part_begin(self) -> None:
        self._disposition = b""
        self.part_sizes.append(0)

    def _on_part_data(self, data: bytes, start: int, end: int) -> None:
        self.part_sizes[-1] += end - start

    def _on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._field += data[start:end]

    def _on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._value += data[start:end]

    def _on_header_end(self) -> None:
        if self._field.lower() == b"content-disposition":
            self._disposition = self._value
        self._field = self._value = b""

    def _on_headers_finished(self) -> None:
        _, options = self._parse_options(self._disposition)
        if b"filename" in options:
            raw = options[b"filename"]
            try:
                name = raw.decode("utf-8")
            except UnicodeDecodeError:
                name = raw.decode("latin-1")
            check_upload_name(name, suffixes=UPLOAD_SUFFIXES)


def _delete_stored_parts(upload_dir: Path, sizes: Sequence[int], since: float) -> int:
    """Gradio's ``tmp*`` files of this request: made since ``since``, of a part's size."""
    wanted = {n for n in sizes if n > 0}  # a part refused at its name never reached Gradio
    n = 0
    for entry in os.scandir(upload_dir) if upload_dir.is_dir() else ():
        try:
            st = entry.stat()
        except OSError:
            continue
        if (entry.is_file() and entry.name.startswith("tmp") and st.st_mtime >= since - 1
                and st.st_size in wanted):
            Path(entry.path).unlink(missing_ok=True)
            n += 1
    return n


async def _plain_response(send, status: int, text: str) -> None:
    body = text.encode("utf-8")
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"text/plain; charset=utf-8"),
                            (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})
