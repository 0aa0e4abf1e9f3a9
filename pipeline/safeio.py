"""Bounded reads and safe writes of the small files kerb owns (exports, keys, state, configs).

Standard library only: the car imports it (through :mod:`pipeline.carfile`).

Reading: only regular files are read (a FIFO, a device or a folder is refused *before* any
byte is read: the file is opened non-blocking so a FIFO with no writer cannot hang the
reader), and never more than a cap fixed by the caller.

Writing: the target is checked first (no symlink, no device/FIFO/folder, not a file kerb
must protect such as the database, not a file kerb did not write), then the bytes go to a
``mkstemp`` file in the target folder (an unpredictable name created with ``O_EXCL``, so a
planted symlink is never followed) and are renamed over the target.
"""

from __future__ import annotations

import hashlib
import os
import stat
import tempfile
from pathlib import Path

try:  # inside kerb the CLI turns this into one error line; on the car it is a plain Exception
    from pipeline.errors import InputFileError
    from pipeline.errors import KerbError as _Base
except ImportError:  # pragma: no cover
    _Base = Exception

    class InputFileError(Exception):  # the car's stand-in: same message, "<path>: <what>"
        def __init__(self, path, what: str):
            super().__init__(f"{path}: {what}")
            self.path = str(path)

#: Longest file name written (most file systems' NAME_MAX).
NAME_MAX = 255


class UnsafePathError(_Base):
    """A path kerb refuses to read or write (not a regular file, protected, too long...)."""


def check_id(value, what: str = "id", max_len: int = 128) -> str:
    """An identifier checked at the door: a non-empty string, at most ``max_len`` characters,
    no control characters (so it cannot split a line, a header or a log record).

    Raises
    ------
    UnsafePathError
        Naming ``what`` and the problem.
    """
    if not isinstance(value, str) or not value.strip():
        raise UnsafePathError(f"{what} must be a non-empty string")
    if len(value) > max_len:
        raise UnsafePathError(f"{what} is {len(value)} characters long (at most {max_len})")
    bad = next((c for c in value if ord(c) < 32 or 127 <= ord(c) < 160), None)
    if bad is not None:
        raise UnsafePathError(f"{what} {value[:40]!r} holds a control character ({ord(bad):#04x})")
    return value


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symlink")):
        if test(mode):
            return name
    return "not a regular file"


def open_regular(path, what: str = "file"):
    """Open ``path`` for binary reading if (and only if) it is a regular file.

    Returns
    -------
    (file object, os.stat_result)

    Raises
    ------
    UnsafePathError
        Missing, unreadable, or not a regular file (FIFO, device, folder, socket).
    """
    p = os.fspath(path)
    if not p:
        raise UnsafePathError(f"{what}: empty path")
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise UnsafePathError(f"{p}: {what} not found") from None
    except OSError as e:
        raise UnsafePathError(f"{p}: cannot open {what}: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise UnsafePathError(f"{p}: {what} is {_kind(st.st_mode)}, not a regular file (refused)")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb"), st
    except BaseException:
        os.close(fd)
        raise


def open_input(path, what: str = "input file"):
    """``(binary file, os.stat_result)`` of a regular file; anything else (missing, a FIFO, a
    device, a folder) is refused before a byte is read, as one :class:`InputFileError`."""
    try:
        return open_regular(path, what)
    except UnsafePathError as e:
        raise InputFileError(path, str(e).split(": ", 1)[-1]) from None


