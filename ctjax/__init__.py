"""ctjax: Character Transfer (Kato et al.) in JAX: sculpt a character's blendshapes with its own
individual expressions, learned from a few (rough, fine) training pairs. Differentiable end to end.

Public API, in tiers (everything else lives in private modules and may change)::

    # the model: the default method (method="ctjax") or the paper's (method="paper")
    model = ctjax.CharacterTransfer.fit(rest, triangles, rough_train, fine_train, *, method="ctjax", ...)
    out = model.transfer(rough_inputs)                                 # -> (K, V, 3)
    # the methods as objects, each with its own fit and a pure transfer on JAX arrays
    method = ctjax.DisplacementMethod.fit(rest, triangles, rough_train, fine_train)   # the default
    method = ctjax.PaperMethod.fit(rest, triangles, rough_train, fine_train)          # METHOD.md
    out, info = method.transfer(jnp_inputs)                            # = model.transfer_method.transfer
    ctjax.deformation_transfer(source_rest, source_poses, target_rest, triangles, *, anchors=None,
                               anchor_weight=1.0)                     # -> (K, V, 3)
    # the pure functions, one per method
    out, info = ctjax.character_transfer(rest, triangles, rough_train, fine_train, rough_inputs, regions)  # paper
    out, info = ctjax.displacement_transfer(rest, triangles, rough_train, fine_train, rough_inputs,
                                            model.map_settings, model.map_confidence)                # default
    # scale-out (docs/scale.md)
    out = model.transfer(rough_inputs, sharding="auto")                # batch over devices
    outs = ctjax.sweep(model, rough_inputs, coefficient_sets)          # (S, K, V, 3), S over devices
    out = ctjax.transfer_vertex_sharded(ctjax.vertex_sharded(model), rough_inputs)   # one mesh over devices

``import ctjax`` imports nothing heavy: each name is imported from its floor module on first use
(PEP 562), so ``import ctjax`` alone does not import JAX (the command line's ``--help`` stays fast).
"""

from __future__ import annotations

import importlib as _importlib
import typing as _typing

from ._base.version import __version__ as __version__

# name -> the module (relative to this package) that defines it, tier by tier
_TIERS: dict[str, dict[str, str]] = {
    "the method": {
        "CharacterTransfer": "_model.model",
        "AbstractTransferMethod": "_methods.base",
        "AbstractEstimator": "_methods.base",
        "CoefficientOption": "_methods.base",
        "PaperMethod": "_methods.paper",
        "DisplacementMethod": "_methods.default",
        "deformation_transfer": "_pipelines.dt",
        "correspond": "_pipelines.correspond",
        "Correspondence": "_pipelines.correspond",
        "ExampleBasedRigging": "_research.ebfr",
        "turned_over": "_pipelines.flips",
        "repair_flips": "_pipelines.flips",
        "FlipReport": "_pipelines.flips",
        "InputError": "_base.errors",
        "SolverError": "_base.errors",
        "default_dtype": "_base.precision",
        "precision": "_base.precision",
        "Float32SolveWarning": "_base.precision",
    },
    "the pure functions": {
        "character_transfer": "_pipelines.ct",
        "CTInfo": "_pipelines.ct",
        "displacement_transfer": "_methods.default",
        "DisplacementInfo": "_methods.default",
        "ebfr_blendshapes": "_research.ebfr",
        "segment": "_stages.segment",
        "blend_one": "_stages.blend",
        "polar": "_linalg.rotation",
        "SolveInfo": "_solve.system",
    },
    "rigs and I/O": {
        "Rig": "_rigs.rig",
        "load_rig": "_rigs.io",
        "save_rig": "_rigs.io",
        "triangulate": "_rigs.rig",
        "RigError": "_rigs.rig",
    },
    "research": {
        "Estimator": "_research.learn",
        "fit_estimator": "_research.learn",
        "least_squares_coefficients": "_research.learn",
        "optimise_coefficients": "_research.learn",
        "held_out_data": "_methods.heldout",
        "held_out_tasks": "_research.learn",
        "mean_rmse": "_research.learn",
        "vertex_rmse": "_research.learn",
        "region_rmse": "_research.learn",
        "task_loss": "_methods.heldout",
        "learn_shrink": "_research.shrink",
        "MapSettings": "_methods.displacement",
        "GatedSettings": "_methods.displacement",
        "learn_gated_map": "_methods.displacement",
        "coverage": "_methods.displacement",
        "learn_confidence": "_methods.displacement",
        "learn_default_map": "_methods.displacement",
        "sparse_change": "_methods.displacement",
        "tolerant_loss": "_methods.displacement",
        "learn_map": "_methods.displacement",
        "displacement_map": "_methods.displacement",
        "apply_map": "_methods.displacement",
        "vertex_adjacency": "_methods.displacement",
        "gain_field": "_stages.amplitude",
        "amplify": "_stages.amplitude",
    },
    "scale-out": {
        "sweep": "_scale.shard",
        "gather": "_scale.shard",
        "global_batch": "_scale.shard",
        "vertex_sharded": "_scale.shard",
        "transfer_vertex_sharded": "_scale.shard",
    },
    "the demo data": {
        "make_demo_scenario": "_demo.facegen",
        "DemoScenario": "_demo.facegen",
        "FaceRig": "_demo.facegen",
        "make_source_rig": "_demo.facegen",
        "make_character_rig": "_demo.facegen",
        "render_error_maps": "_base.render",
        "render_regions": "_base.render",
    },
}
_WHERE = {name: module for tier in _TIERS.values() for name, module in tier.items()}

