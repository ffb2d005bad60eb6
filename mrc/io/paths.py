"""Checks on the paths a run reads and writes, made before any work starts.

Inputs: a path that is not a regular file or folder (a FIFO, a device, a socket) or that
lies under ``/proc`` or ``/sys`` is refused before it is opened, so a read never blocks
on a pipe or runs forever on ``/dev/zero``.

Outputs: :func:`check_output_file` and :func:`check_output_folder` refuse, in one line
naming the path, the problem and a remedy, an output that is an existing folder (or, for a
folder output, an existing file), whose parent is missing or is a file, that cannot be
written (read-only folder or file system, permission), that is not a regular file (a FIFO,
``/dev/null``), that lies under ``/proc``, ``/sys`` or ``/dev``, or that *is* one of the
inputs (same resolved path, or the same inode and device: a hard link or a symbolic link
to the input), or a frame-like file inside an input folder (it would become a frame of
the next run). :func:`write_error` turns an :class:`OSError` raised while writing (disk
full, read-only) into one :class:`OutputError`. :func:`atomic_write` writes a file through a
temporary sibling, and :func:`write_csv_atomic` a CSV table through it (every CSV the
package writes).

Library errors name the parameter (``out``, ``csv``...), never a command-line flag.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import os
import re
import stat
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path

from mrc.errors import MRCError, OutputError, SequenceError

_TMP_REST = re.compile(r"(\d+)\.[^.]+\.tmp")  # what follows ".<name>." in a temporary


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists (another user's process counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: someone else's process
        return True
    return True


def temporary_prefix(dest: str | os.PathLike) -> str:
    """``.<name>.<pid>.``: how a temporary sibling of `dest` is named (then a random part and
    ``.tmp``), so that a later run can tell whose it is (:func:`remove_stale_temporaries`)."""
    return f".{Path(dest).name[:64]}.{os.getpid()}."


def remove_stale_temporaries(dest: str | os.PathLike) -> int:
    """Remove the temporaries of `dest` that a killed run left (their process gone).

    Only ``.<name>.<pid>.<random>.tmp`` siblings (:func:`temporary_prefix`) whose pid is
    not this process and not alive are removed; an unreadable folder removes nothing.
    Returns how many were removed.
    """
    dest = Path(dest)
    prefix = f".{dest.name[:64]}."
    removed = 0
    try:
        names = [p for p in dest.parent.iterdir() if p.name.startswith(prefix)]
    except OSError:
        return 0
    for path in names:
        match = _TMP_REST.fullmatch(path.name[len(prefix):])
        if match is None:
            continue
        pid = int(match.group(1))
        if pid == os.getpid() or pid_alive(pid):
            continue
        with contextlib.suppress(OSError):
            if path.is_file() and not path.is_symlink():
                path.unlink()
                removed += 1
    return removed

__all__ = [
    "DICOMWEB_SCHEME",
    "OutputError",
    "atomic_write",
    "check_input_path",
    "check_output_file",
    "check_output_files",
    "check_output_folder",
    "display_text",
    "is_dicomweb",
    "is_valid_utf8",
    "os_error_message",
    "pid_alive",
    "remove_stale_temporaries",
    "same_file",
    "temporary_prefix",
    "write_csv_atomic",
    "write_error",
]

# Pseudo file systems: reading them never ends or gives no file, writing them is harmful.
_SYSTEM_ROOTS = ("/proc", "/sys")
_DEVICE_ROOT = "/dev"
_DEVICE_ALLOWED = ("/dev/shm",)  # a plain tmpfs
# Files a folder input would read as frames (images, DICOM): never written into one.
_FRAME_SUFFIXES = frozenset(
    {".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".gif", ".dcm", ".dicom", ".dic", ".ima"}
)


#: The prefix of a DICOMweb series address (case-insensitive, leading blanks ignored).
DICOMWEB_SCHEME = "dicomweb:"


def is_dicomweb(spec: object) -> bool:
    """Whether `spec` is a DICOMweb series address (a string starting ``dicomweb:``).

    The one test of an address; its public name is :func:`mrc.sources.is_dicomweb` (it is
    defined here, the lowest layer that asks, so that :mod:`mrc.io` can refuse an address
    without importing the layer above). A :class:`~pathlib.Path` is always a local path:
    it cannot hold a URL intact.

    Examples
    --------
    >>> is_dicomweb(" DICOMweb:http://127.0.0.1:8042/dicom-web/studies/1/series/2")
    True
    >>> is_dicomweb("cine.dcm"), is_dicomweb(Path("dicomweb:x"))
    (False, False)
    """
    return isinstance(spec, str) and spec.strip().lower().startswith(DICOMWEB_SCHEME)


def display_text(text: str) -> str:
    """`text` printable as UTF-8: undecodable bytes of a file name become U+FFFD.

    Python keeps the bytes of a file name that is not valid UTF-8 as lone surrogates
    (``os.fsdecode``); they cannot be printed to a UTF-8 stream nor sent to Rerun.

    Examples
    --------
    >>> display_text(os.fsdecode(b"run\\xff"))
    'run\\ufffd'
    """
    return str(text).encode("utf-8", "surrogateescape").decode("utf-8", "replace")


def is_valid_utf8(path: str | os.PathLike[str]) -> bool:
    """True when the path's name can be encoded as UTF-8 (no undecodable bytes)."""
    try:
        os.fspath(path).encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _kind_of_mode(mode: int) -> str | None:
    """What a non-regular, non-folder file is, or None for a regular file or a folder."""
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return None
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _under(resolved: str, root: str) -> bool:
    return resolved == root or resolved.startswith(root.rstrip("/") + "/")


