"""Point clouds in: organised PCD (the real Kinect v1 frame), unorganised PLY, Open3D objects;
and depth PNGs in other units."""
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import SHARED, write_png
from pointface.camera import KINECT_V1, backproject
from pointface.cli import cli
from pointface.depth import load_depth

PCL = SHARED / "data" / "pcl-person-kinect1"


def test_the_real_organised_pcd_is_its_own_depth_map_and_camera():
    if not PCL.exists():
        pytest.skip("../shared/data/pcl-person-kinect1 is absent")
    cloud = load_depth(PCL / "person.pcd")
    image = load_depth(PCL / "person_depth_mm.png")
    assert cloud.depth_mm.shape == (480, 640)
    assert np.abs(cloud.depth_mm - image.depth_mm).max() < 0.01
    assert abs(cloud.intrinsics.fx - 525.0) < 0.1 and abs(cloud.intrinsics.cx - 319.5) < 0.1
    out = CliRunner().invoke(cli, ["fit", str(PCL / "person.pcd")])
    assert "estimated from the organised point cloud" in out.output


def _cloud_of(scan):
    v, u = np.nonzero(scan)
    return backproject(KINECT_V1, u, v, scan[v, u].astype(float)) / 1000.0  # metres, like PCL


def test_an_unorganised_ply_fits_like_the_depth_image(tmp_path, synthetic_scan):
    import open3d as o3d

    scan, _ = synthetic_scan
    points = _cloud_of(scan)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[np.random.default_rng(0).permutation(len(points))]))
    o3d.io.write_point_cloud(str(tmp_path / "scan.ply"), cloud)
    from_ply = load_depth(tmp_path / "scan.ply", KINECT_V1)
    valid = scan > 0
    assert np.mean(from_ply.depth_mm[valid] > 0) > 0.99
    assert np.abs(from_ply.depth_mm[valid] - scan[valid]).max() < 1.0  # float32 metres round trip

    from pointface.pointcloud import from_open3d

    again = from_open3d(cloud)
    assert np.array_equal(again.depth_mm > 0, from_ply.depth_mm > 0)


def test_an_rgbd_image_and_a_bad_object():
    import open3d as o3d

    from pointface.errors import InputError
    from pointface.pointcloud import from_open3d

    depth = np.zeros((480, 640), np.float32)
    depth[100:300, 200:400] = 0.75  # metres, as Open3D keeps them
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.zeros((480, 640, 3), np.uint8)), o3d.geometry.Image(depth * 1000),
        depth_scale=1000.0, convert_rgb_to_intensity=False)
    frame = from_open3d(rgbd)
    assert frame.depth_mm.max() == pytest.approx(750.0)
    with pytest.raises(InputError, match="expected an Open3D PointCloud"):
        from_open3d("scan.png")


def test_depth_scale_reads_pngs_in_other_units(tmp_path, synthetic_scan):
    scan, _ = synthetic_scan
    tum = write_png(tmp_path / "tum.png", (scan.astype(np.uint32) * 5).clip(0, 65535).astype(np.uint16))
    frame = load_depth(tum, KINECT_V1, depth_scale=5000)
    assert np.allclose(frame.depth_mm, scan)
    out = CliRunner().invoke(cli, ["fit", str(tum), "--depth-scale", "0"])
    assert out.exit_code == 2


def test_open3d_geometry_out_and_library_defaults_match_the_cli(synthetic_scan, procedural_model):
    from pointface import FitOptions, fit, fitted_triangle_mesh
    from pointface.depth import DepthMap

    scan, _ = synthetic_scan
    frame = DepthMap(scan.astype(float), KINECT_V1)
    assert len(frame.to_open3d().points) == int((scan > 0).sum())
    result = fit(frame, procedural_model, FitOptions())
    assert len(result.shape_coefficients) == 20  # the CLI's default for gauss-newton
    mesh = fitted_triangle_mesh(result, procedural_model)
    assert len(result.to_open3d(procedural_model).triangles) == len(mesh.triangles)
    assert len(mesh.vertices) == procedural_model.n_vertices and mesh.has_vertex_normals()


def test_a_fit_without_a_face_has_no_mesh_to_give(procedural_model):
    from pointface import fit
    from pointface.depth import DepthMap
    from pointface.errors import FitFailed

    wall = DepthMap(np.full((480, 640), 900.0), KINECT_V1)
    result = fit(wall, procedural_model)
    assert result.status == "no-face"
    with pytest.raises(FitFailed, match="no fitted face"):
        result.to_open3d(procedural_model)


def test_a_cloud_file_cut_short_is_bad_input_not_half_a_face(tmp_path, synthetic_scan):
    """Open3D reads a truncated PLY or PCD with the missing points at the origin and only warns."""
    from pointface.errors import InputError
    from pointface.open3d_module import open3d

    o3d = open3d()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_cloud_of(synthetic_scan[0])))
    for name, ascii_ in (("whole.ply", False), ("whole.pcd", True)):
        o3d.io.write_point_cloud(str(tmp_path / name), cloud, write_ascii=ascii_)
        data = (tmp_path / name).read_bytes()
        cut = tmp_path / f"cut{name[5:]}"
        cut.write_bytes(data[:len(data) // 2])
        load_depth(tmp_path / name)  # the whole file reads
        with pytest.raises(InputError, match=f"{cut}: cut short or damaged"):
            load_depth(cut)


def test_a_camera_is_estimated_for_a_cloud_given_twice_and_an_off_axis_cloud_is_named(synthetic_scan):
    from pointface.errors import InputError
    from pointface.pointcloud import cloud_camera

    points = _cloud_of(synthetic_scan[0]) * 1000.0
    sparse = points[::4]  # sparser than the Kinect v1 preset: a camera from the spacing
    once, source = cloud_camera(sparse, None)
    assert "spacing" in source
    twice, _ = cloud_camera(np.concatenate([sparse, sparse]), None)  # written twice, or merged
    assert twice.fx == pytest.approx(once.fx, rel=0.02)
    with pytest.raises(InputError, match="of the cloud's points fall outside the 640x480 image"):
        cloud_camera(points + [1500.0, 0.0, 0.0], None)
