"""Dataset readers on tiny fake datasets: TUM-MonoVO, ICL-NUIM, plain folder; inspect."""

from __future__ import annotations

import threading
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from flownorm_vo.datasets import DatasetOptions, inspect_dataset, open_dataset
from flownorm_vo.errors import ConfigError, InputError
from flownorm_vo.geometry.camera import PinholeModel, write_camera_txt
from flownorm_vo.photometric_calibration import (
    PhotometricCalibration,
    gamma_inv_response,
    radial_vignette,
    write_pcalib,
    write_vignette,
)

W, H = 64, 48


def _images(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(10, 240, (H, W), dtype=np.uint8) for _ in range(n)]


def _gt_lines(stamps: np.ndarray, nan_rows: set[int] = frozenset()) -> str:
    out = []
    for i, t in enumerate(stamps):
        if i in nan_rows:
            out.append(f"{float(t)!r} NaN NaN NaN NaN NaN NaN NaN")
        else:
            out.append(f"{float(t)!r} {0.1 * i} {0.2 * i} {-0.05 * i} 0 0 0 1")
    return "\n".join(out) + "\n"


def make_tum(root: Path, n: int = 6, *, use_zip: bool = False, exposures: bool = True,
             images: list[np.ndarray] | None = None, gt: str | None = "sync") -> Path:
    """TUM-MonoVO folder: n 64×48 PNGs, times.txt, pinhole 'none' camera.txt, optional GT."""
    root.mkdir(parents=True, exist_ok=True)
    images = images if images is not None else _images(n)
    names = [f"{i:05d}.png" for i in range(len(images))]
    if use_zip:
        with zipfile.ZipFile(root / "images.zip", "w") as zf:
            for name, img in zip(names, images):
                zf.writestr(name, cv2.imencode(".png", img)[1].tobytes())
    else:
        (root / "images").mkdir()
        for name, img in zip(names, images):
            cv2.imwrite(str(root / "images" / name), img)
    stamps = 1461161056.0 + 0.05 * np.arange(len(images))
    with (root / "times.txt").open("w") as fh:
        for i, t in enumerate(stamps):
            tail = f" {10.0 + i:.3f}" if exposures else ""
            fh.write(f"{i:05d} {float(t)!r}{tail}\n")
    write_camera_txt(root / "camera.txt", PinholeModel(50.0, 50.0, 31.5, 23.5), (W, H), "none")
    if gt == "sync":
        (root / "groundtruthSync.txt").write_text(_gt_lines(stamps, {2, 3}))
    elif gt == "plain":
        (root / "groundtruth.txt").write_text(_gt_lines(stamps[::2]))
    return root


# ----------------------------------------------------------------------------- TUM-MonoVO


