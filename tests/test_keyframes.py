"""The DSO keyframe rule at its thresholds."""

from __future__ import annotations

from flownorm_vo.frontend.keyframes import KeyframePolicyConfig, needs_keyframe


def _decide(**kw: float) -> tuple[bool, str]:
    args = dict(flow_t=0.0, flow_r=0.0, flow_rt=0.0, log_affine_a=0.0, rmse=5.0,
                first_rmse=5.0, frames_since_keyframe=1)
    args.update(kw)
    return needs_keyframe(KeyframePolicyConfig(), 640, 480, **args)  # type: ignore[arg-type]


def test_translation_flow_threshold_640x480() -> None:
    # 0.04·√f_T > 1  ⇔  RMS shift > 25 px
    assert not _decide(flow_t=24.0**2)[0]
    assert _decide(flow_t=26.0**2) == (True, "motion")


def test_rotation_flow_counts_half() -> None:
    assert not _decide(flow_rt=49.0**2)[0]
    assert _decide(flow_rt=51.0**2)[0]


def test_brightness_and_residual_and_interval() -> None:
    assert _decide(log_affine_a=0.6) == (True, "motion")
    assert not _decide(log_affine_a=0.4)[0]
    assert _decide(rmse=10.5) == (True, "residual")
    assert not _decide(rmse=9.5)[0]
    cfg = KeyframePolicyConfig(max_interval=10)
    args = dict(flow_t=0.0, flow_r=0.0, flow_rt=0.0, log_affine_a=0.0, rmse=1.0, first_rmse=1.0)
    assert needs_keyframe(cfg, 640, 480, frames_since_keyframe=10, **args) == (True, "interval")
    assert not needs_keyframe(cfg, 640, 480, frames_since_keyframe=9, **args)[0]