def _system_root(resolved: str, *, devices: bool) -> str | None:
    for root in _SYSTEM_ROOTS:
        if _under(resolved, root):
            return root
    if devices and _under(resolved, _DEVICE_ROOT):
        if not any(_under(resolved, ok) for ok in _DEVICE_ALLOWED):
            return _DEVICE_ROOT
    return None


def _describe_os_error(exc: OSError) -> str:
    """A short reason for an OSError, without its (possibly long) file names."""
    reasons = {
        errno.ENOSPC: "disk full (no space left on device)",
        errno.EDQUOT: "disk quota exceeded",
        errno.EROFS: "read-only file system",
        errno.EACCES: "permission denied",
        errno.EPERM: "operation not permitted",
        errno.ENOENT: "no such file or folder",
        errno.ENOTDIR: "a parent is not a folder",
        errno.EISDIR: "is a folder",
        errno.ENAMETOOLONG: "file name too long",
        errno.EFBIG: "file too large for the file system",
        errno.EIO: "input/output error",
    }
    if exc.errno in reasons:
        return reasons[exc.errno]
    return exc.strerror or type(exc).__name__


def os_error_message(exc: OSError) -> str:
    """One line for an :class:`OSError` from anywhere: the file, the reason, a remedy."""
    where = exc.filename if exc.filename is not None else "a file"
    where = display_text(os.fsdecode(where) if isinstance(where, bytes) else str(where))
    reason = _describe_os_error(exc)
    if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        remedy = "free some space or write elsewhere"
    elif exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        remedy = "check the permissions, or use another folder"
    else:
        remedy = "check the path and the disk"
    return f"{where}: {reason}; {remedy}"


def write_error(path: str | os.PathLike[str], exc: OSError, *, name: str = "path") -> OutputError:
    """One-line :class:`OutputError` for an OSError raised while writing `path`.

    Parameters
    ----------
    path : path-like
        The destination.
    exc : OSError
        What the write raised.
    name : str
        The parameter that named the destination (``out``, ``csv``...).

    Returns
    -------
    OutputError
        To raise ``from exc``. The message says the previous file (if any) is unchanged,
        which holds for writes through :func:`atomic_write`.
    """
    reason = _describe_os_error(exc)
    if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        remedy = "free some space or write elsewhere"
    elif exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        remedy = f"choose a writable folder for {name}"
    else:
        remedy = f"check {name}"
    return OutputError(
        f"{display_text(os.fspath(path))}: cannot write ({reason}); nothing was written and "
        f"any previous file is unchanged; {remedy}"
    )


