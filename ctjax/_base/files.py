"""Files in and out: bounded reads of regular files, checked ``.npy`` headers, atomic writes.

Reading (:func:`read_regular`, :func:`npz_arrays`, :func:`npy_array`)
    Only a regular file is read (never a device, FIFO or socket: checked with ``os.stat`` before it
    is opened, opened with ``O_NONBLOCK`` so that a FIFO swapped in meanwhile cannot block, and
    checked again with ``os.fstat`` after), and never more than a given number of bytes: a file
    shorter than that is an error, a longer one is read only up to it. An ``.npz`` member is read
    only after its ``.npy`` header was checked (its shape times its item size fits the member and
    the cap). The cap on what one file may declare is :data:`DEFAULT_MAX_FILE_BYTES` (4 GiB), or
    the environment variable :data:`MAX_FILE_BYTES_ENV` (``CTJAX_MAX_FILE_BYTES``), read by
    :func:`max_file_bytes`. Problems are a :class:`FileRuleError` saying what was refused.
Writing (:func:`write_atomic`)
    A file is written to a temporary sibling and renamed over its path (``os.replace``), so that a
    reader never sees it half-written. ``tempfile.mkstemp`` creates its file with mode 0600; the
    file written here gets ``0666 & ~umask`` instead, like any file made by ``open``.
"""

from __future__ import annotations

import os
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

from .errors import InputError

__all__ = ["DEFAULT_MAX_FILE_BYTES", "MAX_FILE_BYTES_ENV", "FileRuleError", "file_mode", "max_file_bytes",
           "npy_array", "npz_arrays", "parse_size", "read_regular", "regular_size", "write_atomic"]

#: The default cap on the bytes one file may declare (its own size, the files it names, the arrays
#: its headers declare): 4 GiB.
DEFAULT_MAX_FILE_BYTES = 4 << 30
#: The environment variable that sets the cap (bytes, or a size such as ``8G``).
MAX_FILE_BYTES_ENV = "CTJAX_MAX_FILE_BYTES"
_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


class FileRuleError(InputError):
    """A file was refused: not a regular file, shorter than declared, over the cap, a bad header.
    The message is the problem alone; the reader that called names the file."""


def parse_size(text: str) -> int:
    """Bytes from ``"4294967296"``, ``"4G"``, ``"512M"``, ``"4GiB"`` or ``"4GB"`` (K, M, G, T are
    powers of 1024); a ValueError for anything else, zero or negative included."""
    t = str(text).strip().upper().removesuffix("IB").removesuffix("B")
    unit = t[-1:] if t[-1:] in _UNITS else ""
    number = t[:len(t) - len(unit)].strip()
    try:
        value = float(number) if "." in number else int(number)
    except ValueError:
        raise ValueError(f"expected a size in bytes such as 4294967296, 4G or 512M, got {text!r}") from None
    size = int(value * _UNITS[unit])
    if not size > 0:
        raise ValueError(f"expected a positive size, got {text!r}")
    return size


def max_file_bytes() -> int:
    """The cap: :data:`MAX_FILE_BYTES_ENV` if set, else :data:`DEFAULT_MAX_FILE_BYTES`; a
    :class:`FileRuleError` naming the variable if it is set to something else than a size."""
    text = os.environ.get(MAX_FILE_BYTES_ENV)
    if text is None or not text.strip():
        return DEFAULT_MAX_FILE_BYTES
    try:
        return parse_size(text)
    except ValueError as e:
        raise FileRuleError(f"{MAX_FILE_BYTES_ENV}: {e}") from None


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def regular_size(path: str | os.PathLike) -> int:
    """The size of ``path`` (symlinks followed) if it is a regular file; else a :class:`FileRuleError`
    saying what it is (FileNotFoundError if there is nothing there)."""
    return _regular_stat(path).st_size


def _regular_stat(path: str | os.PathLike) -> os.stat_result:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise
    except ValueError:  # an embedded NUL byte
        raise FileRuleError("a path with a NUL byte") from None
    if not stat.S_ISREG(st.st_mode):
        raise FileRuleError(f"is {_kind(st.st_mode)}; ctjax reads only regular files")
    return st


