"""The command line's name and its usage error (no heavy imports: :mod:`ctjax._cli.main` uses both)."""

from __future__ import annotations

PROG = "ctjax"


class CLIError(Exception):
    """Bad usage or bad input: exit code 2, one line ``<where>: <problem>``."""

    def __init__(self, where: object, problem: str):
        super().__init__(f"{where}: {problem}")
