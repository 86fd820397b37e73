"""Pair-convergence benchmark: spec, perturbations, pluggable methods, outputs, and the
literal-vs-ours FlowNorm basin (flownorm.md §2, "Why this differs from the paper's printed cases").
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from flownorm_vo.config import load_config
from flownorm_vo.errors import ConfigError
from flownorm_vo.experiments.pairs import methods, pair, result, runner
from flownorm_vo.experiments.pairs import spec as pspec
from flownorm_vo.kernels import photometric as ph

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "experiments"


def _literal_oracle(ctx: pair.PairContext, T_start: np.ndarray) -> methods.MethodOutcome:
    """TEST ONLY: FlowNorm with the paper's cases exactly as printed (flownorm_factor_literal)."""
    tracker = ctx.tracker
    old = tracker.flow_mode
    tracker.flow_mode = ph.FLOW_LITERAL
    try:
        res = tracker.track(ctx.target, [(T_start, (0.0, 0.0))], flow=ctx.flow("oracle"))
    finally:
        tracker.flow_mode = old
    return methods.MethodOutcome(res.T_target_host, res.success, res.trial_index)


methods.register_method("flownorm_literal_oracle", _literal_oracle)

_SEEN: dict[str, list[np.ndarray]] = {"probe_a": [], "probe_b": []}


def _probe(name: str) -> methods.MethodFn:
    """A method that records its start pose and returns it unmoved."""

    def run(ctx: pair.PairContext, T_start: np.ndarray) -> methods.MethodOutcome:
        _SEEN[name].append(T_start.copy())
        return methods.MethodOutcome(T_start.copy(), True)

    return run


methods.register_method("probe_a", _probe("probe_a"))
methods.register_method("probe_b", _probe("probe_b"))


def _levels(*pairs: tuple[float, float]) -> list[dict[str, float]]:
    return [{"rot_deg": r, "trans": t} for r, t in pairs]


# ----------------------------------------------------------------------------- geometry


def test_pose_errors_invert_perturb_pose() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        T = np.eye(4)
        T[:3, :3] = pair._rotation(rng.standard_normal(3), rng.uniform(0, 1))
        T[:3, 3] = rng.normal(0, 1, 3)
        rot, trans = rng.uniform(0, 60), rng.uniform(0, 2)
        T0 = pair.perturb_pose(T, rng.standard_normal(3), rng.standard_normal(3), rot, trans)
        e_rot, e_tr = pair.pose_errors(T0, T)
        assert e_rot == pytest.approx(rot, abs=1e-6)
        assert e_tr == pytest.approx(trans, abs=1e-9)
    assert pair.pose_errors(T, T) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert pair.pose_errors(np.full((4, 4), np.nan), T) == (np.inf, np.inf)


# ----------------------------------------------------------------------------- spec


@pytest.mark.parametrize("name", ["pairs.yaml", "pairs_quick.yaml"])
def test_shipped_specs_load_and_validate(name: str) -> None:
    spec = load_config(CONFIGS / name, cls=pspec.PairBenchmarkSpec)
    runner.validate_spec(spec, name)
    levels = spec.noise.levels
    assert max(lv.rot_deg for lv in levels) >= 30.0
    assert max(lv.trans for lv in levels) >= 0.3
    assert any(lv.rot_deg == 0 and lv.trans == 0 for lv in levels)
    assert spec.pairs.rotation_deg[1] >= 30.0 and spec.pairs.min_overlap <= 0.3
    assert {"dso", "flownorm_oracle", "flownorm_dis", "flowinit_dis"} <= set(spec.methods)


