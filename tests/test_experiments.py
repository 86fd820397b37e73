"""Experiments: spec validation, grid expansion, resume, failures, Dask, Table I, dso-cpp."""

from __future__ import annotations

import csv
import json
import math
import sys
import textwrap
from pathlib import Path

import pytest

from flownorm_vo.errors import ConfigError, InputError
from flownorm_vo.experiments import grid as grid_mod
from flownorm_vo.experiments import runner as runner_mod
from flownorm_vo.experiments.grid import expand_grid, prepare_datasets
from flownorm_vo.experiments.report import make_report, score_sequences, table_i_markdown
from flownorm_vo.experiments.spec import load_spec, spec_kind
from flownorm_vo.experiments.store import ResultStore
from flownorm_vo.experiments.sweep import run_experiment

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "experiments"


def _write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture()
def folders(tmp_path: Path) -> Path:
    """Two empty 'sequence' folders (the fake runner never reads them)."""
    for name in ("seq_a", "seq_b"):
        (tmp_path / "data" / name).mkdir(parents=True)
    return tmp_path / "data"


def _spec(tmp_path: Path, folders: Path, extra: str = "") -> Path:
    return _write(tmp_path / "spec.yaml", f"""\
        experiment: skip_sweep
        data_root: {folders}
        datasets:
          - {{path: "seq_*"}}
        methods: [dso, flownorm]
        flow_sources: [dis, oracle]
        skips: [1, 2, 3]
        repetitions: 2
        config:
          initializer: {{method: coarse}}
        """ + textwrap.dedent(extra))


# ------------------------------------------------------------------------------------------
# spec
# ------------------------------------------------------------------------------------------


def test_spec_unknown_key_names_key_and_file(tmp_path: Path) -> None:
    p = _write(tmp_path / "bad.yaml", "experiment: skip_sweep\nskipz: [1]\n")
    with pytest.raises(ConfigError, match=r"skipz.*bad\.yaml"):
        load_spec(p)


def test_spec_errors(tmp_path: Path, folders: Path) -> None:
    p = _spec(tmp_path, folders)
    with pytest.raises(ConfigError, match=r"'repetitions'.*integer"):
        load_spec(p, ["repetitions=two"])
    with pytest.raises(ConfigError, match="must contain 1"):
        load_spec(p, ["skips=[2,4]"])
    with pytest.raises(ConfigError, match="'methods' has 'orb'"):
        load_spec(p, ["methods=[dso,orb]"])
    with pytest.raises(ConfigError, match="exactly one of 'path' and 'preset'"):
        load_spec(p, ["datasets=[{path: a, preset: tiny}]"])
    with pytest.raises(ConfigError, match=r"datasets\[0\]\.sed"):
        load_spec(p, ["datasets=[{preset: tiny, sed: 1}]"])
    with pytest.raises(ConfigError, match=r"tracker\.huber_treshold"):
        load_spec(p, ["config.tracker.huber_treshold=3"])
    with pytest.raises(ConfigError, match=r"dso_cpp\.binary"):
        load_spec(p, ["methods=[dso-cpp]"])


def test_spec_overrides_and_defaults(tmp_path: Path, folders: Path) -> None:
    loaded = load_spec(_spec(tmp_path, folders), ["skips=[1,4]", "repetitions=1"])
    assert loaded.spec.skips == [1, 4] and loaded.spec.repetitions == 1
    p = _write(tmp_path / "min.yaml", "datasets: [{preset: tiny}]\n")
    spec = load_spec(p).spec
    assert spec.skips == list(range(1, 14)) and spec.repetitions == 2
    assert spec.methods == ["dso", "flowinit", "flownorm"]


def test_spec_kind_dispatch(tmp_path: Path) -> None:
    assert spec_kind(CONFIGS / "pairs_quick.yaml") == "pairs"
    for name in ("synth", "tum", "icl"):
        assert spec_kind(CONFIGS / f"skip_sweep_{name}.yaml") == "skip_sweep"
        load_spec(CONFIGS / f"skip_sweep_{name}.yaml")  # shipped specs validate


