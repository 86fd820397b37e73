"""Method dso-cpp: the original DSO's binary, replaced by a fake that prints what DSO prints.

The fake (a Python script) checks the arguments, then prints per-frame poses in the format
of DSO's SampleOutputWrapper::publishCamPose (a Sim(3) copy of the ground truth, so a
correct parser scores ~0), the RESETTING!/LOST!! lines of main_dso_pangolin.cpp, and
writes result.txt (keyframes). Set FLOWNORM_DSO_BINARY to run the real binary (slow test).
"""

from __future__ import annotations

import os
import stat
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from flownorm_vo.errors import InputError
from flownorm_vo.experiments.dso_cpp import parse_dso_stdout
from flownorm_vo.experiments.report import make_report
from flownorm_vo.experiments.store import ResultStore
from flownorm_vo.experiments.sweep import run_experiment

FAKE_DSO = """\
#!{python}
import sys, pathlib
import numpy as np
from scipy.spatial.transform import Rotation
args = dict(a.split("=", 1) for a in sys.argv[1:])
for key, want in (("nogui", "1"), ("quiet", "1"), ("preset", "0"), ("sampleoutput", "1"),
                  ("nolog", "1")):
    assert args[key] == want, (key, args)
pathlib.Path("args.txt").write_text(" ".join(sys.argv[1:]))
mode = "{mode}"
if mode == "fail":
    print("segfault-ish", file=sys.stderr)
    sys.exit(139)
files = pathlib.Path(args["files"])
times = [l.split() for l in (files.parent / "times.txt").read_text().splitlines()]
assert len(list(files.iterdir())) == len(times)
gt = np.loadtxt(pathlib.Path(args["calib"]).parent / "groundtruth.txt")
n = len(times)

def pose(i):  # camera-to-world of frame i in DSO's frame: scale 2, shifted
    t = float(times[i][1])
    g = gt[np.argmin(np.abs(gt[:, 0] - t))]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(g[4:8]).as_matrix()
    T[:3, 3] = 2 * g[1:4] + np.array([1.0, 0.0, -3.0])
    return t, T

def publish(i, T, internal):
    print("OUT: Current Frame %d (time %f, internal ID %d). CameraToWorld:" % (
        i, float(times[i][1]), internal))
    for row in T[:3]:
        print(" ".join("%12.9f" % v for v in row))

print("USING SAMPLE OUTPUT WRAPPER!")
print("QUIET MODE, I'll shut up!")
first = 1
if mode == "reset":  # a failed start: wrong poses, then a reset and a fresh system
    for i in (1, 2, 3):
        publish(i, np.eye(4) * 5.0, i)
    print("RESETTING!")
    first = 5
last = n if mode != "lost" else n // 2
kf = []
for i in range(first, last):
    t, T = pose(i)
    publish(i, T, i - first)
    if i % 2 == 0:
        print("OUT: KF %d (final) (id %d, tme %f): 10 active, 0 marginalized, 0 immature "
              "points. CameraToWorld:" % (len(kf), i, t))
        for row in T[:3]:
            print(" ".join("%g" % v for v in row))
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        kf.append("%.15f %.9f %.9f %.9f %.9f %.9f %.9f %.9f" % (t, *T[:3, 3], *q))
    if mode == "garbled" and i == 3:
        print("OUT: Current Frame 4 (time 0.1, internal ID 4). CameraToWorld:")
        print("1 0 0")
if mode == "lost":
    print("Initial Tracking failed: LOST!")
    print("LOST!!")
print("\\n======================\\n%d Frames (30.0 fps)\\n12.50ms per frame (single core); "
      "\\n9.25ms per frame (multi core); \\n" % n)
pathlib.Path("result.txt").write_text("\\n".join(kf) + "\\n")
"""


N = 48  # frames of the rendered sequence


def _fake_binary(tmp_path: Path, mode: str) -> Path:
    exe = tmp_path / f"dso_dataset_{mode}"
    exe.write_text(FAKE_DSO.format(python=sys.executable, mode=mode))
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    return exe


def _spec(tmp_path: Path, binary: Path, skips: str = "[1, 2]") -> Path:
    p = tmp_path / "s.yaml"
    p.write_text(textwrap.dedent(f"""\
        datasets: [{{preset: tiny, frames: {N}}}]
        methods: [dso-cpp]
        skips: {skips}
        repetitions: 1
        config:
          evaluation: {{segment_fraction: 0.3}}
        dso_cpp: {{binary: {binary}}}
        """))
    return p


