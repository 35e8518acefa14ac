"""The command line and a rig's parts: ``--parts``, and two rigs matched by their shared parts."""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

__all__ = ["expand_dt", "expand_transfer", "restrict_pair"]


def restrict_pair(args: argparse.Namespace, a: Any, a_path: str, b: Any, b_path: str):
    """The two rigs restricted to the parts to work on, and which vertices of ``b`` they are.

    The parts: ``--parts``; else all with ``--markers`` (the correspondence finds each part's
    counterpart); else, when the rigs' parts differ but share names, the shared ones in ``a``'s
    order; else all (``index`` is then ``None``).

    Returns:
        ``(a', b', index)``: ``index`` ``(V',)`` ids of ``b'``'s vertices in ``b``, or ``None``.
    """
    names = getattr(args, "parts", None)
    if names is None:
        if getattr(args, "markers", None) is not None:  # a correspondence matches the parts itself
            return a, b, None
        if a.parts == b.parts:
            return a, b, None
        names = [p for p in a.parts if p in b.parts]
        if not names:
            return a, b, None
    a_sub, _ = a.select_parts(names)  # an unknown part: a RigError naming the file and its parts
    b_sub, index = b.select_parts(names)
    if not args.quiet:
        print(f"ctjax: working on the parts {', '.join(names)} ({b_sub.n_vertices} of {b.n_vertices} vertices of "
              f"{b_path})", file=sys.stderr, flush=True)
    return a_sub, b_sub, index


def expand_dt(target: Any, index: np.ndarray | None, names: list[str], shapes: np.ndarray):
    """The output of dt on the whole target: the transferred shapes on ``index``, rest elsewhere."""
    if index is None:
        return target.with_shapes(names, shapes)
    return target.with_shapes_at(names, shapes, index)


def expand_transfer(rough: Any, fine: Any, index: np.ndarray | None, names: list[str], shapes: np.ndarray,
                    train: list[str]):
    """The output of transfer on the whole rough rig: the sculpted shapes on ``index``; elsewhere the
    rough shapes, or the fine ones for training shapes when the fine rig has the same parts in the same
    numbering (``fine`` ``None``: it has not)."""
    if index is None:
        return rough.with_shapes(names, shapes)
    full = np.stack([rough[n] for n in names])
    full[:, index] = shapes
    if fine is not None and fine.parts == rough.parts and fine.n_vertices == rough.n_vertices:
        for i, n in enumerate(names):
            if n in train:
                full[i] = fine[n]
    return rough.with_shapes(names, full)
