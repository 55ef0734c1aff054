import numpy as np
import pytest
import scipy.io

from pointface.camera import KINECT_V1, backproject
from pointface.depth import DepthMap, check_depth_map, crop_roi, depth_band, load_depth
from pointface.errors import InputError

from conftest import write_png


def test_reads_16bit_png_in_mm(tmp_path, synthetic_scan):
    scan, _ = synthetic_scan
    d = load_depth(write_png(tmp_path / "s.png", scan))
    assert d.shape == (480, 640)
    np.testing.assert_array_equal(d.depth_mm, scan.astype(float))


def test_reads_npy_in_metres(tmp_path, synthetic_scan):
    scan, _ = synthetic_scan
    np.save(tmp_path / "s.npy", scan.astype(np.float32) / 1000.0)
    d = load_depth(tmp_path / "s.npy")
    np.testing.assert_allclose(d.depth_mm, scan, atol=1e-3)


def test_reads_mat_with_one_matrix(tmp_path, synthetic_scan):
    scan, _ = synthetic_scan
    scipy.io.savemat(tmp_path / "s.mat", {"depth": scan.astype(np.float64)})
    assert load_depth(tmp_path / "s.mat").depth_mm.max() == scan.max()
    scipy.io.savemat(tmp_path / "two.mat", {"a": scan.astype(float), "b": scan.astype(float)})
    with pytest.raises(InputError, match="expected one 2-D depth matrix"):
        load_depth(tmp_path / "two.mat")


def test_any_image_size_without_fixed_intrinsics(tmp_path, synthetic_scan):
    from pointface.camera import Intrinsics

    scan, _ = synthetic_scan
    d = load_depth(write_png(tmp_path / "small.png", scan[100:300, 200:500].copy()),
                   Intrinsics(575.8, 575.8, 150, 100))
    assert d.shape == (200, 300) and d.intrinsics.width == 300


@pytest.mark.parametrize("array, message", [
    (np.full((480, 640), 100, np.uint8), "8-bit"),
    (np.zeros((480, 640, 3), np.uint16), "single-channel"),
    (np.full((480, 640), np.nan), "NaN"),
    (np.full((480, 640), -1.0), "negative"),
    (np.zeros((480, 640), np.uint16), "pixels have depth"),
    (np.full((240, 320), 750, np.uint16), "does not match"),
])
def test_bad_depth_refused(array, message):
    with pytest.raises(InputError, match=message):
        check_depth_map(array, source="scan.png", intrinsics=KINECT_V1)


def test_colour_and_8bit_png_refused(tmp_path):
    from PIL import Image

    Image.fromarray(np.zeros((480, 640, 3), np.uint8)).save(tmp_path / "rgb.png")
    Image.fromarray(np.zeros((480, 640), np.uint8)).save(tmp_path / "gray.png")
    with pytest.raises(InputError, match="rgb.png: colour image"):
        load_depth(tmp_path / "rgb.png")
    with pytest.raises(InputError, match="gray.png: 8-bit"):
        load_depth(tmp_path / "gray.png")
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match=r"junk.png: not a readable image \(neither PNG nor"):
        load_depth(tmp_path / "junk.png")
    Image.fromarray(np.full((480, 640), 900, np.uint16)).save(tmp_path / "whole.png")
    (tmp_path / "cut.png").write_bytes((tmp_path / "whole.png").read_bytes()[:200])
    with pytest.raises(InputError, match=r"cut.png: not a readable image \(damaged or cut short: \w"):
        load_depth(tmp_path / "cut.png")
    with pytest.raises(InputError, match="file not found"):
        load_depth(tmp_path / "missing.png")


def test_band_and_empty_band(synthetic_scan):
    scan, _ = synthetic_scan
    d = DepthMap(check_depth_map(scan), KINECT_V1)
    banded = depth_band(d, 700, 800)
    kept = banded.depth_mm[banded.valid]
    assert kept.min() >= 700 and kept.max() <= 800
    with pytest.raises(InputError, match="nothing inside the depth band 300-400 mm"):
        depth_band(d, 300, 400)
    few = d.depth_mm.copy()
    few[:3, :3] = 350.0  # 9 pixels in the band: too few for a face, and said so
    with pytest.raises(InputError, match=r"only 9 pixels \(a face needs \d+\) inside the depth band 300-400 mm"
                                         r" \(most of the scan lies at \d+-\d+ mm"):
        depth_band(d.with_depth(few), 300, 400)


def test_roi_crop_shifts_principal_point(synthetic_scan):
    scan, _ = synthetic_scan
    d = DepthMap(check_depth_map(scan), KINECT_V1)
    c = crop_roi(d, (200, 100, 240, 280))
    assert c.intrinsics.cx == KINECT_V1.cx - 200 and c.intrinsics.cy == KINECT_V1.cy - 100
    # Same pixel, same 3-D point, before and after the crop.
    p_full = backproject(d.intrinsics, np.array([300]), np.array([250]), np.array([d.depth_mm[250, 300]]))
    p_crop = backproject(c.intrinsics, np.array([100]), np.array([150]), np.array([c.depth_mm[150, 100]]))
    np.testing.assert_allclose(p_full, p_crop)
    with pytest.raises(InputError, match="outside the 640x480 image"):
        crop_roi(d, (600, 100, 100, 100))


def test_load_depth_takes_the_sidecar_like_the_cli(tmp_path):
    from click.testing import CliRunner

    from pointface.cli import cli

    CliRunner().invoke(cli, ["synth", str(tmp_path / "s.png"), "--seed", "2",
                             "--intrinsics", "525,525,319.5,239.5"])
    assert (tmp_path / "s.intrinsics.json").exists()
    assert load_depth(tmp_path / "s.png").intrinsics.fx == 525
    assert load_depth(tmp_path / "s.png", KINECT_V1).intrinsics.fx == KINECT_V1.fx