def read_regular(path: str | os.PathLike, length: int | None = None, *, limit: int | None = None) -> bytes:
    """The first ``length`` bytes of the regular file ``path`` (all of it if ``length`` is None),
    never more.

    Refused with a :class:`FileRuleError`: anything but a regular file (checked before opening, the
    open never blocks, and checked again on the open file), a file shorter than ``length``, and
    more than ``limit`` bytes. FileNotFoundError and other OSErrors pass through.
    """
    before = _regular_stat(path)
    size = before.st_size
    want = size if length is None else length
    if limit is not None and want > limit:
        raise FileRuleError(f"{want} bytes, over the cap of {limit} bytes")
    if size < want:
        raise FileRuleError(f"is {size} bytes, shorter than the {want} declared (truncated?)")
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FileRuleError(f"is {_kind(st.st_mode)}; ctjax reads only regular files")
        if (st.st_dev, st.st_ino) != (before.st_dev, before.st_ino):
            raise FileRuleError("was replaced while it was being opened; read it again")
        chunks, got = [], 0
        while got < want:  # one read for a file under 1 GiB: its bytes are never copied
            chunk = os.read(fd, min(want - got, 1 << 30))
            if not chunk:
                raise FileRuleError(f"ended after {got} bytes, shorter than the {want} declared (truncated?)")
            chunks.append(chunk)
            got += len(chunk)
        return chunks[0] if len(chunks) == 1 else b"".join(chunks)  # b"" for none
    finally:
        os.close(fd)


def npz_arrays(data: bytes, *, limit: int, spent: int = 0) -> dict[str, Any]:
    """The arrays of the ``.npz`` archive ``data`` (read with :func:`read_regular`), each member
    read only after its ``.npy`` header was checked: a plain array type (no objects,
    ``allow_pickle`` stays off), and shape times item size no more than the member holds and, all
    members together, no more than ``limit`` (of which ``spent`` is already taken, e.g. by the
    archive's own size). A :class:`FileRuleError` otherwise; malformed
    archives raise what :mod:`zipfile` and :mod:`numpy` raise (ValueError, OSError, zipfile.BadZipFile...)."""
    import io
    import zipfile

    from numpy.lib import format as npy

    if not data.startswith(b"PK"):
        if data.startswith(npy.MAGIC_PREFIX):
            raise FileRuleError("holds a single .npy array, not an .npz archive")
        raise FileRuleError("not an .npz archive (no zip header)")
    arrays, declared = {}, spent
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        for info in archive.infolist():
            with archive.open(info) as f:
                nbytes = _npy_header(f, f"member {info.filename!r}", info.file_size)
            declared += nbytes
            if declared > limit:
                raise FileRuleError(f"its arrays take the bytes it declares to {declared} or more, over the cap "
                                    f"of {limit} bytes")
            with archive.open(info) as f:
                arrays[info.filename.removesuffix(".npy")] = npy.read_array(f, allow_pickle=False)
    return arrays


def _npy_header(f: BinaryIO, what: str, holds: int) -> int:
    """The bytes the ``.npy`` header at ``f`` declares (shape times item size), checked: format
    1.0 or 2.0, no Python objects, and no more than the ``holds`` bytes of the file or member."""
    import math

    from numpy.lib import format as npy

    version = npy.read_magic(f)
    if version not in ((1, 0), (2, 0)):
        raise FileRuleError(f"{what} is .npy format {version}; ctjax reads 1.0 and 2.0")
    read_header = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
    shape, _, dtype = read_header(f)
    if dtype.hasobject:
        raise FileRuleError(f"{what} holds Python objects; ctjax does not unpickle")
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes > holds - f.tell():
        raise FileRuleError(f"{what} declares {shape} {dtype} ({nbytes} bytes) but holds {max(holds - f.tell(), 0)}")
    return nbytes


def npy_array(path: str | os.PathLike, *, limit: int) -> Any:
    """The array of the ``.npy`` file ``path`` (a regular file of at most ``limit`` bytes), read
    only after its header was checked as an ``.npz`` member's is (:func:`npz_arrays`)."""
    import io

    from numpy.lib import format as npy

    data = read_regular(path, limit=limit)
    _npy_header(io.BytesIO(data), "the array", len(data))
    return npy.read_array(io.BytesIO(data), allow_pickle=False)


def file_mode() -> int:
    """The mode ``open`` gives a new file under the current umask: ``0666 & ~umask``."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_atomic(path: str | os.PathLike, data: bytes | Callable[[BinaryIO], object]) -> Path:
    """Write ``data`` (bytes, or a function that writes into a binary file) to ``path`` atomically.

    The temporary sibling is removed if anything fails; ``path`` is then left as it was. Raises the
    ``OSError`` of a failed write (a missing folder, no permission, a full disk).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), file_mode())
            if callable(data):
                data(f)
            else:
                f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
