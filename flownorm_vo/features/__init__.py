"""Feature pyramids for feature-metric alignment (docs/featuremetric.md).

    make_feature_extractor(name) -> FeatureExtractor   ("descriptor_fields", "intensity", "learned")
    FeaturePyramid(image_pyramid, extractor)              per-level [F, dF/dx, dF/dy]
"""

from __future__ import annotations

from flownorm_vo.features.base import FeatureExtractor

FEATURE_EXTRACTORS = ("descriptor_fields", "learned", "intensity")


def make_feature_extractor(name: str) -> FeatureExtractor:
    """The feature extractor called ``name``.

    "descriptor_fields": :class:`~flownorm_vo.features.handcrafted.DescriptorFields` (no
    training); "intensity": the image as one channel (tests, reference); "learned":
    ``flownorm_vo.features.network.LearnedFeatures`` with its shipped weights, imported lazily
    (it needs torch). Raises ValueError for an unknown name and RuntimeError when the learned
    extractor is not available.
    """
    if name == "descriptor_fields":
        from flownorm_vo.features.handcrafted import DescriptorFields

        return DescriptorFields()
    if name == "intensity":
        from flownorm_vo.features.handcrafted import IntensityFeatures

        return IntensityFeatures()
    if name == "learned":
        try:
            from flownorm_vo.features.network import LearnedFeatures
        except ImportError as exc:
            raise RuntimeError(
                "features 'learned' needs flownorm_vo.features.network.LearnedFeatures "
                f"(and its weights), which could not be imported: {exc}; use "
                "'descriptor_fields' instead") from exc
        return LearnedFeatures()
    raise ValueError(f"unknown feature extractor {name!r}; known: "
                     + ", ".join(FEATURE_EXTRACTORS))
