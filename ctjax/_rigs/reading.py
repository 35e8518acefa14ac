"""What a rig file may make ctjax read and build: files inside its folder, regular, bounded.

A rig file is often someone else's. Everything a reader opens goes through a :class:`Source` (one
per file given to :func:`~ctjax._rigs.io.load_rig`), which holds three rules:

Inside the file's folder
    A file a rig file names (a glTF buffer or image, an OBJ's material library, a USD sublayer,
    reference, payload or value clip, the files of an OBJ rig folder) must be inside the folder of
    the file given to ctjax (the folder itself, for a rig folder): not an absolute path, not ``..``
    out of it, not a symlink that leaves it. Refused by default; ``allow_external=True`` (the
    command line's ``--allow-external-files``) reads such files too. A URI with a scheme
    (``http:``, ``file:``) is never read for data.
Regular files, read to their declared length
    Only regular files are read (:func:`ctjax._base.files.read_regular`: no device, FIFO or
    socket, never a blocking open), and never further than the length the file declares; a file
    shorter than declared is an error.
A cap on what one file declares
    Every byte a file makes ctjax read (its own size, the files it names) or build from its
    declarations (accessor counts, array headers, shapes times vertices) is counted; past the cap
    (``max_file_bytes``, the command line's ``--max-file-bytes``, the environment variable
    ``CTJAX_MAX_FILE_BYTES``, default 4 GiB) the file is refused before anything is allocated.

The command line sets the policy for its whole run with :func:`reading`; a keyword of
:func:`~ctjax._rigs.io.load_rig` overrides it for one call. Every refusal is a
:class:`~ctjax._rigs.rig.RigError` of one line naming the file and the rule.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import json
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import unquote

from .._base.files import MAX_FILE_BYTES_ENV, FileRuleError, max_file_bytes, read_regular, regular_size
from .common import fail
from .rig import RigError

__all__ = ["CAP_HINT", "EXTERNAL_HINT", "ReadPolicy", "Source", "policy", "reading"]

#: How to opt in to files outside the folder, as every refusal says it.
EXTERNAL_HINT = "--allow-external-files or allow_external=True reads it"
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]+:")  # http:, file:, data: (one letter: a Windows drive)
#: How to raise the cap, as every refusal over it says.
CAP_HINT = f"--max-file-bytes, {MAX_FILE_BYTES_ENV} or max_file_bytes= raise it"


@dataclasses.dataclass(frozen=True)
class ReadPolicy:
    """Whether files outside a rig file's folder may be read, and the cap on one file's bytes."""

    allow_external: bool = False
    max_bytes: int = 4 << 30


_POLICY: contextvars.ContextVar[ReadPolicy | None] = contextvars.ContextVar("ctjax_read_policy", default=None)


@contextlib.contextmanager
def reading(*, allow_external: bool | None = None, max_bytes: int | None = None) -> Iterator[ReadPolicy]:
    """Within the block, :func:`~ctjax._rigs.io.load_rig` follows this policy where its call does
    not say otherwise (a context variable: per thread and per asyncio task). ``None`` keeps the
    enclosing choice (else: no external files, the cap of ``CTJAX_MAX_FILE_BYTES`` or 4 GiB)."""
    token = _POLICY.set(policy(allow_external, max_bytes))
    try:
        yield _POLICY.get()
    finally:
        _POLICY.reset(token)


def policy(allow_external: bool | None = None, max_bytes: int | None = None) -> ReadPolicy:
    """The policy in force: the arguments where given, else the enclosing :func:`reading` block's,
    else the defaults (the cap from ``CTJAX_MAX_FILE_BYTES``: a RigError if it is not a size)."""
    outer = _POLICY.get()
    if allow_external is None:
        allow_external = outer.allow_external if outer is not None else False
    if max_bytes is None:
        if outer is not None:
            max_bytes = outer.max_bytes
        else:
            try:
                max_bytes = max_file_bytes()
            except FileRuleError as e:
                raise RigError(str(e)) from None
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes <= 0:
        raise RigError(f"max_file_bytes: expected a positive number of bytes, got {max_bytes!r}")
    return ReadPolicy(bool(allow_external), max_bytes)


def _show(text: str) -> str:
    """``text`` quoted for a one-line message, shortened if long (a name from a file can be anything)."""
    return repr(text) if len(text) <= 160 else repr(text[:150]) + "..."


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or path.is_relative_to(folder)


class Source:
    """The reading rules for one rig file (or rig folder) ``path``: where it may read (its folder,
    or anywhere with ``allow_external``), and how many bytes it has declared so far (the cap)."""

    def __init__(self, path: str | os.PathLike, rules: ReadPolicy | None = None, *, folder: bool = False):
        self.path = Path(path)
        self.rules = rules if rules is not None else policy()
        self.folder = self.path if folder else self.path.parent
        self.declared = 0
        self._real_folder = Path(os.path.realpath(self.folder))

    def fail(self, problem: str, where: Path | str | None = None) -> RigError:
        return fail(self.path if where is None else where, problem)

    def charge(self, nbytes: int, what: str) -> None:
        """Count ``nbytes`` more that the file declares (``what`` names them); over the cap, a RigError."""
        self.declared += int(nbytes)
        if nbytes < 0 or self.declared > self.rules.max_bytes:
            raise self.fail(f"{what} takes the bytes it declares to {self.declared}, over the cap of "
                            f"{self.rules.max_bytes} bytes for one file ({CAP_HINT})")

    def check_transient(self, nbytes: int, what: str) -> None:
        """Refuse if ``nbytes`` held for a moment (e.g. the tokens of a text file while it is parsed)
        would pass the cap on top of what is declared; not counted afterwards."""
        if self.declared + nbytes > self.rules.max_bytes:
            raise self.fail(f"{what} would take about {self.declared + nbytes} bytes with what it declares, over "
                            f"the cap of {self.rules.max_bytes} bytes for one file ({CAP_HINT})")

    def locate(self, uri: str, what: str, named_by: Path | None = None, *, quoted: bool = True) -> Path:
        """The file a relative reference ``uri`` in ``named_by`` (default: this file) names, checked
        to be inside the folder (unless external files are allowed); ``quoted``: %-escapes decoded
        (glTF URIs). A scheme URI (``http:``, ``file:``) is refused always."""
        name = unquote(uri) if quoted else uri
        base = (named_by or self.path).parent
        if "\0" in name:
            raise self.fail(f"{what} {_show(uri)} holds a NUL byte")
        if _SCHEME.match(uri):
            raise self.fail(f"{what} {_show(uri)} is not a relative file reference; ctjax reads only files "
                            "beside the rig file (and data: URIs)")
        target = base / name
        if not self.rules.allow_external:
            if Path(name).is_absolute():
                raise self.fail(f"{what} {_show(uri)} is an absolute path, outside the folder of {self.path.name}; "
                                f"ctjax reads only files inside it ({EXTERNAL_HINT})")
            real = Path(os.path.realpath(target))
            if not _inside(real, self._real_folder):
                how = "a symlink that leaves" if _inside(Path(os.path.normpath(os.path.abspath(target))),
                                                          Path(os.path.abspath(self.folder))) else "outside"
                raise self.fail(f"{what} {_show(uri)} is {how} the folder of {self.path.name}; ctjax reads only "
                                f"files inside it ({EXTERNAL_HINT})")
        return target

    def check_inside(self, path: Path, what: str) -> Path:
        """``path`` (a file of a rig folder, or one usd-core resolved) checked against the folder rule."""
        if not self.rules.allow_external:
            real = Path(os.path.realpath(path))
            if not _inside(real, self._real_folder):
                how = "is a symlink that leaves" if _inside(Path(os.path.abspath(path)), Path(
                    os.path.abspath(self.folder))) else "is outside"
                raise self.fail(f"{what} {_show(str(path))} {how} the folder {self.folder}; ctjax reads only "
                                f"files inside it ({EXTERNAL_HINT})")
        return path

    def _guard(self, prefix: str, fn, where: Path | None = None):
        try:
            return fn()
        except FileNotFoundError:
            raise self.fail(f"{prefix}no such file", where) from None
        except FileRuleError as e:
            raise self.fail(f"{prefix}{e}", where) from None
        except OSError as e:
            raise self.fail(f"{prefix}cannot read it ({e.strerror or e})", where) from None

    def _prefix(self, path: Path, what: str) -> str:
        return "" if path == self.path else f"{what} {_show(str(path))} "

    def size(self, path: Path, what: str, *, member: bool = False) -> int:
        """The size of ``path``, a regular file (else a RigError saying what it is); ``member``: the
        error names ``path`` itself (a file of a rig folder), else this file and ``what``."""
        prefix, where = ("", path) if member else (self._prefix(path, what), None)
        return self._guard(prefix, lambda: regular_size(path), where)

    def read(self, path: Path, what: str, length: int | None = None, *, member: bool = False) -> bytes:
        """``path``'s bytes (the first ``length``; all without), a regular file, counted against the cap."""
        size = self.size(path, what, member=member)
        want = size if length is None else length
        self.charge(want, what if not member else str(path))
        prefix, where = ("", path) if member else (self._prefix(path, what), None)
        return self._guard(prefix, lambda: read_regular(path, want), where)

    def read_self(self) -> bytes:
        """The rig file's own bytes (a regular file, within the cap)."""
        return self.read(self.path, "the file")

    def check_self(self) -> int:
        """The rig file's size, checked (a regular file, within the cap) and counted, without reading it."""
        size = self.size(self.path, "the file")
        self.charge(size, "the file")
        return size

    def json(self, path: Path) -> Any:
        """A JSON file of a rig folder, read as :meth:`read_member`; malformed JSON is a RigError naming it."""
        try:
            return json.loads(self.read_member(path, path.name).decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as e:
            raise fail(path, f"not valid JSON ({e})") from None
        except RecursionError:
            raise fail(path, "not valid JSON (nested too deeply to read)") from None

    def read_member(self, path: Path, what: str) -> bytes:
        """A file of a rig folder (or the rig file itself): inside the folder, regular, within the cap."""
        if path == self.path:
            return self.read_self()
        return self.read(self.check_inside(path, what), what, member=True)
