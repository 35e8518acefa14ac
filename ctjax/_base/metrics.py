"""Error measures over vertex arrays (pure NumPy): per-part RMSE for rigs whose vertices carry part labels."""

from __future__ import annotations

import numpy as np


def part_rmse(prediction, reference, vertex_part, n_parts: int | None = None) -> np.ndarray:
    """RMS vertex distance per part: ``prediction``, ``reference`` ``(*K, V, 3)``, ``vertex_part`` ``(V,)``
    ints in ``0..P-1`` (``P`` = ``n_parts``, default the largest label + 1). Returns ``(*K, P)``; a part
    with no vertex gets NaN."""
    part = np.asarray(vertex_part, np.int64)
    n_parts = int(part.max()) + 1 if n_parts is None else int(n_parts)
    sq = np.sum((np.asarray(prediction, np.float64) - np.asarray(reference, np.float64)) ** 2, axis=-1)  # (*K, V)
    count = np.bincount(part, minlength=n_parts).astype(np.float64)
    flat = sq.reshape(-1, sq.shape[-1])
    sums = np.stack([np.bincount(part, weights=row, minlength=n_parts) for row in flat])
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.sqrt(sums / count)
    return out.reshape(sq.shape[:-1] + (n_parts,))