__all__ = [
    "__version__",
    # the method
    "CharacterTransfer", "AbstractTransferMethod", "AbstractEstimator", "CoefficientOption", "PaperMethod",
    "DisplacementMethod", "deformation_transfer", "correspond", "Correspondence", "ExampleBasedRigging",
    "turned_over", "repair_flips", "FlipReport", "InputError", "SolverError", "default_dtype",
    "precision", "Float32SolveWarning",
    # the pure functions
    "character_transfer", "CTInfo", "displacement_transfer", "DisplacementInfo", "ebfr_blendshapes", "segment",
    "blend_one", "polar", "SolveInfo",
    # rigs and I/O
    "Rig", "load_rig", "save_rig", "triangulate", "RigError",
    # research: estimators, the per-test upper bound, held-out tasks, losses, the amplitude
    "Estimator", "fit_estimator", "least_squares_coefficients", "optimise_coefficients", "held_out_data",
    "held_out_tasks", "mean_rmse", "vertex_rmse", "region_rmse", "task_loss", "learn_shrink", "gain_field",
    "amplify", "MapSettings", "learn_map", "displacement_map", "apply_map", "vertex_adjacency", "GatedSettings",
    "learn_gated_map", "coverage", "learn_confidence", "learn_default_map", "sparse_change", "tolerant_loss",
    # scale-out
    "sweep", "gather", "global_batch", "vertex_sharded", "transfer_vertex_sharded",
    # the demo data
    "make_demo_scenario", "DemoScenario", "FaceRig", "make_source_rig", "make_character_rig",
    "render_error_maps", "render_regions",
]


def __getattr__(name: str):
    """Import a public name from its floor module on first use, and keep it."""
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'ctjax' has no attribute {name!r}")
    value = getattr(_importlib.import_module("." + module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The public names (``__all__``): no module internals."""
    return sorted(__all__)


if _typing.TYPE_CHECKING:  # the real imports, for type checkers and IDEs
    from ._base.errors import InputError as InputError
    from ._base.errors import SolverError as SolverError
    from ._base.precision import Float32SolveWarning as Float32SolveWarning
    from ._base.precision import default_dtype as default_dtype
    from ._base.precision import precision as precision
    from ._base.render import render_error_maps as render_error_maps
    from ._base.render import render_regions as render_regions
    from ._demo.facegen import DemoScenario as DemoScenario
    from ._demo.facegen import FaceRig as FaceRig
    from ._demo.facegen import make_character_rig as make_character_rig
    from ._demo.facegen import make_demo_scenario as make_demo_scenario
    from ._demo.facegen import make_source_rig as make_source_rig
    from ._linalg.rotation import polar as polar
    from ._methods.base import AbstractEstimator as AbstractEstimator
    from ._methods.base import AbstractTransferMethod as AbstractTransferMethod
    from ._methods.base import CoefficientOption as CoefficientOption
    from ._methods.default import DisplacementInfo as DisplacementInfo
    from ._methods.default import DisplacementMethod as DisplacementMethod
    from ._methods.default import displacement_transfer as displacement_transfer
    from ._methods.displacement import GatedSettings as GatedSettings
    from ._methods.displacement import MapSettings as MapSettings
    from ._methods.displacement import apply_map as apply_map
    from ._methods.displacement import coverage as coverage
    from ._methods.displacement import displacement_map as displacement_map
    from ._methods.displacement import learn_confidence as learn_confidence
    from ._methods.displacement import learn_default_map as learn_default_map
    from ._methods.displacement import learn_gated_map as learn_gated_map
    from ._methods.displacement import learn_map as learn_map
    from ._methods.displacement import sparse_change as sparse_change
    from ._methods.displacement import tolerant_loss as tolerant_loss
    from ._methods.displacement import vertex_adjacency as vertex_adjacency
    from ._methods.heldout import held_out_data as held_out_data
    from ._methods.heldout import task_loss as task_loss
    from ._methods.paper import PaperMethod as PaperMethod
    from ._model.model import CharacterTransfer as CharacterTransfer
    from ._pipelines.correspond import Correspondence as Correspondence
    from ._pipelines.correspond import correspond as correspond
    from ._pipelines.ct import CTInfo as CTInfo
    from ._pipelines.ct import character_transfer as character_transfer
    from ._pipelines.dt import deformation_transfer as deformation_transfer
    from ._pipelines.flips import FlipReport as FlipReport
    from ._pipelines.flips import repair_flips as repair_flips
    from ._pipelines.flips import turned_over as turned_over
    from ._research.ebfr import ExampleBasedRigging as ExampleBasedRigging
    from ._research.ebfr import ebfr_blendshapes as ebfr_blendshapes
    from ._research.learn import Estimator as Estimator
    from ._research.learn import fit_estimator as fit_estimator
    from ._research.learn import held_out_tasks as held_out_tasks
    from ._research.learn import least_squares_coefficients as least_squares_coefficients
    from ._research.learn import mean_rmse as mean_rmse
    from ._research.learn import optimise_coefficients as optimise_coefficients
    from ._research.learn import region_rmse as region_rmse
    from ._research.learn import vertex_rmse as vertex_rmse
    from ._research.shrink import learn_shrink as learn_shrink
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
    from ._stages.amplitude import amplify as amplify
    from ._stages.amplitude import gain_field as gain_field
    from ._stages.blend import blend_one as blend_one
    from ._stages.segment import segment as segment
