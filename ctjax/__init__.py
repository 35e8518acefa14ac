"""ctjax: Character Transfer (Kato et al.) in JAX: sculpt a character's blendshapes with its own
individual expressions, learned from a few (rough, fine) training pairs. Differentiable end to end.

Public API (everything else lives in private modules and may change)::

    ctjax.deformation_transfer(source_rest, source_poses, target_rest, triangles, *, anchors=None,
                               anchor_weight=1.0)                     # -> (K, V, 3)
    model = ctjax.CharacterTransfer.fit(rest, triangles, rough_train, fine_train, *, regions=None, ...)
    out = model.transfer(rough_inputs)                                 # -> (K, V, 3)
    out, info = ctjax.character_transfer(rest, triangles, rough_train, fine_train, rough_inputs, regions)
    out = model.transfer(rough_inputs, sharding="auto")                # batch over devices (docs/scale.md)
    outs = ctjax.sweep(model, rough_inputs, coefficient_sets)          # (S, K, V, 3), S over devices
    out = ctjax.transfer_vertex_sharded(ctjax.vertex_sharded(model), rough_inputs)   # one mesh over devices
"""

from . import _config  # noqa: F401  (float64 and XLA flags, before anything touches JAX)
from ._config import default_dtype as default_dtype
from ._errors import InputError as InputError
from ._errors import SolverError as SolverError
from ._model import CharacterTransfer as CharacterTransfer
from ._transfer import CTInfo as CTInfo
from ._transfer import character_transfer as character_transfer
from ._transfer import deformation_transfer as deformation_transfer
from ._segment import segment as segment
from ._poisson import SolveInfo as SolveInfo
from ._blend import blend_one as blend_one
from ._rotation import polar as polar
from ._rig import Rig as Rig
from ._rig import RigError as RigError
from ._rig import triangulate as triangulate
from ._io import load_rig as load_rig
from ._io import save_rig as save_rig
from ._facegen import DemoScenario as DemoScenario
from ._facegen import FaceRig as FaceRig
from ._facegen import make_character_rig as make_character_rig
from ._facegen import make_demo_scenario as make_demo_scenario
from ._facegen import make_source_rig as make_source_rig
from ._render import render_error_maps as render_error_maps
from ._render import render_regions as render_regions
from ._ebfr import ExampleBasedRigging as ExampleBasedRigging
from ._correspond import Correspondence as Correspondence
from ._correspond import correspond as correspond
from ._flips import FlipReport as FlipReport
from ._flips import turned_over as turned_over
from ._ebfr import ebfr_blendshapes as ebfr_blendshapes
from ._shard import gather as gather
from ._shard import global_batch as global_batch
from ._shard import sweep as sweep
from ._shard import transfer_vertex_sharded as transfer_vertex_sharded
from ._shard import vertex_sharded as vertex_sharded

__version__ = "0.1.0"
