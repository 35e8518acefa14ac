"""The ``ctjax`` command line: the artist's workflow, one sub-command per step.

1. ``ctjax dt SOURCE_RIG TARGET_NEUTRAL -o ROUGH_RIG``: Deformation Transfer of every shape of a
   (human) source rig onto the character's neutral: the rough rig.
2. Sculpt a few shapes of the rough rig by hand and export them (same names, same rest) as FINE_RIG.
3. ``ctjax segment ROUGH_RIG --fine FINE_RIG -o regions.png``: look at the regions first (optional);
   ``ctjax transfer ROUGH_RIG --fine FINE_RIG -o OUT_RIG``: sculpt every other shape in the
   character's style (Character Transfer), with a JSON sidecar saying how
   (:mod:`ctjax._cli.transfer` describes it).
   Many characters: ``ctjax transfer --manifest FILE.json`` (a list of ``{"rough", "fine", "out"}``),
   one rig after another in one process, optionally split over processes (``--process-index``,
   ``--process-count``); see ``docs/scale.md``.
4. Open OUT_RIG in a DCC or a browser (``.glb``); ``ctjax eval OUT_RIG TRUTH_RIG`` scores it against
   shapes made by hand, where there are some, with the mean over held-out shapes beside the mean
   over all.

Every command reads and writes any rig format of :mod:`ctjax._rigs.io` (``.glb``, ``.npz``, OBJ folders,
single ``.obj`` neutrals, ICT FaceXModel folders), picked by extension or folder content. The output
option is ``-o/--out`` on every command; output files get the usual mode (``0666 & ~umask``).

Inputs from others (``docs/files-from-others.md``): a file an input names outside its own folder
is refused unless ``--allow-external-files``; an input declaring more than ``--max-file-bytes``
(default ``$CTJAX_MAX_FILE_BYTES``, else 4 GiB) is refused; both options go before or after the
sub-command and hold for every input of the run (:func:`ctjax._rigs.reading.reading`).

Layout: :mod:`~ctjax._cli.parser` builds the parser (no NumPy, no JAX: ``--help`` and usage errors
answer at once); each sub-command's ``run(args)`` lives in its own module (``dt``, ``transfer``,
``segment``, ``evaluate``, ``demo``), imported only when that command runs.

Exit codes
----------
0 success; 2 bad usage or bad input (one line ``ctjax: error: <file>: <problem>`` on stderr, no
traceback unless ``--debug``); 1 anything else (a solve that did not converge, an internal error),
with one line and a hint to run again with ``--debug``.
"""

from __future__ import annotations

import importlib
import os
import sys
import traceback
from collections.abc import Sequence

from .._base.precision import numpy_boundary
from .errors import PROG, CLIError
from .parser import build_parser, missing_out

__all__ = ["build_parser", "main"]


def _one_line(message: str) -> str:
    return " ".join(part.strip() for part in str(message).splitlines() if part.strip())


def _command(name: str):
    """The ``run`` function of the sub-command module ``ctjax._cli.<name>`` (imported now), under
    float64 (:func:`numpy_boundary`) unless the module says it computes nothing with JAX
    (``USES_JAX = False``: then JAX is not even imported, and the command starts at once)."""
    module = importlib.import_module(f"{__package__}.{name}")
    return numpy_boundary(module.run) if getattr(module, "USES_JAX", True) else module.run


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line with ``argv`` (default ``sys.argv[1:]``); return the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, or a usage error (argparse printed it)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    args.argv = argv
    if missing_out(args):
        print(missing_out(args), file=sys.stderr)
        return 2
    if args.command is None:
        parser.print_usage(sys.stderr)
        print(f"{PROG}: error: a command is required (dt, transfer, segment, eval, info or demo); see {PROG} --help",
              file=sys.stderr)
        return 2

    from .._base.errors import (  # the work starts: the library may load now
        InputError,
        SolverError,
    )
    from .._rigs.reading import reading
    from .._rigs.rig import RigError

    def fail(code: int, message: str) -> int:
        if args.debug:
            traceback.print_exc(file=sys.stderr)
        print(f"{PROG}: error: {_one_line(message)}", file=sys.stderr, flush=True)
        return code

    try:
        with reading(allow_external=args.allow_external_files, max_bytes=args.max_file_bytes):  # inputs' rules
            return int(_command(args.command_module)(args) or 0)  # float64, scoped to the command
    except (CLIError, RigError, InputError) as e:
        return fail(2, str(e))
    except BrokenPipeError:  # e.g. `ctjax eval ... | head`: the reader left; say nothing more
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1
    except OSError as e:  # a file the library did not wrap: missing, unreadable, a folder...
        if e.filename is None or e.strerror is None:  # raised with its own message, e.g. by the demo
            return fail(2, str(e))
        return fail(2, f"{e.filename}: {e.strerror}")
    except SolverError as e:
        return fail(1, f"{e} (run again with --debug for the traceback)")
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the last resort: one line, not a traceback
        return fail(1, f"internal error: {type(e).__name__}: {e} (run again with --debug for the traceback)")
