"""The pair benchmark's spec (``configs/experiments/pairs.yaml`` mirrors it): which pairs are
rendered, the start-pose noise levels, the success threshold, the flow sources' settings.

Checks that need the method registry are in :func:`.runner.validate_spec`.
"""

from __future__ import annotations

from dataclasses import dataclass

from flownorm_vo.config import option
from flownorm_vo.features import FEATURE_EXTRACTORS

# The paper's BA-Net experiment (Sect. Experiments): successes / trials.
PAPER_RESULT = {"flownorm": (48261, 60126), "original": (37218, 60126)}


@dataclass
class NoiseLevel:
    """One start-pose perturbation size."""

    rot_deg: float = option(0.0, "rotation noise: angle about a random axis (degrees)",
                            low=0.0, high=180.0)
    trans: float = option(0.0, "translation noise: length as a fraction of the scene depth "
                          "(median depth of the host points)", low=0.0)


def _default_levels() -> list[NoiseLevel]:
    rot = [(r, 0.0) for r in (0.0, 2.5, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0)]
    trans = [(0.0, t) for t in (0.05, 0.1, 0.15, 0.2, 0.3)]
    both = [(2.5, 0.025), (5.0, 0.05), (10.0, 0.1), (15.0, 0.15), (20.0, 0.2), (30.0, 0.3)]
    return [NoiseLevel(r, t) for r, t in rot + trans + both]


@dataclass
class PairSetSpec:
    """Which pairs are rendered (``flownorm_vo.synth.make_pair``, random mode)."""

    count: int = option(200, "number of pairs (each in a fresh random room)", low=1)
    width: int = option(640, "image width (px)", low=32)
    height: int = option(480, "image height (px)", low=32)
    focal_ratio: float = option(0.75, "fx = fy = focal_ratio·width", low=0.1)
    rotation_deg: list[float] = option([0.0, 30.0], "range of the pair's relative rotation "
                                       "(degrees, uniform)", low=0.0, high=90.0)
    translation_m: list[float] = option([0.0, 0.5], "range of the pair's relative translation "
                                        "(metres, uniform)", low=0.0)
    min_overlap: float = option(0.3, "minimum share of host pixels visible in the target",
                                low=0.0, high=1.0)
    points: int = option(2000, "host points wanted from the DSO pixel selector", low=10)
    min_points_fraction: float = option(
        0.5, "redraw a pair whose host yields fewer than this share of `points` (textureless "
        "views)", low=0.0, high=1.0)
    max_redraws: int = option(10, "redraws allowed per pair before giving up", low=0)


@dataclass
class NoiseSpec:
    """Start-pose perturbations: every level with the same random directions per trial."""

    levels: list[NoiseLevel] = option(default_factory=_default_levels,
                                      help="perturbation sizes (rot_deg, trans)")
    perturbations: int = option(3, "random start poses per pair and level", low=1)


@dataclass
class SuccessSpec:
    """When an aligned pose counts as converged (errors of T_est·T_gt⁻¹)."""

    max_rotation_deg: float = option(0.5, "largest rotation error of a success (degrees)",
                                     low=0.0)
    max_translation: float = option(0.02, "largest translation error of a success, as a "
                                    "fraction of the scene depth", low=0.0)


@dataclass
class OracleSpec:
    """The ground-truth flow source (``OracleFlowSource``)."""

    sigma: float = option(0.5, "σ it reports (px, flow grid = image size)", low=1e-6)
    noise_px: float = option(0.0, "per-pixel noise N(0, noise_px²) per component", low=0.0)
    bias_px: float = option(0.0, "per-pair offset N(0, bias_px²) per component", low=0.0)


@dataclass
class DisSpec:
    """The OpenCV DIS flow source (``DisFlowSource``)."""

    preset: str = option("medium", "DIS preset", choices=("ultrafast", "fast", "medium"))
    working_width: int = option(320, "DIS working width (px)", low=8)
    working_height: int = option(240, "DIS working height (px)", low=8)
    sigma: float | None = option(None, "σ in working-grid px (None: the measured value)",
                                 low=1e-6)


@dataclass
class PairBenchmarkSpec:
    """The pair-convergence benchmark (``configs/experiments/pairs.yaml`` mirrors it)."""

    experiment: str = option("pairs", "experiment kind", choices=("pairs",))
    seed: int = option(0, "seed of pairs, point selection and perturbations", low=0)
    methods: list[str] = option(
        ["dso", "flownorm_oracle", "flownorm_dis", "flowinit_dis"],
        "methods to run, by registered name (dso, flownorm_<flow>, flowinit_<flow>)",
    )
    baseline: str = option("dso", "the plain method the targets compare against")
    compare: str = option("flownorm_oracle", "the method the targets are about")
    pairs: PairSetSpec = option(default_factory=PairSetSpec)
    noise: NoiseSpec = option(default_factory=NoiseSpec)
    success: SuccessSpec = option(default_factory=SuccessSpec)
    oracle: OracleSpec = option(default_factory=OracleSpec)
    dis: DisSpec = option(default_factory=DisSpec)
    tracker: dict = option(default_factory=dict,
                           help="TrackerConfig fields to override (e.g. flownorm_levels)")
    features: str = option("descriptor_fields", "feature extractor of the feature-metric "
                           "methods fm_* (make_feature_extractor)",
                           choices=FEATURE_EXTRACTORS)
    plot: bool = option(True, "write convergence.png (needs matplotlib)")