def test_dso_cpp_scores_per_frame_poses_and_keyframes_like_ours(tmp_path: Path) -> None:
    out = run_experiment(_spec(tmp_path, _fake_binary(tmp_path, "ok")), tmp_path / "out")
    rows = {r["skip"]: r for r in ResultStore(out).rows()}
    assert set(rows) == {1, 2}
    for k, r in rows.items():
        assert r["status"] == "finished", r["error"]
        n = len(range(0, N, k))
        run = Path(r["out_dir"])
        args = (run / "args.txt").read_text()
        assert "mode=0" in args and "gamma=" in args and "vignette=" in args
        # every tracked frame (DSO prints none for the first one) vs result.txt keyframes
        assert r["frames"] == n and r["frames_tracked"] == n - 1
        assert r["keyframes"] == len([i for i in range(1, n) if i % 2 == 0])
        assert float(r["e_align"]) < 1e-6 and float(r["kf_e_align"]) < 1e-6
        assert float(r["ate_percent"]) < 1e-5 and float(r["kf_ate_percent"]) < 1e-5
        assert float(r["scale_drift"]) == pytest.approx(1.0, abs=1e-6)
        assert r["keyframe_metrics"]["frames_estimated"] == r["keyframes"]
        assert not r["lost"] and r["losses"] == 0
        # the per-frame trajectory is written with the original sequence's timestamps
        traj = np.loadtxt(run / "trajectory.txt")
        stamps = [float(ln.split()[1]) for ln in
                  (run / "sequence" / "times.txt").read_text().splitlines()]
        np.testing.assert_allclose(traj[:, 0], stamps[1:], atol=1e-9)
    summary = (Path(rows[1]["out_dir"]) / "summary.json").read_text()
    assert '"multi": 9.25' in summary and '"max_rss_mb"' in summary
    md = make_report(out, tmp_path / "rep")[0].read_text()
    assert "#### tiny-s0, skip 2" in md and "| DSO C++ |" in md


def test_dso_cpp_reset_and_lost_count_as_losses(tmp_path: Path) -> None:
    out = run_experiment(_spec(tmp_path, _fake_binary(tmp_path, "reset"), "[1]"),
                         tmp_path / "out")
    (r,) = ResultStore(out).rows()
    assert r["status"] == "finished", r["error"]
    # the three poses of the system DSO threw away are not scored
    assert r["losses"] == 1 and r["lost"] and r["frames_tracked"] == N - 5
    assert float(r["e_align"]) < 1e-6 and r["resets"][0]["frame"] == 3
    out2 = run_experiment(_spec(tmp_path, _fake_binary(tmp_path, "lost"), "[1]"),
                          tmp_path / "out2")
    (r2,) = ResultStore(out2).rows()
    assert r2["status"] == "finished" and r2["losses"] == 1 and r2["lost"]
    assert r2["frames_tracked"] == N // 2 - 1
    assert not np.isfinite(float(r2["e_align"]))  # no end segment, as reference.md §1.3


def test_dso_cpp_failures_are_recorded_with_the_reason(tmp_path: Path) -> None:
    out = run_experiment(_spec(tmp_path, _fake_binary(tmp_path, "fail"), "[1]"),
                         tmp_path / "out")
    (r,) = ResultStore(out).rows()
    assert r["status"] == "failed"
    assert "exited with code 139" in r["error"] and "segfault-ish" in r["error"]
    out2 = run_experiment(_spec(tmp_path, _fake_binary(tmp_path, "garbled"), "[1]"),
                          tmp_path / "out2")
    (r2,) = ResultStore(out2).rows()
    assert r2["status"] == "failed" and "dso_stdout.txt" in r2["error"]
    assert "three rows" in r2["error"]


