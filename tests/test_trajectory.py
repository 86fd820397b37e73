"""TUM trajectory I/O round trips, error reporting, streaming writer and association."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flownorm_vo.errors import InputError
from flownorm_vo.trajectory import (
    Trajectory,
    TrajectoryWriter,
    associate,
    read_tum,
    write_tum,
)


def random_trajectory(rng: np.random.Generator, n: int, t0: float = 1461161056.28) -> Trajectory:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3)) * 10
    stamps = t0 + np.cumsum(rng.uniform(0.01, 0.1, size=n))
    return Trajectory(stamps, T)


def test_write_read_round_trip_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    traj = random_trajectory(rng, 50)
    traj.T_world_cam[3] = np.nan  # a NaN row survives as a NaN pose
    traj.T_world_cam[3, 3] = (0, 0, 0, 1)
    path = tmp_path / "traj.txt"
    write_tum(path, traj)
    back = read_tum(path)
    np.testing.assert_array_equal(back.timestamps, traj.timestamps)  # repr is exact
    ok = traj.valid_mask()
    assert ok.sum() == 49 and not back.valid_mask()[3]
    np.testing.assert_array_equal(back.valid_mask(), ok)
    np.testing.assert_allclose(back.T_world_cam[ok], traj.T_world_cam[ok], rtol=0, atol=1e-9)
    for line in path.read_text().splitlines():
        cols = line.split(" ")
        assert len(cols) == 8 and line == line.strip()
        if cols[1] != "nan":
            assert float(cols[7]) >= 0.0  # canonical qw ≥ 0


def test_read_tum_formats_comments_and_nan_rows(tmp_path: Path) -> None:
    path = tmp_path / "groundtruthSync.txt"
    path.write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        "\n"
        "1.0 1 2 3 0 0 0 2\n"  # unnormalised quaternion → normalised
        "2.0 NaN NaN NaN NaN NaN NaN NaN\n"
        "3.5\t4 5 6 0 0 1 0\n"
    )
    traj = read_tum(path)
    assert len(traj) == 3
    np.testing.assert_array_equal(traj.timestamps, [1.0, 2.0, 3.5])
    np.testing.assert_array_equal(traj.valid_mask(), [True, False, True])
    np.testing.assert_allclose(traj.T_world_cam[0, :3, :3], np.eye(3), atol=0)
    np.testing.assert_allclose(traj.positions[2], [4, 5, 6])
    np.testing.assert_allclose(traj.T_world_cam[2, :3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-15)
    sub = traj.subset(traj.valid_mask())
    assert len(sub) == 2 and sub.valid_mask().all()


@pytest.mark.parametrize(
    ("content", "line", "phrase"),
    [
        ("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n", 2, "8 columns"),
        ("# c\n1 0 0 0 0 0 0 1\n2 0 0 x 0 0 0 1\n", 3, "unparsable"),
        ("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", 2, "does not increase"),
        ("1 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n", 2, "does not increase"),
        ("1 0 0 0 0 0 0 0\n", 1, "zero quaternion"),
        ("1 inf 0 0 0 0 0 1\n", 1, "infinite"),
    ],
)
def test_read_tum_errors_name_file_and_line(
    tmp_path: Path, content: str, line: int, phrase: str
) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(InputError) as info:
        read_tum(path)
    assert info.value.line == line
    assert str(info.value).startswith(f"{path}:{line}: ")
    assert phrase in str(info.value)


def test_read_tum_missing_file_and_unsorted(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read"):
        read_tum(tmp_path / "nope.txt")
    path = tmp_path / "unsorted.txt"
    path.write_text("2 2 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n")
    traj = read_tum(path, allow_unsorted=True)
    np.testing.assert_array_equal(traj.timestamps, [1.0, 2.0])
    np.testing.assert_array_equal(traj.positions[:, 0], [1.0, 2.0])
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    assert len(read_tum(empty)) == 0


def test_trajectory_writer_flushes_each_line(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    traj = random_trajectory(rng, 5)
    path = tmp_path / "stream.txt"
    writer = TrajectoryWriter(path)
    for k in range(3):
        writer.append(traj.timestamps[k], traj.T_world_cam[k])
        # Readable before close: what a crash would leave on disk.
        assert len(read_tum(path)) == k + 1
    writer.close()
    writer.close()  # idempotent
    with pytest.raises(ValueError):
        writer.append(0.0, np.eye(4))
    with TrajectoryWriter(tmp_path / "ctx.txt") as w:
        for t, T in zip(traj.timestamps, traj.T_world_cam):
            w.append(t, T)
    back = read_tum(tmp_path / "ctx.txt")
    np.testing.assert_allclose(back.T_world_cam, traj.T_world_cam, rtol=0, atol=1e-12)


def test_trajectory_shape_validation() -> None:
    with pytest.raises(ValueError):
        Trajectory(np.zeros(3), np.zeros((2, 4, 4)))


def associate_brute(t_a: np.ndarray, t_b: np.ndarray, max_diff: float):
    """Twin of ``associate``: argmin per a, then keep the closest a per b."""
    best: dict[int, tuple[float, int]] = {}
    for i, t in enumerate(t_a):
        d = np.abs(t_b - t)
        j = int(np.argmin(d))
        if d[j] <= max_diff and (j not in best or d[j] < best[j][0]):
            best[j] = (float(d[j]), i)
    pairs = sorted((i, j) for j, (_, i) in best.items())
    return [p[0] for p in pairs], [p[1] for p in pairs]


def test_associate_matches_brute_force_twin() -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        t_b = np.sort(rng.uniform(0, 10, size=int(rng.integers(1, 60))))
        t_a = np.sort(rng.uniform(-1, 11, size=int(rng.integers(1, 60))))
        ia, ib = associate(t_a, t_b, 0.05)
        ra, rb = associate_brute(t_a, t_b, 0.05)
        assert ia.tolist() == ra and ib.tolist() == rb
        assert np.all(np.abs(t_a[ia] - t_b[ib]) <= 0.05)
        assert len(set(ib.tolist())) == len(ib)  # one-to-one


def test_associate_unsorted_b_and_edge_cases() -> None:
    t_a = np.array([0.0, 1.0, 2.0, 3.0])
    t_b = np.array([3.001, 0.002, 2.0, 10.0])
    ia, ib = associate(t_a, t_b, 0.005)
    assert ia.tolist() == [0, 2, 3] and ib.tolist() == [1, 2, 0]
    ia, ib = associate(np.zeros(0), t_b, 1.0)
    assert ia.size == 0 and ib.size == 0 and ia.dtype == np.int64
    # Two a stamps competing for one b: the closer wins.
    ia, ib = associate(np.array([0.9, 1.01]), np.array([1.0]), 0.2)
    assert ia.tolist() == [1] and ib.tolist() == [0]