def check_input_path(path: str | os.PathLike[str], *, name: str = "path") -> Path:
    """Refuse an input that is not a regular file or a folder, before it is opened.

    Parameters
    ----------
    path : path-like
    name : str
        The parameter that named the input (for the message).

    Returns
    -------
    Path
        `path`, unchanged, when it exists and is a regular file or a folder.

    Raises
    ------
    SequenceError
        Missing; a FIFO, device or socket (reading it could block or never end); under
        ``/proc`` or ``/sys``.

    Examples
    --------
    >>> check_input_path("/dev/zero")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    mrc.errors.SequenceError: /dev/zero: a character device, not a regular file; ...
    """
    p = Path(path)
    shown = display_text(os.fspath(p))
    try:
        st = p.stat()  # stat never opens: safe on a FIFO
    except FileNotFoundError:
        raise SequenceError(f"{shown}: no such file or folder; check the path") from None
    except OSError as exc:
        raise SequenceError(
            f"{shown}: cannot access {name} ({_describe_os_error(exc)}); check the path"
        ) from exc
    kind = _kind_of_mode(st.st_mode)
    if kind is not None:
        raise SequenceError(
            f"{shown}: {kind}, not a regular file; pass a file or folder on disk"
        )
    root = _system_root(os.path.realpath(p), devices=False)
    if root is not None:
        raise SequenceError(
            f"{shown}: under {root}, a system folder, not a sequence; pass a file or folder "
            "on disk"
        )
    return p


def same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """True when `a` and `b` are one file: same resolved path, or same inode and device."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        sa, sb = os.stat(a), os.stat(b)
    except OSError:
        return False
    return (sa.st_ino, sa.st_dev) == (sb.st_ino, sb.st_dev)


def _check_not_an_input(p: Path, inputs: Iterable[str | os.PathLike[str]], name: str) -> None:
    shown = display_text(os.fspath(p))
    resolved = os.path.realpath(p)
    for inp in inputs:
        if inp is None:
            continue
        if same_file(p, inp):
            raise OutputError(
                f"{shown}: {name} is the input {display_text(os.fspath(inp))}; writing it "
                f"would destroy the input; choose another file name for {name}"
            )
        inp_resolved = os.path.realpath(inp)
        if (
            os.path.isdir(inp_resolved)
            and _under(resolved, inp_resolved)
            and p.suffix.lower() in _FRAME_SUFFIXES
        ):
            raise OutputError(
                f"{shown}: {name} lies inside the input folder {display_text(os.fspath(inp))} "
                f"and would be read as one of its frames next time; write {name} outside it"
            )


def _refuse_system_output(p: Path, name: str, shown: str) -> None:
    """Refuse an output `p` under ``/proc``, ``/sys`` or ``/dev`` (``/dev/shm`` allowed)."""
    root = _system_root(os.path.realpath(p), devices=True)
    if root is not None:
        raise OutputError(
            f"{shown}: {name} is under {root}, a system folder; write {name} to a folder on disk"
        )


def _probe_writable(folder: Path, name: str, shown: str) -> None:
    """Create and remove a temporary file in `folder` (what the write will need)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".mrc-write-check.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise OutputError(
            f"{shown}: cannot write in {display_text(os.fspath(folder))} "
            f"({_describe_os_error(exc)}); choose a writable folder for {name}"
        ) from exc
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def _existing_ancestor(p: Path) -> Path:
    cur = p.parent if str(p.parent) else Path(".")
    while not os.path.lexists(cur) and cur != cur.parent:
        cur = cur.parent
    return cur


