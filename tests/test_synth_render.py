import numpy as np

from pointface.camera import KINECT_V1
from pointface.render import render_depth_image
from pointface.synth import SensorModel, axial_noise_mm, quantise_disparity, synthesize


def test_render_gives_z_depth():
    # A square plane at z = 750 mm in front of the camera.
    v = np.array([[-600, -600, 750], [600, -600, 750], [600, 600, 750], [-600, 600, 750]], float)
    t = np.array([[0, 1, 2], [0, 2, 3]])
    depth = render_depth_image(v, t, KINECT_V1, (480, 640))
    np.testing.assert_allclose(depth[240, 320], 750, atol=1e-3)
    np.testing.assert_allclose(depth[10, 10], 750, atol=1e-3)  # z, not ray length


def test_noise_model_matches_literature():
    assert abs(axial_noise_mm(800) - 1.504) < 0.01
    step = quantise_disparity(np.array([750.0])) - quantise_disparity(np.array([750.0 + 1.8]))
    assert abs(step[0]) < 2.5


def test_synth_truth_and_sensor(procedural_model):
    scan, truth = synthesize(procedural_model, rng=np.random.default_rng(3))
    assert scan.dtype == np.uint16 and scan.shape == (480, 640)
    assert {"shape_coefficients", "pose", "landmarks_px", "model"} <= set(truth)
    clean, _ = synthesize(procedural_model, rng=np.random.default_rng(3),
                          sensor=SensorModel(False, False, False, True))
    both = (scan > 0) & (clean > 0) & (clean < 1000)
    diff = scan[both].astype(float) - clean[both]
    assert 0.8 < diff.std() < 4.0          # about the Kinect's 1.5 mm at 0.75 m
    assert (clean[(clean > 0) & (clean < 1000)] > 0).sum() > (scan[(scan > 0) & (scan < 1000)] > 0).sum()  # holes


def test_same_seed_same_scan(procedural_model):
    a, _ = synthesize(procedural_model, rng=np.random.default_rng(5))
    b, _ = synthesize(procedural_model, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)


def test_vertex_normals_are_the_area_weighted_sums_of_the_triangles_cross_products(procedural_model):
    """VertexNormals writes the cross product out (it runs every Gauss-Newton iteration): the
    same numbers as np.cross summed per vertex, to the bit; a flat patch faces along its axis."""
    from scipy.sparse import coo_matrix

    from pointface.mesh import VertexNormals

    rng = np.random.default_rng(5)
    x = procedural_model.mean + rng.normal(0.0, 0.5, procedural_model.mean.shape)
    tri = procedural_model.triangles
    corners = x[tri]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    summed = coo_matrix((np.ones(3 * len(tri)), (tri.T.ravel(), np.tile(np.arange(len(tri)), 3))),
                        shape=(len(x), len(tri))).tocsr() @ cross
    expected = summed / np.maximum(np.linalg.norm(summed, axis=1, keepdims=True), 1e-12)
    assert np.array_equal(VertexNormals(tri, len(x))(x), expected)
    flat = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [0.0, 1.0, 5.0], [1.0, 1.0, 5.0]])
    n = VertexNormals(np.array([[0, 1, 2], [1, 3, 2]]), 4)(flat)
    np.testing.assert_allclose(n, np.tile([0.0, 0.0, 1.0], (4, 1)))