def test_parse_dso_stdout_reads_poses_resets_and_timing() -> None:
    text = "\n".join([
        "OUT: Current Frame 1 (time 0.033333, internal ID 1). CameraToWorld:",
        "1 0 0 0.5", "0 1 0 0", "0 0 1 0",
        "RESETTING!",
        "OUT: Current Frame 7 (time 0.233333, internal ID 1). CameraToWorld:",
        "   0.8 -0.6 0 1e-3", "0.6   0.8 0 2", "0 0 1 -4.5",
        "OUT: KF 0 (final) (id 7, tme 0.233333): 1 active. CameraToWorld:",
        "1 0 0 0", "0 1 0 0", "0 0 1 0",
        "25.00ms per frame (single core); ",
        "LOST!!",
    ])
    log = parse_dso_stdout(text)
    assert log.frame_ids.tolist() == [7] and log.reset_after == [1] and log.lost
    assert log.losses == 2 and log.dropped_before_reset == 1
    np.testing.assert_allclose(log.T_world_cam[0, :3, 3], [1e-3, 2.0, -4.5])
    assert log.ms_per_frame == {"single": 25.0}
    with pytest.raises(InputError, match=r"out\.txt:3: pose header"):
        parse_dso_stdout("OUT: Current Frame 1 (time 0.1, internal ID 1). CameraToWorld:\n"
                         "1 0 0 0\n0 1 0\n", "out.txt")


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("FLOWNORM_DSO_BINARY"),
                    reason="FLOWNORM_DSO_BINARY (path of DSO's dso_dataset) not set")
def test_real_dso_binary_tracks_a_rendered_sequence(tmp_path: Path) -> None:
    binary = Path(os.environ["FLOWNORM_DSO_BINARY"])
    p = tmp_path / "s.yaml"
    p.write_text(textwrap.dedent(f"""\
        datasets: [{{preset: handheld_room, frames: 120}}]
        methods: [dso-cpp]
        skips: [1]
        repetitions: 1
        dso_cpp: {{binary: {binary}}}
        """))
    (r,) = ResultStore(run_experiment(p, tmp_path / "out")).rows()
    assert r["status"] == "finished", r["error"]
    assert r["frames_tracked"] > 100 and r["keyframes"] >= 5
    assert float(r["ate_percent"]) < 1.0


def test_precision_tables_put_ours_beside_dso_cpp() -> None:
    from flownorm_vo.experiments.report import precision_markdown, precision_overview_markdown

    def row(method, flow, skip, ate, drift, losses=0, status="finished"):
        return {"dataset": "seq", "method": method, "flow_source": flow, "skip": skip,
                "e_align": 0.01, "lost": losses > 0, "status": status, "losses": losses,
                "ate_percent": ate, "kf_ate_percent": ate / 2, "scale_drift": drift,
                "frames_tracked": 90, "frames": 100}

    rows = [row("dso-cpp", "none", 1, 0.01, 1.0), row("dso", "none", 1, 0.05, 0.8),
            row("flownorm", "dis", 1, 0.012, 0.99, losses=1),
            row("dso-cpp", "none", 4, float("inf"), float("inf"), status="failed")]
    md = precision_markdown(rows)
    assert "#### seq, skip 1" in md and "#### seq, skip 4" in md
    assert "| ours dso | 0.05 | 5.00 | 0.025 | 0.01 | 0.8 | 0 | 90 / 100 |" in md
    assert "| ours flownorm | 0.012 | 1.20 |" in md
    assert "| DSO C++ | ∞ | – | ∞ | 0.01 | ∞ | 0 (1 failed) |" in md
    ov = precision_overview_markdown(rows)
    assert "| seq | 1 | 0.01 | 0.05 (×5) | 0.012 (×1.2) | 1 | 0.8 | 0.99 | 0 / 0 / 1 |" in ov
    assert "| seq | 4 | ∞ | – | – | ∞ | – | – | 1 / – / – |" in ov


def test_bench_vs_dso_reports_the_dso_run(tmp_path: Path) -> None:
    import json
    import subprocess

    from flownorm_vo.synth import load_preset, render_sequence

    seq = tmp_path / "seq"
    render_sequence(load_preset("tiny"), seq, frames=N)
    script = Path(__file__).resolve().parents[1] / "scripts" / "bench_vs_dso.py"
    proc = subprocess.run(
        [sys.executable, str(script), str(seq), "--dso", str(_fake_binary(tmp_path, "ok")),
         "--runs", "dso-cpp", "--out", str(tmp_path / "bench"), "--json",
         str(tmp_path / "b.json")], capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr
    assert f"| seq | DSO C++ | ok | {N} ({N - 1}) |" in proc.stdout
    assert "load average" in proc.stdout
    (run,) = json.loads((tmp_path / "b.json").read_text())["runs"]
    assert run["ate_percent"] < 1e-5 and run["loop_ms"] == 12.5 and run["max_rss_mb"] > 1
    assert run["cpu_s"] > 0
