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

from ._base.errors import InputError as InputError
from ._base.errors import SolverError as SolverError
from ._base.precision import Float32SolveWarning as Float32SolveWarning
from ._base.precision import default_dtype as default_dtype
from ._base.precision import precision as precision
from ._base.render import render_error_maps as render_error_maps
from ._base.render import render_regions as render_regions
from ._base.version import __version__ as __version__
from ._demo.facegen import DemoScenario as DemoScenario
from ._demo.facegen import FaceRig as FaceRig
from ._demo.facegen import make_character_rig as make_character_rig
from ._demo.facegen import make_demo_scenario as make_demo_scenario
from ._demo.facegen import make_source_rig as make_source_rig
from ._linalg.rotation import polar as polar
from ._model.model import CharacterTransfer as CharacterTransfer
from ._pipelines.correspond import Correspondence as Correspondence
from ._pipelines.correspond import correspond as correspond
from ._pipelines.ct import CTInfo as CTInfo
from ._pipelines.ct import character_transfer as character_transfer
from ._pipelines.dt import deformation_transfer as deformation_transfer
from ._pipelines.flips import FlipReport as FlipReport
from ._pipelines.flips import turned_over as turned_over
from ._research.ebfr import ExampleBasedRigging as ExampleBasedRigging
from ._research.ebfr import ebfr_blendshapes as ebfr_blendshapes
from ._rigs.io import load_rig as load_rig
from ._rigs.io import save_rig as save_rig
from ._rigs.rig import Rig as Rig
from ._rigs.rig import RigError as RigError
from ._rigs.rig import triangulate as triangulate
from ._scale.shard import gather as gather
from ._scale.shard import global_batch as global_batch
from ._scale.shard import sweep as sweep
from ._scale.shard import transfer_vertex_sharded as transfer_vertex_sharded
from ._scale.shard import vertex_sharded as vertex_sharded
from ._solve.system import SolveInfo as SolveInfo
from ._stages.blend import blend_one as blend_one
from ._stages.segment import segment as segment