def check_output_file(
    path: str | os.PathLike[str],
    *,
    inputs: Iterable[str | os.PathLike[str] | None] = (),
    name: str = "out",
    create_parents: bool = False,
    require_utf8: bool = False,
) -> Path:
    """Check, before any work, that a file can be written at `path` without harm.

    Parameters
    ----------
    path : path-like
        The file to be written (through a temporary sibling and a rename).
    inputs : iterable of path-like
        Files and folders the run reads: `path` must be none of them (resolved paths and
        inode/device compared) and must not be a frame-like file (image, DICOM) inside an
        input folder.
    name : str
        The parameter that names the output, used in the messages.
    create_parents : bool
        Missing parent folders will be created: the nearest existing ancestor must then be
        a writable folder. By default the parent must exist.
    require_utf8 : bool
        Refuse a name that is not valid UTF-8 (Rerun cannot write to such a path).

    Returns
    -------
    Path
        `path` as a :class:`~pathlib.Path`.

    Raises
    ------
    OutputError
        One line naming the path, the problem and the remedy.

    Examples
    --------
    >>> import tempfile
    >>> folder = tempfile.mkdtemp()
    >>> check_output_file(folder, name="out")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    mrc.io.paths.OutputError: ...: out is an existing folder; give a file name ...
    """
    p = Path(path)
    shown = display_text(os.fspath(p))
    if not os.fspath(p).strip():
        raise OutputError(f"{name}: empty file name; give a file name for {name}")
    if require_utf8 and not is_valid_utf8(p):
        raise OutputError(
            f"{shown}: {name} is not valid UTF-8 and cannot be written by Rerun; choose a "
            f"UTF-8 file name for {name}"
        )
    _refuse_system_output(p, name, shown)
    if os.path.lexists(p) or p.exists():
        try:
            st = p.stat()
        except OSError as exc:
            raise OutputError(
                f"{shown}: cannot access {name} ({_describe_os_error(exc)}); check {name}"
            ) from exc
        if stat.S_ISDIR(st.st_mode):
            raise OutputError(
                f"{shown}: {name} is an existing folder; give a file name (e.g. "
                f"{display_text(os.fspath(p / 'result'))}) for {name}"
            )
        kind = _kind_of_mode(st.st_mode)
        if kind is not None:
            raise OutputError(
                f"{shown}: {name} is {kind}, not a regular file; give a file name on disk "
                f"for {name}"
            )
    _check_not_an_input(p, inputs, name)
    parent = p.parent if str(p.parent) else Path(".")
    if os.path.lexists(parent) and not parent.is_dir():
        raise OutputError(
            f"{shown}: the parent {display_text(os.fspath(parent))} is not a folder; "
            f"choose a file in an existing folder for {name}"
        )
    if not parent.is_dir():
        if not create_parents:
            raise OutputError(
                f"{shown}: the folder {display_text(os.fspath(parent))} does not exist; "
                f"create it first or choose an existing folder for {name}"
            )
        parent = _existing_ancestor(p)
        if not parent.is_dir():
            raise OutputError(
                f"{shown}: {display_text(os.fspath(parent))} is not a folder; choose a file "
                f"in a folder for {name}"
            )
    _probe_writable(parent, name, shown)
    return p


def check_output_folder(
    path: str | os.PathLike[str],
    *,
    inputs: Iterable[str | os.PathLike[str] | None] = (),
    name: str = "out",
) -> Path:
    """Check, before any work, that a folder of results can be written at `path`.

    The folder may exist (it must then be a writable folder) or not (its parent must then
    be an existing, writable folder; the writer creates it).

    Parameters
    ----------
    path : path-like
    inputs : iterable of path-like
        Files and folders the run reads: `path` must be none of them.
    name : str
        The parameter that names the folder, used in the messages.

    Returns
    -------
    Path

    Raises
    ------
    OutputError
        `path` is a file, a system path, an input, or cannot be written; its parent is
        missing or a file.
    """
    p = Path(path)
    shown = display_text(os.fspath(p))
    if not os.fspath(p).strip():
        raise OutputError(f"{name}: empty folder name; give a folder for {name}")
    _refuse_system_output(p, name, shown)
    for inp in inputs:
        if inp is not None and same_file(p, inp):
            raise OutputError(
                f"{shown}: {name} is the input {display_text(os.fspath(inp))}; choose another "
                f"folder for {name}"
            )
    if os.path.lexists(p) or p.exists():
        if not p.is_dir():
            raise OutputError(
                f"{shown}: {name} exists and is not a folder; give a new or existing folder "
                f"for {name}"
            )
        _probe_writable(p, name, shown)
        return p
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        what = "is not a folder" if os.path.lexists(parent) else "does not exist"
        raise OutputError(
            f"{shown}: the parent {display_text(os.fspath(parent))} {what}; create it first "
            f"or choose another folder for {name}"
        )
    _probe_writable(parent, name, shown)
    return p