#: Read size for hashing (large enough to be fast, small enough to keep memory flat).
_BLOCK = 1 << 20


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 hex digest of a file's bytes, read in blocks (memory stays flat).

    The identity of every input file: the network's OSM extract, the inbox files, the density
    files (see :mod:`pipeline.ingest.files`).

    Parameters
    ----------
    path : path
        The file.

    Returns
    -------
    str
        64 hex digits.

    Raises
    ------
    InputFileError
        When the file does not exist or cannot be read.
    """
    h = hashlib.sha256()
    f, _ = open_input(path)  # regular files only: a FIFO would block here forever, a device never end
    try:
        with f:
            while block := f.read(_BLOCK):
                h.update(block)
    except OSError as e:
        raise InputFileError(path, f"cannot read: {e.strerror or e}") from None
    return h.hexdigest()


def read_small(path, cap: int, what: str = "file") -> bytes:
    """All bytes of a regular file of at most ``cap`` bytes (refused unread when larger)."""
    f, st = open_regular(path, what)
    with f:
        if st.st_size > cap:
            raise UnsafePathError(f"{os.fspath(path)}: {what} is {st.st_size} bytes (at most {cap} accepted)")
        data = f.read(cap + 1)
    if len(data) > cap:  # grew while we read it
        raise UnsafePathError(f"{os.fspath(path)}: {what} is over {cap} bytes (at most {cap} accepted)")
    return data


def _same(a: Path, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_target(out, protect=(), owned_magic: bytes | None = None) -> Path:
    """Refuse a write target that is not kerb's to replace.

    Parameters
    ----------
    out : path
        The file to be written.
    protect : iterable of path
        Files that must never be replaced (the database and its WAL).
    owned_magic : bytes, optional
        When the target exists it must start with these bytes (a file kerb wrote), else it is
        refused: kerb does not overwrite files it does not own.

    Returns
    -------
    Path
        ``out`` as an absolute path (its folder resolved, the name kept: never a symlink's target).
    """
    s = os.fspath(out)
    if not s or not s.strip():
        raise UnsafePathError("output path is empty")
    if "\x00" in s:
        raise UnsafePathError("output path holds a NUL byte")
    p = Path(s)
    if s.endswith(os.sep) or p.name in ("", ".", ".."):
        raise UnsafePathError(f"{s}: output path names a folder, not a file")
    if len(p.name.encode("utf-8", "surrogateescape")) > NAME_MAX - 16:  # room for mkstemp's affixes
        raise UnsafePathError(f"{s[:60]}...: file name is {len(p.name)} characters (at most {NAME_MAX - 16})")
    parent = p.parent.resolve()
    if str(parent).startswith(("/proc", "/sys", "/dev")) and not str(parent).startswith("/dev/shm"):
        raise UnsafePathError(f"{s}: refusing to write under {parent} (a system folder)")
    out = parent / p.name
    try:
        st = os.lstat(out)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise UnsafePathError(f"{s}: cannot inspect output path: {e.strerror or e}") from None
    for q in protect:
        if q and (_same(out, q) or out == Path(q).resolve()):
            raise UnsafePathError(f"{s}: is the database {q}; refusing to replace it")
    if st is not None:
        if not stat.S_ISREG(st.st_mode):
            raise UnsafePathError(f"{s}: output path is {_kind(st.st_mode)}; refusing to replace it")
        if owned_magic is not None:
            try:
                with open(out, "rb") as f:
                    head = f.read(len(owned_magic))
            except OSError as e:
                raise UnsafePathError(f"{s}: cannot inspect output path: {e.strerror or e}") from None
            if head != owned_magic:
                raise UnsafePathError(f"{s}: exists and is not a file kerb wrote (refusing to replace it)")
    return out


def write_atomic(out, data: bytes, protect=(), owned_magic: bytes | None = None, mode: int = 0o644) -> Path:
    """Write ``data`` to ``out`` through a ``mkstemp`` file in its folder, then rename.

    Raises
    ------
    UnsafePathError
        The target is refused (:func:`check_target`) or the folder cannot be written.
    """
    target = check_target(out, protect, owned_magic)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UnsafePathError(f"{out}: cannot create folder {target.parent}: {e.strerror or e}") from None
    if not target.parent.is_dir():
        raise UnsafePathError(f"{out}: {target.parent} is not a folder")
    try:
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name[:40]}.", suffix=".tmp")
    except OSError as e:
        raise UnsafePathError(f"{out}: cannot write in {target.parent}: {e.strerror or e}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        check_target(target, protect, owned_magic)  # still ours just before the rename
        os.replace(tmp, target)
    except OSError as e:
        raise UnsafePathError(f"{out}: write failed: {e.strerror or e}") from None
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)
    return target
