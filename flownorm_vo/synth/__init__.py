"""Synthetic test data: a numba ray caster of textured rooms with exact ground truth.

Public API:
    load_preset(name_or_path) -> SynthConfig
    render_sequence(config, out_dir, frames=None, seed=None, progress=None) -> SequenceInfo
    make_pair(rng_or_seed, options=None, scene=None, **overrides) -> Pair
    flow_from_depth(depth_a, K, T_b_a, depth_b=None, tol=0.02) -> (flow_ab, valid_ab)
"""

from flownorm_vo.synth.config import SynthConfig, available_presets, config_from_dict, load_preset
from flownorm_vo.synth.flow import flow_from_depth, warp_by_flow
from flownorm_vo.synth.pairs import Pair, PairOptions, make_pair
from flownorm_vo.synth.scene import Scene, build_room_scene, render_view
from flownorm_vo.synth.sequence import SequenceInfo, camera_matrix, render_sequence

__all__ = [
    "Pair",
    "PairOptions",
    "Scene",
    "SequenceInfo",
    "SynthConfig",
    "available_presets",
    "build_room_scene",
    "camera_matrix",
    "config_from_dict",
    "flow_from_depth",
    "load_preset",
    "make_pair",
    "render_sequence",
    "render_view",
    "warp_by_flow",
]