def check_output_files(
    outputs: Mapping[str, str | os.PathLike[str] | None],
    *,
    inputs: Iterable[str | os.PathLike[str] | None] = (),
) -> dict[str, Path]:
    """:func:`check_output_file` on each named output given, and no two the same.

    Parameters
    ----------
    outputs : mapping of str to path-like or None
        ``{name: path}``; None entries (output not asked for) are skipped.
    inputs : iterable of path-like
        As in :func:`check_output_file`.

    Returns
    -------
    dict of str to Path
        The outputs given.

    Examples
    --------
    >>> check_output_files({"csv": None, "image": None})
    {}
    """
    inputs = [i for i in inputs if i is not None]
    checked: dict[str, Path] = {}
    for name, value in outputs.items():
        if value is None:
            continue
        p = check_output_file(value, inputs=inputs, name=name)
        for other, q in checked.items():
            if os.path.realpath(p) == os.path.realpath(q):
                raise OutputError(
                    f"{display_text(os.fspath(p))}: {name} and {other} are the same file; "
                    f"give each its own file name"
                )
        checked[name] = p
    return checked


def atomic_write(
    path: str | os.PathLike, write: Callable[[Path], None], *, name: str = "path"
) -> Path:
    """Write a file through a temporary sibling and rename it into place.

    ``write`` receives the temporary path ``.<name>.<pid>.<random>.tmp`` in the
    destination's folder (created with its parents if missing); if it raises, the
    temporary file is removed and the destination is untouched. The temporaries of the
    same destination that a killed run left (their process gone) are removed first
    (:func:`mrc.io.paths.remove_stale_temporaries`).

    Parameters
    ----------
    path : path-like
        The destination.
    write : callable
        Writes the whole file at the path it is given.
    name : str
        The parameter that named the destination, used in error messages.

    Returns
    -------
    Path
        The destination.

    Raises
    ------
    mrc.io.OutputError
        An :class:`OSError` while writing (disk full, read-only folder or file system,
        permission, the destination is a folder), as one line naming the file; it is also
        an ``OSError``. The previous file, if any, is unchanged.
    """
    dest = Path(path)
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(dest)
        fd, tmp_name = tempfile.mkstemp(
            prefix=temporary_prefix(dest), suffix=".tmp", dir=dest.parent
        )
    except OSError as exc:
        raise write_error(dest, exc, name=name) from exc
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.replace(tmp, dest)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, MRCError):
            raise
        raise write_error(dest, exc, name=name) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return dest


def write_csv_atomic(
    path: str | os.PathLike,
    fieldnames: Sequence[str],
    rows: Iterable[Mapping[str, object] | Sequence[object]],
    *,
    lineterminator: str = "\r\n",
    name: str = "path",
) -> Path:
    r"""Write a header and ``rows`` as a UTF-8 CSV file, atomically.

    The file goes through :func:`atomic_write`: if a row cannot be written, or ``rows``
    raises, the destination is untouched. Values are written as :mod:`csv` writes them
    (``str`` of each; ``None`` as an empty field; a field with a comma, quote or line
    break quoted).

    Parameters
    ----------
    path : path-like
        The destination.
    fieldnames : sequence of str
        The header, and the order of the fields.
    rows : iterable of mapping or sequence
        One item a row: a mapping from field name to value (a field it lacks is empty, a
        key not in ``fieldnames`` is a :class:`ValueError`), or a sequence of values in
        the order of ``fieldnames``.
    lineterminator : str
        The end of each row (a line break inside a field is kept as it is): ``"\r\n"``
        (the :mod:`csv` module's and RFC 4180's) or ``"\n"``. Each caller keeps the one
        its files have always had.
    name : str
        As in :func:`atomic_write` (the parameter or flag that named ``path``).

    Returns
    -------
    Path
        ``path``, written.

    Raises
    ------
    mrc.io.OutputError
        As :func:`atomic_write`; the previous file, if any, is unchanged.

    Examples
    --------
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> out = write_csv_atomic(folder / "t.csv", ["a", "b"], [{"a": 1}, [2, "x,y"]],
    ...                        lineterminator="\n")
    >>> out.read_bytes()
    b'a,b\n1,\n2,"x,y"\n'
    """

    def write(tmp: Path) -> None:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            plain = csv.writer(fh, lineterminator=lineterminator)
            named = csv.DictWriter(fh, fieldnames=fieldnames, lineterminator=lineterminator)
            plain.writerow(fieldnames)
            for row in rows:
                (named.writerow if isinstance(row, Mapping) else plain.writerow)(row)

    return atomic_write(path, write, name=name)
