"""The pipeline's blend of every triangle as ``(..., T, 3, 3)`` arrays, for the tests that compare it
with the one-triangle kernel or check its invariants."""

from __future__ import annotations

from ctjax._linalg import soa
from ctjax._stages.blend import basis_components, blend_components


def blend_every(rot_log, stretch_log, g, w, blend: str = "slerp"):
    """Blend every triangle (of every input): ``w`` ``(..., T, M)``, ``w[..., i, :]`` the weights of
    triangle ``i``'s region; the bases ``(M, T, ...)``. Returns ``(..., T, 3, 3)``."""
    return soa.join(blend_components(basis_components(rot_log, stretch_log, g),
                                     [w[..., m] for m in range(w.shape[-1])], blend))