def test_unset_data_root_is_clear(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("TUM_MONO_ROOT", raising=False)
    loaded = load_spec(CONFIGS / "skip_sweep_tum.yaml")
    with pytest.raises(ConfigError, match="environment variable"):
        prepare_datasets(loaded, tmp_path / "out")


# ------------------------------------------------------------------------------------------
# grid
# ------------------------------------------------------------------------------------------


def test_grid_expansion(tmp_path: Path, folders: Path) -> None:
    loaded = load_spec(_spec(tmp_path, folders, "max_sequences: 2\n"))
    ds = prepare_datasets(loaded, tmp_path / "out")
    assert [d.name for d in ds] == ["seq_a", "seq_b"]
    tasks = expand_grid(loaded, ds, tmp_path / "out")
    # dso initialises by 'coarse' here, so it runs once (flow "none"); flownorm per source.
    assert len(tasks) == 2 * (1 + 2) * 3 * 2
    assert len({t.run_id for t in tasks}) == len(tasks)
    dso = [t for t in tasks if t.method == "dso"]
    assert {t.flow_source for t in dso} == {"none"}
    t = next(t for t in tasks if t.method == "flownorm" and t.skip == 3 and t.repetition == 1)
    assert t.vo_config["dataset"]["skip"] == 3 and t.vo_config["flow"]["source"] in ("dis",
                                                                                    "oracle")
    assert t.seed == 1 and t.vo_config["seed"] == 1
    other = expand_grid(load_spec(_spec(tmp_path, folders), ["config.tracker.huber_threshold=5"]),
                        ds, tmp_path / "out")
    assert {x.run_hash for x in other}.isdisjoint({x.run_hash for x in tasks})
    same = expand_grid(load_spec(_spec(tmp_path, folders), ["config.dataset.prefetch=0"]),
                       ds, tmp_path / "out")
    assert [x.run_hash for x in same] == [x.run_hash for x in tasks]  # read-ahead only
    one = load_spec(_spec(tmp_path, folders, "max_sequences: 1\n"))
    assert len(prepare_datasets(one, tmp_path / "out")) == 1


def test_rendered_dataset_cached(tmp_path: Path) -> None:
    p = _write(tmp_path / "s.yaml", """\
        datasets: [{preset: tiny, seed: 2, frames: 6}]
        methods: [flownorm]
        flow_sources: [oracle]
        skips: [1]
        """)
    first = prepare_datasets(load_spec(p), tmp_path / "out")[0]
    assert (first.path / "depth").is_dir()  # oracle flow needs the depth maps
    mtime = (first.path / "times.txt").stat().st_mtime_ns
    again = prepare_datasets(load_spec(p), tmp_path / "out")[0]
    assert again.path == first.path and (again.path / "times.txt").stat().st_mtime_ns == mtime
    other = prepare_datasets(load_spec(p, ["datasets=[{preset: tiny, seed: 3, frames: 6}]"]),
                             tmp_path / "out")[0]
    assert other.path != first.path


# ------------------------------------------------------------------------------------------
# resume and failures (the VO replaced by a fake that counts calls)
# ------------------------------------------------------------------------------------------


def _fake_run(calls: list[str]):
    def run(task: grid_mod.RunTask) -> dict:
        calls.append(task.run_id)
        if task.skip == 2 and task.method == "flownorm" and task.flow_source == "oracle":
            raise RuntimeError("boom at skip 2")
        e = 0.01 * task.skip
        return {"status": "finished", "frames": 100 // task.skip, "frames_tracked": 90,
                "losses": int(task.skip == 3), "resets": [], "fps": 50.0,
                "tracking_rmse": {"max_ratio": 1.0 + task.skip},
                "metrics": {"e_align": e, "e_scale": 1.0, "e_rot_deg": 0.1, "e_rmse": e}}
    return run


def test_resume_and_failure_recorded(tmp_path: Path, folders: Path,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[str] = []
    monkeypatch.setattr(runner_mod, "_run_ours", _fake_run(calls))
    spec = _spec(tmp_path, folders)
    out = run_experiment(spec, tmp_path / "out")
    n = 2 * 3 * 3 * 2
    assert len(calls) == n
    rows = ResultStore(out).rows()
    assert len(rows) == n
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(failed) == 2 * 2  # 2 datasets × 2 repetitions
    assert all("boom at skip 2" in r["error"] and r["lost"] for r in failed)
    assert all(r["e_align"] == "inf" for r in failed)
    ok = next(r for r in rows if r["status"] == "finished" and r["skip"] == 3)
    assert ok["lost"] and ok["losses"] == 1 and ok["e_align"] == pytest.approx(0.03)
    assert ok["rmse_rise"] == pytest.approx(4.0)  # summary.json's tracking_rmse.max_ratio
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == n
    with open(out / "results.csv") as f:
        csv_rows = list(csv.DictReader(f))
        assert len(csv_rows) == n and "rmse_rise" in csv_rows[0]
    # second invocation: nothing to run
    calls.clear()
    run_experiment(spec, tmp_path / "out")
    assert calls == []
    # retry_failed re-runs exactly the failed ones; a new skip runs only the new runs
    run_experiment(spec, tmp_path / "out", overrides=["retry_failed=true"])
    assert len(calls) == 4
    calls.clear()
    run_experiment(spec, tmp_path / "out", overrides=["skips=[1,2,3,5]"])
    assert len(calls) == 2 * 3 * 2
    assert len((out / "results.jsonl").read_text().splitlines()) == 2 * 3 * 4 * 2


def test_worker_crash_is_recorded(tmp_path: Path, folders: Path) -> None:
    from flownorm_vo.experiments.executors import execute, run_process_pool

    loaded = load_spec(_spec(tmp_path, folders), ["skips=[1]", "repetitions=1",
                                                  "methods=[dso]"])
    tasks = expand_grid(loaded, prepare_datasets(loaded, tmp_path / "o"), tmp_path / "o")
    # a worker that exits instead of returning a row (sys.exit is picklable for spawn)
    rows = list(run_process_pool(tasks, 2, fn=sys.exit))
    assert len(rows) == 2 and all(r["status"] == "failed" for _, r in rows)
    assert all("worker process died: SystemExit" in r["error"] for _, r in rows)
    assert len(ResultStore(tmp_path / "o").rows()) == 2
    # the real VO on an empty folder: the InputError is recorded, not raised
    rows = list(execute(tasks, workers=1))
    assert all(r["status"] == "failed" for _, r in rows)
    assert all("unrecognised dataset layout" in r["error"] for _, r in rows)


# ------------------------------------------------------------------------------------------
# Dask LocalCluster on a tiny rendered sequence (real VO runs)
# ------------------------------------------------------------------------------------------


def test_dask_local_cluster(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    p = _write(tmp_path / "s.yaml", """\
        datasets: [{preset: handheld_room, seed: 0, frames: 40, width: 320, height: 240}]
        methods: [flownorm]
        skips: [1, 2]
        repetitions: 1
        config:
          evaluation: {segment_fraction: 0.4}
          dataset: {prefetch: 0}
        """)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=True,
                                  dashboard_address=":0") as cluster:
        out = run_experiment(p, tmp_path / "out", scheduler=cluster.scheduler_address)
    rows = ResultStore(out).rows()
    assert len(rows) == 2
    assert all(r["status"] == "finished" for r in rows), [r["error"] for r in rows]
    assert all(math.isfinite(float(r["e_align"])) for r in rows)
    assert all(Path(r["out_dir"], "trajectory.txt").is_file() for r in rows)


# ------------------------------------------------------------------------------------------
# report: Table I numbers from a synthetic store, checked by hand
# ------------------------------------------------------------------------------------------


def _row(ds: str, method: str, skip: int, rep: int, e: float, lost: bool = False,
         status: str = "finished") -> dict:
    return {"run_id": f"{ds}-{method}-{skip}-{rep}", "dataset": ds, "method": method,
            "flow_source": "none" if method == "dso" else "dis", "skip": skip,
            "repetition": rep, "e_align": e, "lost": lost, "status": status,
            "wall_time_s": 1.0}


def _synthetic_rows() -> list[dict]:
    rows = []
    # seq1 / dso: error_0 = mean(0.10, 0.20) = 0.15 → acceptable below 0.45.
    e_dso = {1: (0.10, 0.20), 2: (0.30, 0.40), 3: (0.50, 0.20), 5: (0.30, 0.30),
             8: (0.20, 0.20)}
    for k, es in e_dso.items():
        for r, e in enumerate(es):
            rows.append(_row("seq1", "dso", k, r, e, lost=(k == 5 and r == 1)))
    # seq1 / flownorm: all good, skip 8 rep 1 failed (inf, lost).
    for k in (1, 2, 3, 5, 8):
        for r in range(2):
            bad = k == 8 and r == 1
            rows.append(_row("seq1", "flownorm", k, r, math.inf if bad else 0.05 * k,
                             lost=bad, status="failed" if bad else "finished"))
    # seq2 / dso: a skip-1 run failed → error_0 = inf → max acceptable 0, never lost after.
    for k in (1, 2):
        for r in range(2):
            rows.append(_row("seq2", "dso", k, r, math.inf if (k, r) == (1, 0) else 0.1,
                             lost=(k, r) == (1, 0)))
    return rows


def test_table_i_by_hand() -> None:
    scores = {(s.dataset, s.label): s for s in score_sequences(_synthetic_rows())}
    s = scores[("seq1", "dso")]
    assert s.error_0 == pytest.approx(0.15)
    # skips 1–5 runs: 0.1 0.2 0.3 0.4 0.5 0.2 0.3 0.3 → mean 2.3 / 8
    assert s.avg_err_1_5 == pytest.approx(2.3 / 8) and s.failed_1_5 == 0
    assert s.max_acceptable_skip == 2  # skip 3 has 0.50 ≥ 0.45
    assert s.max_skip_without_loss == 3  # skip 5 rep 1 lost
    f = scores[("seq1", "flownorm")]
    # skips 1–5: 0.05, 0.10, 0.15, 0.25 (×2 each) → mean 0.1375
    assert f.avg_err_1_5 == pytest.approx(0.1375)
    assert f.max_acceptable_skip == 2  # skip 3: 0.15 is not < 3·0.05
    assert f.max_skip_without_loss == 5  # skip 8 rep 1 failed
    s2 = scores[("seq2", "dso")]
    assert s2.error_0 == math.inf and s2.max_acceptable_skip == 0
    assert s2.max_skip_without_loss == 0 and s2.failed_1_5 == 1
    assert s2.avg_err_1_5 == pytest.approx(0.1)
    md = table_i_markdown(list(scores.values()))
    assert "| seq2 | 0.1 ✗1 | 0 | 0 |" in md


def test_report_files(tmp_path: Path) -> None:
    path = tmp_path / "results.jsonl"
    rows = _synthetic_rows()
    path.write_text("".join(json.dumps({**r, "e_align": str(r["e_align"])
                                        if not math.isfinite(r["e_align"]) else r["e_align"]})
                            + "\n" for r in rows))
    files = make_report(path, tmp_path / "rep")
    assert [f.name for f in files] == ["report.md", "cumulative_e_align.png", "max_skips.png"]
    assert all(f.stat().st_size > 1000 for f in files[1:])
    text = files[0].read_text()
    assert "| seq1 | 0.2875 | 2 | 3 |" in text


def test_report_reads_the_folder_a_pairs_experiment_wrote(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``flownorm-vo experiment`` on a pairs spec, then ``flownorm-vo report DIR``: the
    report is the runner's own table, rebuilt from the folder's files."""
    from flownorm_vo.cli import main

    spec = tmp_path / "tiny_pairs.yaml"
    spec.write_text(textwrap.dedent("""\
        experiment: pairs
        seed: 3
        methods: [dso, flownorm_oracle]
        pairs: {count: 2, width: 160, height: 128, points: 400}
        noise: {perturbations: 1, levels: [{rot_deg: 0, trans: 0}, {rot_deg: 8, trans: 0.05}]}
        """))
    out = tmp_path / "pairs"
    assert main(["experiment", str(spec), "--out", str(out)]) == 0
    assert main(["report", str(out)]) == 0
    printed = capsys.readouterr().out.split()
    md, png = out / "report" / "report.md", out / "report" / "convergence.png"
    assert printed[-2:] == [str(md), str(png)]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text, written = md.read_text(), (out / "results.md").read_text()
    assert text.startswith(written)  # same tables, times and targets as the run's own
    assert "| 8 | 0.05 |" in text and "Success over all levels by the pair's own" in text
    assert "## Targets" in text and "ms per trial" in text
    # the results.csv alone is enough when its spec.yaml is beside it
    assert make_report(out / "results.csv", tmp_path / "rep")[0].read_text() == text


def test_pairs_report_without_spec_names_the_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "results.csv"
    p.write_text("method,rot_noise_deg,trans_noise,trials,successes\ndso,0,0,4,4\n")
    with pytest.raises(InputError, match=r"spec\.yaml"):
        make_report(p, tmp_path / "rep")


# ------------------------------------------------------------------------------------------
# dso-cpp with a fake binary
# ------------------------------------------------------------------------------------------

# the fake-binary tests of dso-cpp are in tests/test_dso_cpp.py


def test_dso_cpp_runs_stay_cached_when_our_settings_change(tmp_path: Path) -> None:
    # the original DSO reads only the dataset and evaluation sections: a change of our
    # mapping settings re-runs ours, not it; a change of the evaluation re-runs both
    def hashes(*over: str) -> dict[str, str]:
        p = _write(tmp_path / "s.yaml", f"""\
            datasets: [{{path: {tmp_path}}}]
            methods: [dso-cpp, dso]
            skips: [1]
            dso_cpp: {{binary: {tmp_path / 'nope'}}}
            """)
        loaded = load_spec(p, list(over))
        tasks = expand_grid(loaded, prepare_datasets(loaded, tmp_path / "o"), tmp_path / "o")
        return {t.method: t.run_hash for t in tasks}

    base = hashes()
    mapping = hashes("config.mapping.ba_iterations=3")
    assert mapping["dso-cpp"] == base["dso-cpp"] and mapping["dso"] != base["dso"]
    ev = hashes("config.evaluation.segment_fraction=0.3")
    assert ev["dso-cpp"] != base["dso-cpp"] and ev["dso"] != base["dso"]
    assert hashes("config.dataset.start=5")["dso-cpp"] != base["dso-cpp"]


def test_dso_cpp_missing_binary(tmp_path: Path) -> None:
    from flownorm_vo.experiments.dso_cpp import run_dso_cpp

    p = _write(tmp_path / "s.yaml", f"""\
        datasets: [{{path: {tmp_path}}}]
        methods: [dso-cpp]
        skips: [1]
        dso_cpp: {{binary: {tmp_path / 'nope'}}}
        """)
    loaded = load_spec(p)
    task = expand_grid(loaded, prepare_datasets(loaded, tmp_path / "o"), tmp_path / "o")[0]
    with pytest.raises(ConfigError, match="not an executable"):
        run_dso_cpp(task)
    task.dso_cpp["binary"] = "$FLOWNORM_TEST_UNSET_VARIABLE/dso_dataset"
    with pytest.raises(ConfigError, match="environment variable that is not set"):
        run_dso_cpp(task)