def test_tum_folder_reads_frames_in_order(tmp_path):
    images = _images(6)
    ds = open_dataset(make_tum(tmp_path / "seq", images=images), DatasetOptions(prefetch=0))
    assert ds.layout == "tum-mono" and ds.name == "seq" and len(ds) == 6
    assert (ds.width, ds.height) == (W, H)
    np.testing.assert_allclose(ds.K, [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    assert ds.photometric_mode == "none"
    recs = list(ds)
    assert [r.index for r in recs] == list(range(6))
    for r, img in zip(recs, images):
        assert r.image.dtype == np.float32
        np.testing.assert_array_equal(r.image, img.astype(np.float32))
    assert recs[3].exposure_ms == pytest.approx(13.0)
    assert recs[1].timestamp == pytest.approx(1461161056.05)
    assert recs[0].path.endswith("00000.png")
    assert set(ds.calibration_files) >= {"images", "camera", "times", "ground_truth"}


def test_zip_used_when_folder_absent_or_empty(tmp_path):
    images = _images(4, seed=3)
    root = make_tum(tmp_path / "z", images=images, use_zip=True, exposures=False)
    (root / "images").mkdir()  # empty folder: the zip is used
    ds = open_dataset(root)
    recs = list(ds)
    assert len(recs) == 4 and recs[0].exposure_ms is None and ds.exposures_ms is None
    np.testing.assert_array_equal(recs[2].image, images[2].astype(np.float32))
    assert "images.zip/00002.png" in recs[2].path
    ds.close()


def test_irradiance_read_back_through_response_and_vignette(tmp_path):
    """Images written with I = G(t·V·B) read back as G⁻¹(I)/V ≈ t·B."""
    rng = np.random.default_rng(7)
    g, v = gamma_inv_response(2.0), radial_vignette((W, H), 0.4)
    calib = PhotometricCalibration(g, v / v.max())
    irradiance = [rng.uniform(5.0, 25.0, (H, W)) for _ in range(3)]
    exposures = [4.0, 6.0, 8.0]
    images = [calib.apply_forward(b, t) for b, t in zip(irradiance, exposures)]
    root = make_tum(tmp_path / "p", images=images, gt=None)
    write_pcalib(root / "pcalib.txt", g)
    write_vignette(root / "vignette.png", v)
    ds = open_dataset(root, DatasetOptions(photometric="auto"))
    assert ds.photometric_mode == "full"
    for rec, b, t in zip(ds, irradiance, exposures):
        rel = np.abs(rec.image / t - b) / b
        assert np.median(rel) < 0.01 and rel.max() < 0.08
    ds_resp = open_dataset(root, DatasetOptions(photometric="response"))
    rec = next(iter(ds_resp))
    assert np.max(np.abs(rec.image / 4.0 - irradiance[0])) > 3.0  # vignette left in
    assert open_dataset(root, DatasetOptions(photometric="none")).photometric_mode == "none"


def test_photometric_full_without_pcalib_is_a_config_error(tmp_path):
    root = make_tum(tmp_path / "s", gt=None)
    with pytest.raises(ConfigError, match=r"needs a pcalib\.txt"):
        open_dataset(root, DatasetOptions(photometric="full"))


def test_selection_and_ground_truth_rows(tmp_path):
    root = make_tum(tmp_path / "s", n=10)
    ds = open_dataset(root, DatasetOptions(start=1, skip=3, prefetch=2))
    assert ds.indices.tolist() == [1, 4, 7]
    recs = list(ds)
    assert [r.index for r in recs] == [1, 4, 7]
    gt = ds.ground_truth
    assert len(gt) == 3
    np.testing.assert_allclose(gt.timestamps, ds.timestamps)
    np.testing.assert_allclose(gt.T_world_cam[1, :3, 3], [0.4, 0.8, -0.2])  # row 4 ↔ frame 4
    ds = open_dataset(root, DatasetOptions(start=2, end=8, max_frames=2))
    assert ds.indices.tolist() == [2, 3]
    assert not ds.ground_truth.valid_mask().any()  # NaN rows 2, 3 kept as NaN
    with pytest.raises(ConfigError, match="selection is empty"):
        open_dataset(root, DatasetOptions(start=50))
    for bad in (DatasetOptions(skip=0), DatasetOptions(start=-1), DatasetOptions(end=0),
                DatasetOptions(photometric="gamma"), DatasetOptions(max_frames=0)):
        with pytest.raises(ConfigError):
            open_dataset(root, bad)


def test_plain_groundtruth_associated_by_time(tmp_path):
    ds = open_dataset(make_tum(tmp_path / "s", n=6, gt="plain"))
    assert ds.ground_truth.valid_mask().tolist() == [True, False, True, False, True, False]
    np.testing.assert_allclose(ds.ground_truth.T_world_cam[2, :3, 3], [0.1, 0.2, -0.05])


def test_groundtruth_sync_row_count_mismatch(tmp_path):
    root = make_tum(tmp_path / "s", n=5)
    lines = (root / "groundtruthSync.txt").read_text().splitlines()
    (root / "groundtruthSync.txt").write_text("\n".join(lines[:4]) + "\n")
    with pytest.raises(InputError, match="has 4 poses but the sequence has 5 frames"):
        open_dataset(root)


def _edit_times(root: Path, line_no: int, new: str | None) -> None:
    lines = (root / "times.txt").read_text().splitlines()
    if new is None:
        del lines[line_no - 1]
    else:
        lines[line_no - 1] = new
    (root / "times.txt").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    ("line", "new", "match", "err_line"),
    [
        (3, "00002 1461161056.1 12 7", "found 4 columns", 3),
        (3, "00002 1461161056.1", "found 2 columns but earlier lines have 3", 3),
        (3, "00002 1461161056.0 12", "timestamps must increase", 3),
        (2, "00001 nan 11", "not finite", 2),
        (2, "00001 abc 11", "not a number", 2),
        (2, "x1 1461161056.05 11", "not an integer", 2),
        (2, "00001 1461161056.05 -3", "exposure must be", 2),
        (6, None, "has 5 timestamps but there are 6 images", None),
    ],
)
def test_malformed_times_txt(tmp_path, line, new, match, err_line):
    root = make_tum(tmp_path / "s", n=6, gt=None)
    _edit_times(root, line, new)
    with pytest.raises(InputError, match=match) as exc:
        open_dataset(root)
    assert exc.value.path.endswith("times.txt") and exc.value.line == err_line


def test_zero_exposure_filled_from_neighbours(tmp_path):
    root = make_tum(tmp_path / "s", n=4, gt=None)
    _edit_times(root, 2, "00001 1461161056.05 0")
    ds = open_dataset(root)
    assert ds.exposures_ms.tolist() == pytest.approx([10.0, 11.0, 12.0, 13.0])


def test_missing_and_empty_inputs(tmp_path):
    with pytest.raises(InputError, match="dataset folder not found"):
        open_dataset(tmp_path / "nothing")
    (tmp_path / "other").mkdir()
    with pytest.raises(InputError, match="unrecognised dataset layout"):
        open_dataset(tmp_path / "other")
    root = make_tum(tmp_path / "s", n=3, gt=None)
    for p in (root / "images").iterdir():
        p.unlink()
    with pytest.raises(InputError, match="image folder is empty"):
        open_dataset(root)
    root = make_tum(tmp_path / "c", n=3, gt=None)
    (root / "camera.txt").unlink()
    with pytest.raises(InputError, match=r"camera\.txt: camera calibration file not found"):
        open_dataset(root)
    root = make_tum(tmp_path / "t", n=3, gt=None)
    (root / "times.txt").unlink()
    with pytest.raises(InputError, match=r"times\.txt: timestamps file not found"):
        open_dataset(root)


def test_image_size_mismatch(tmp_path):
    root = make_tum(tmp_path / "s", n=3, gt=None)
    write_camera_txt(root / "camera.txt", PinholeModel(50.0, 50.0, 31.5, 23.5), (80, 60), "none")
    with pytest.raises(InputError, match="image is 64x48 but the calibration input size is 80x60"):
        open_dataset(root)


def test_corrupt_image_raises_at_that_frame_through_prefetch(tmp_path):
    root = make_tum(tmp_path / "s", n=5, gt=None)
    (root / "images" / "00003.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    ds = open_dataset(root, DatasetOptions(prefetch=2))
    got = []
    with pytest.raises(InputError, match=r"00003\.png: cannot decode image"):
        for rec in ds:
            got.append(rec.index)
    assert got == [0, 1, 2]


def test_early_break_stops_prefetch_thread(tmp_path):
    ds = open_dataset(make_tum(tmp_path / "s", n=8, gt=None), DatasetOptions(prefetch=1))
    it = iter(ds)
    next(it)
    assert any(t.name == "dataset-prefetch" for t in threading.enumerate())
    it.close()  # what a `break` out of a for loop does
    assert not any(t.name == "dataset-prefetch" for t in threading.enumerate())


def test_truncated_and_corrupt_zip(tmp_path):
    root = make_tum(tmp_path / "z", n=4, use_zip=True, gt=None)
    data = (root / "images.zip").read_bytes()
    (root / "images.zip").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"images\.zip: corrupt or truncated zip"):
        open_dataset(root)
    # intact directory but a damaged entry: raised when that frame is read
    root = tmp_path / "z2"
    make_tum(root, n=4, use_zip=True, gt=None)
    data = bytearray((root / "images.zip").read_bytes())
    with zipfile.ZipFile(root / "images.zip") as zf:
        info = zf.getinfo("00002.png")
    start = info.header_offset + 30 + len(info.filename) + 10
    data[start:start + 20] = b"\x00" * 20
    (root / "images.zip").write_bytes(bytes(data))
    ds = open_dataset(root, DatasetOptions(prefetch=0))
    with pytest.raises(InputError, match=r"00002\.png"):
        list(ds)


# ----------------------------------------------------------------------------- ICL-NUIM


def make_icl(root: Path, n: int = 12, gt_start: int = 0) -> tuple[Path, list[np.ndarray]]:
    """TUM-compatible ICL-NUIM: rgb/{i}.png colour 640×480, associations.txt depth-first."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rng = np.random.default_rng(9)
    colour = []
    lines = []
    for i in range(n):
        img = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
        cv2.imwrite(str(root / "rgb" / f"{i}.png"), img)
        colour.append(img)
        lines.append(f"{i} depth/{i}.png {i} rgb/{i}.png")
    (root / "associations.txt").write_text("\n".join(lines) + "\n")
    (root / "livingRoom0.gt.freiburg").write_text(
        _gt_lines(np.arange(gt_start, gt_start + n, dtype=float)))
    return root, colour


@pytest.mark.parametrize("gt_start", [0, 1])
def test_icl_nuim_layout_and_gt_convention(tmp_path, gt_start):
    """Frame k (k-th line of associations.txt) ↔ GT row k, whether GT stamps start at 0 or 1."""
    root, colour = make_icl(tmp_path / "lr_kt0", gt_start=gt_start)
    ds = open_dataset(root, DatasetOptions(start=2, skip=5))
    assert ds.layout == "icl-nuim" and (ds.width, ds.height) == (640, 480)
    np.testing.assert_allclose(ds.K, [[481.2, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]])
    assert ds.indices.tolist() == [2, 7] and ds.timestamps.tolist() == [2.0, 7.0]
    recs = list(ds)
    grey = cv2.cvtColor(colour[7], cv2.COLOR_BGR2GRAY).astype(np.float32)
    np.testing.assert_array_equal(recs[1].image, grey)
    np.testing.assert_allclose(ds.ground_truth.T_world_cam[1, :3, 3], [0.7, 1.4, -0.35])
    np.testing.assert_allclose(ds.ground_truth.timestamps, [2.0, 7.0])


def test_icl_without_lists_uses_numeric_order(tmp_path):
    root, _ = make_icl(tmp_path / "icl", n=12)
    (root / "associations.txt").unlink()
    ds = open_dataset(root, DatasetOptions(start=10, prefetch=0))
    rec = next(iter(ds))
    assert rec.path.endswith("10.png") and rec.timestamp == 10.0  # not "2.png" (alphabetical)


# ----------------------------------------------------------------------------- plain folder

GOOD_YAML = """\
fx: 50.0
fy: 52.0
cx: 31.5
cy: 23.5
width: 64
height: 48
fps: 20
"""


def make_folder(root: Path, yaml_text: str = GOOD_YAML, n: int = 4) -> Path:
    root.mkdir(parents=True)
    for i, img in enumerate(_images(n, seed=11)):
        cv2.imwrite(str(root / f"frame_{i}.png"), img)
    (root / "calibration.yaml").write_text(yaml_text)
    return root


def test_plain_folder(tmp_path):
    ds = open_dataset(make_folder(tmp_path / "mine"))
    assert ds.layout == "folder" and len(ds) == 4
    np.testing.assert_allclose(ds.timestamps, [0.0, 0.05, 0.1, 0.15])
    np.testing.assert_allclose(ds.K, [[50, 0, 31.5], [0, 52, 23.5], [0, 0, 1]])
    assert ds.ground_truth is None and next(iter(ds)).exposure_ms is None


def test_plain_folder_with_distortion_rectifies(tmp_path):
    text = GOOD_YAML + ("distortion:\n  model: radtan\n  coefficients: [-0.1, 0.01, 0, 0]\n"
                        "output_width: 48\noutput_height: 36\n")
    ds = open_dataset(make_folder(tmp_path / "d", text))
    assert ds.camera.output_mode == "crop" and (ds.width, ds.height) == (48, 36)
    assert next(iter(ds)).image.shape == (36, 48)


@pytest.mark.parametrize(
    ("text", "match", "line"),
    [
        (GOOD_YAML + "fz: 3\n", "unknown key 'fz'", 8),
        (GOOD_YAML.replace("cy: 23.5\n", ""), "missing required key", None),
        (GOOD_YAML.replace("fx: 50.0", "fx: fifty"), "fx must be a number", 1),
        (GOOD_YAML.replace("width: 64", "width: 64.5"), "width must be an integer", 5),
        (GOOD_YAML.replace("fy: 52.0", "fy: -1"), "fy must be positive", 2),
        (GOOD_YAML + "distortion:\n  model: spherical\n", "unknown camera model", 8),
        (GOOD_YAML + "distortion:\n  model: fov\n  coefficients: [1, 2]\n", "needs 1", 8),
        (GOOD_YAML + "output: stretch\n", "output must be crop, full or none", 8),
        (GOOD_YAML + "pcalib: missing.txt\n", "pcalib file", 8),
        ("fx: [1\n", "invalid YAML", None),
        ("- 1\n- 2\n", "expected a mapping", None),
    ],
)
def test_malformed_calibration_yaml(tmp_path, text, match, line):
    root = make_folder(tmp_path / "bad", text)
    with pytest.raises(InputError, match=match) as exc:
        open_dataset(root)
    assert exc.value.path.endswith("calibration.yaml")
    if line is not None:
        assert exc.value.line == line


# ----------------------------------------------------------------------------- inspect


def test_inspect_collects_every_problem(tmp_path):
    root = make_tum(tmp_path / "s", n=5)
    _edit_times(root, 5, None)  # count mismatch
    (root / "images" / "00001.png").write_bytes(b"junk")  # corrupt image
    (root / "pcalib.txt").write_text("1 2 3\n")  # short pcalib
    rep = inspect_dataset(root)
    assert not rep.ok and rep.layout == "tum-mono" and rep.frames == 5
    text = "\n".join(rep.problems)
    assert "has 4 timestamps but there are 5 images" in text
    assert "00001.png: cannot decode image" in text
    assert "pcalib.txt:1: expected 256 values, found 3" in text
    assert len(rep.problems) == 3
    out = rep.format()
    assert "3 problem(s)" in out and "Pinhole" in out and "64x48" in out


def test_inspect_ok_report(tmp_path):
    rep = inspect_dataset(make_tum(tmp_path / "s", n=6))
    assert rep.ok, rep.problems
    assert (rep.frames, rep.input_size, rep.output_size) == (6, (W, H), (W, H))
    assert (rep.ground_truth_rows, rep.ground_truth_valid) == (6, 4)
    assert rep.images_checked == 6 and rep.exposures
    assert "status:       OK" in rep.format()
    rep = inspect_dataset(tmp_path / "missing")
    assert not rep.ok and "not found" in rep.problems[0]


def test_photometric_correction_before_rectification(tmp_path):
    """DSO's order: G⁻¹/V on the raw (input-size) image, then the remap to the output K."""
    from flownorm_vo.geometry.camera import RadTanModel

    g, v = gamma_inv_response(2.2), radial_vignette((W, H), 0.5)
    calib = PhotometricCalibration(g, v / v.max())
    images = [calib.apply_forward(np.full((H, W), 20.0), 4.0) for _ in range(2)]
    root = make_tum(tmp_path / "o", images=images, gt=None)
    write_camera_txt(root / "camera.txt",
                     RadTanModel(50.0, 50.0, 31.5, 23.5, -0.1, 0.01, 0.0, 0.0), (W, H),
                     "crop", (48, 36))
    write_pcalib(root / "pcalib.txt", g)
    write_vignette(root / "vignette.png", v)
    ds = open_dataset(root)
    rec = next(iter(ds))
    assert rec.image.shape == (36, 48)
    # a flat scene is flat after correction: t·B = 80 everywhere (quantisation ≈ 1 %)
    assert np.max(np.abs(rec.image - 80.0)) < 2.0
