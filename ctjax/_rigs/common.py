"""Small helpers shared by the rig file formats: errors naming the file, and reading bytes/JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .._base.files import FileRuleError, max_file_bytes, read_regular
from .rig import RigError

__all__ = ["fail", "read_bytes", "read_json"]


def fail(path: Path | str, problem: str) -> RigError:
    """The :class:`RigError` ``"<path>: <problem>"``."""
    return RigError(f"{path}: {problem}")


def read_bytes(path: Path) -> bytes:
    """The file's bytes, a regular file within the cap (:func:`ctjax._base.files.max_file_bytes`);
    a missing, unreadable or refused file is a RigError naming it."""
    try:
        return read_regular(path, limit=max_file_bytes())
    except FileNotFoundError:
        raise fail(path, "no such file") from None
    except FileRuleError as e:
        raise fail(path, str(e)) from None
    except OSError as e:
        raise fail(path, f"cannot read ({e.strerror or e})") from None


def read_json(path: Path) -> Any:
    """The file parsed as UTF-8 JSON; malformed JSON is a RigError naming the file."""
    try:
        return json.loads(read_bytes(path).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise fail(path, f"not valid JSON ({e})") from None