def test_spec_errors_name_key_and_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("pairs:\n  cuont: 3\n")
    with pytest.raises(ConfigError, match=r"pairs\.cuont.*bad\.yaml"):
        load_config(bad, cls=pspec.PairBenchmarkSpec)
    bad.write_text("noise:\n  perturbations: many\n")
    with pytest.raises(ConfigError, match=r"noise\.perturbations.*bad\.yaml"):
        load_config(bad, cls=pspec.PairBenchmarkSpec)
    bad.write_text("methods: [dso, flownorm_nosuchflow]\n")
    with pytest.raises(ConfigError, match=r"methods\[1\].*bad\.yaml.*known methods"):
        runner.run_pair_benchmark(bad, tmp_path / "out")
    bad.write_text("noise:\n  levels: [{rot_deg: 0.2, trans: 0.0}]\n")
    with pytest.raises(ConfigError, match=r"noise\.levels\[0\].*success threshold"):
        runner.run_pair_benchmark(bad, tmp_path / "out")
    bad.write_text("tracker: {no_such_field: 1}\n")
    with pytest.raises(ConfigError, match=r"'tracker'.*bad\.yaml"):
        runner.run_pair_benchmark(bad, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_dotted_overrides_reach_the_spec() -> None:
    spec = load_config(CONFIGS / "pairs_quick.yaml",
                       ["noise.perturbations=5", "success.max_rotation_deg=1.5",
                        "methods=[dso]", "tracker.flownorm_levels=1"],
                       cls=pspec.PairBenchmarkSpec)
    assert spec.noise.perturbations == 5
    assert spec.success.max_rotation_deg == 1.5
    assert spec.methods == ["dso"]
    assert spec.tracker == {"flownorm_levels": 1}
    with pytest.raises(ConfigError, match=r"--set"):
        load_config(CONFIGS / "pairs_quick.yaml", ["pairs.count=0"], cls=pspec.PairBenchmarkSpec)


def test_methods_are_pluggable_by_name() -> None:
    names = methods.available_methods()
    for name in ("dso", "flownorm_oracle", "flownorm_dis", "flowinit_oracle", "flowinit_dis",
                 "flownorm_network", "flowinit_network"):
        assert name in names
    with pytest.raises(KeyError):
        methods.get_method("flownorm_nosuchsource")
    methods.register_flow_source("zero_test", lambda ctx: ctx.flow("oracle"))
    try:
        assert callable(methods.get_method("flownorm_zero_test"))
        assert "flowinit_zero_test" in methods.available_methods()
    finally:
        del pair.FLOW_SOURCES["zero_test"]


# ----------------------------------------------------------------------------- end to end


def test_tiny_benchmark_writes_csv_table_plot(tmp_path: Path) -> None:
    spec_path = tmp_path / "tiny.yaml"
    spec_path.write_text(
        "seed: 5\n"
        "methods: [dso, flownorm_oracle, flowinit_oracle, probe_a, probe_b]\n"
        "pairs: {count: 2}\n"
        "noise: {perturbations: 2, levels: [{rot_deg: 0, trans: 0}, {rot_deg: 4, trans: 0},"
        " {rot_deg: 0, trans: 0.05}]}\n"
    )
    for v in _SEEN.values():
        v.clear()
    out = runner.run_pair_benchmark(spec_path, tmp_path / "out", ["plot=true"])
    paths = out["paths"]
    with open(paths["results_csv"]) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["method", "rot_noise_deg", "trans_noise", "trials", "successes"]
    assert len(rows) == 5 * 3
    assert all(int(r["trials"]) == 4 for r in rows)
    by = {(r["method"], float(r["rot_noise_deg"]), float(r["trans_noise"])): int(r["successes"])
          for r in rows}
    # From the ground truth every real method converges ...
    for m in ("dso", "flownorm_oracle", "flowinit_oracle"):
        assert by[(m, 0.0, 0.0)] == 4
    # ... and an unmoved start counts as a success only at zero noise.
    assert by[("probe_a", 0.0, 0.0)] == 4
    assert by[("probe_a", 4.0, 0.0)] == 0 and by[("probe_a", 0.0, 0.05)] == 0
    # Every method sees exactly the same start poses.
    assert len(_SEEN["probe_a"]) == 12
    for a, b in zip(_SEEN["probe_a"], _SEEN["probe_b"]):
        np.testing.assert_array_equal(a, b)
    md = Path(paths["table_md"]).read_text()
    assert "80.3 %" in md and "61.9 %" in md and "| ratio | 1.30 |" in md
    assert "flownorm_oracle" in md and "Targets" in md
    png = Path(paths["plot"]).read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert Path(paths["spec"]).read_text().startswith("experiment: pairs")
    with open(paths["pairs_csv"]) as f:
        stats = list(csv.DictReader(f))
    assert len(stats) == 2 and all(int(p["points"]) >= 1000 for p in stats)  # ≥ 0.5 × 2000
    assert set(out["rates"]) == {"dso", "flownorm_oracle", "flowinit_oracle", "probe_a",
                                 "probe_b"}


def test_benchmark_is_seeded() -> None:
    data = {"seed": 2, "methods": ["dso"], "pairs": {"count": 2}, "plot": False,
            "noise": {"perturbations": 2, "levels": _levels((0, 0), (8, 0.08))}}
    a = runner.run_benchmark(runner.spec_from_dict(data))
    b = runner.run_benchmark(runner.spec_from_dict(data))
    np.testing.assert_array_equal(a.successes, b.successes)
    assert [r["rot_err_deg"] for r in a.records] == [r["rot_err_deg"] for r in b.records]
    assert [p["rotation_deg"] for p in a.pair_stats] == [p["rotation_deg"] for p in b.pair_stats]


# ----------------------------------------------------------------------------- the basin


def _basin(n_pairs: int, levels: list[dict[str, float]],
           perturbations: int) -> result.BenchmarkResult:
    spec = runner.spec_from_dict({
        "seed": 1, "methods": ["dso", "flownorm_oracle", "flownorm_literal_oracle"],
        "pairs": {"count": n_pairs}, "plot": False,
        "noise": {"perturbations": perturbations, "levels": levels},
    })
    return runner.run_benchmark(spec)


def _assert_literal_is_plain_ours_wider(r: result.BenchmarkResult, margin: int) -> None:
    plain, ours, literal = r.successes
    n = r.trials[0]
    # Zero noise: all converge.
    assert plain[0] == ours[0] == literal[0] == n[0]
    for j in range(1, len(n)):
        # The printed cases leave every residual far from the flow at s ≈ 1: no wider basin.
        assert abs(int(literal[j]) - int(plain[j])) <= max(1, n[j] // 20), (j, literal, plain)
        # Ours widens it, by a clear margin.
        assert ours[j] >= plain[j] + margin and ours[j] >= 1.3 * plain[j], (j, ours, plain)


def test_literal_printed_cases_do_not_widen_basin_ours_do() -> None:
    """Small pair benchmark (6 pairs × 2 starts at 10° + 10 % depth; seed 1).

    Measured: plain 4/12, literal 4/12, ours 11/12.
    """
    r = _basin(6, _levels((0, 0), (10, 0.1)), 2)
    _assert_literal_is_plain_ours_wider(r, margin=4)


@pytest.mark.slow
def test_literal_vs_ours_basin_larger() -> None:
    """20 pairs × 2 starts at 5–20° (+ 5–20 % depth). Measured: plain 24, 8, 3, 1 of 40;
    literal the same; ours 40, 38, 37, 36 of 40."""
    r = _basin(20, _levels((0, 0), (5, 0.05), (10, 0.1), (15, 0.15), (20, 0.2)), 2)
    _assert_literal_is_plain_ours_wider(r, margin=10)


def test_dis_seeded_by_the_start_pose_widens_flownorms_basin() -> None:
    """6 pairs × 2 starts at 10° + 10 % depth (seed 1). Measured: plain 4/12, FlowNorm with
    DIS from zero 6/12, DIS seeded by the start pose (the VO's motion prior) 12/12."""
    spec = runner.spec_from_dict({
        "seed": 1, "methods": ["dso", "flownorm_dis", "flownorm_disprior"],
        "pairs": {"count": 6}, "plot": False,
        "noise": {"perturbations": 2, "levels": _levels((0, 0), (10, 0.1))},
    })
    r = runner.run_benchmark(spec)
    plain, dis, prior = (int(x[1]) for x in r.successes)
    assert prior >= dis + 3 and prior >= plain + 3, (plain, dis, prior)
