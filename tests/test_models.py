import time
from dataclasses import replace

import h5py
import numpy as np
import pytest
import scipy.io

from pointface.errors import ModelError
from pointface.models import load_model
from pointface.models.base import MorphableModel

from conftest import STATISMO


def _orthonormal(m: MorphableModel, atol=1e-4):
    g = m.basis.T @ m.basis
    return np.abs(g - np.eye(len(g))).max() < atol


def write_bfm2009(path, n=60, k=4, seed=0):
    """A tiny file in the BFM 2009 layout: micrometres, sigmas, 1-based triangles."""
    rng = np.random.default_rng(seed)
    mean_mm = rng.normal(0, 50, (n, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, k)))
    sigma_mm = np.array([5.0, 3.0, 2.0, 1.0])[:k]
    tl = np.array([[1, 2, 3], [2, 3, 4], [n - 2, n - 1, n]], dtype=np.float64)
    scipy.io.savemat(path, {"shapeMU": (mean_mm.reshape(-1, 1) * 1000).astype(np.float32),
                            "shapePC": q.astype(np.float32),
                            "shapeEV": (sigma_mm * 1000).reshape(-1, 1).astype(np.float32),
                            "tl": tl})
    return mean_mm, q, sigma_mm


def test_bfm2009_layout(tmp_path):
    mean_mm, q, sigma = write_bfm2009(tmp_path / "01_MorphableModel.mat")
    m = load_model(tmp_path / "01_MorphableModel.mat")
    np.testing.assert_allclose(m.mean, mean_mm, atol=1e-2)
    np.testing.assert_allclose(m.sigma, sigma, rtol=1e-5)
    assert m.triangles.min() == 0 and m.triangles.max() == 59  # 1-based in the file
    # instance = shapeMU + shapePC (alpha .* shapeEV), in mm
    alpha = np.array([1.0, -2.0, 0.5, 0.0])
    expected = mean_mm.ravel() + q @ (alpha * sigma)
    np.testing.assert_allclose(m.instance(alpha).ravel(), expected, atol=1e-2)


def test_malformed_models_refused(tmp_path):
    scipy.io.savemat(tmp_path / "bad.mat", {"shapeMU": np.zeros((9, 1))})
    with pytest.raises(ModelError, match="bad.mat: not a BFM 2009 file, missing shapePC"):
        load_model(tmp_path / "bad.mat")
    (tmp_path / "junk.h5").write_bytes(b"junk")
    with pytest.raises(ModelError, match="junk.h5: not a readable HDF5"):
        load_model(tmp_path / "junk.h5")
    with h5py.File(tmp_path / "empty.h5", "w") as f:
        f["x"] = 1
    with pytest.raises(ModelError, match="not a statismo model"):
        load_model(tmp_path / "empty.h5")
    with pytest.raises(ModelError, match="not found"):
        load_model(tmp_path / "none.mat")
    with pytest.raises(ModelError, match="not an ICT-FaceKit folder"):
        load_model(tmp_path)


def test_statismo_written_layout(tmp_path):
    rng = np.random.default_rng(1)
    n, k = 30, 3
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, k)))
    mean = rng.normal(0, 40, 3 * n)
    with h5py.File(tmp_path / "m.h5", "w") as f:
        f["shape/model/mean"] = mean.astype(np.float32)
        f["shape/model/pcaBasis"] = q.astype(np.float32)
        f["shape/model/pcaVariance"] = np.array([16.0, 4.0, 1.0], np.float32)
        f["shape/representer/cells"] = np.array([[0, 1, 2], [1, 2, 3]], np.int32).T
    m = load_model(tmp_path / "m.h5")
    np.testing.assert_allclose(m.sigma, [4.0, 2.0, 1.0])  # variances -> standard deviations
    assert m.triangles.shape == (2, 3) and _orthonormal(m)


@pytest.mark.parametrize("k", [1, 3])
def test_statismo_0_8_scaled_basis_counts_its_sigmas_once_and_0_9_reads_the_formula(tmp_path, k):
    rng = np.random.default_rng(1)
    n = 30
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, k)))
    variance = np.array([16.0, 4.0, 1.0][:k])
    for minor, expected in ((8, np.sqrt(variance)), (9, variance)):
        path = tmp_path / f"m{minor}.h5"
        with h5py.File(path, "w") as f:
            f["shape/model/mean"] = rng.normal(0, 40, 3 * n).astype(np.float32)
            f["shape/model/pcaBasis"] = (q * np.sqrt(variance)).astype(np.float32)  # U sqrt(var)
            f["shape/model/pcaVariance"] = variance.astype(np.float32)
            f["shape/representer/cells"] = np.array([[0, 1, 2], [1, 2, 3]], np.int32).T
            f["version/majorVersion"], f["version/minorVersion"] = 0, minor
        # 0.8: the lengths are the sigmas; 0.9 means mean + basis (alpha sqrt(var)): sigma = var
        np.testing.assert_allclose(load_model(path).sigma, expected, rtol=1e-5)


@pytest.mark.parametrize("name", ["random-l4.h5", "random-momo.h5"])
def test_statismo_fixtures(name):
    if not STATISMO.exists():
        pytest.skip("../shared/models/statismo is absent")
    m = load_model(STATISMO / name)
    assert m.mean.shape[1] == 3 and m.triangles.max() < m.n_vertices
    assert _orthonormal(m, 1e-3) and (m.sigma > 0).all()
    assert m.regions["crop"].any()
    if name == "random-momo.h5":
        assert m.n_expressions == 10
    else:  # its landmarks are scalismo's text lines ("center.nose.tip 1 x y z"), the file's own
        assert {"nose_tip", "eye_outer_left", "mouth_right"} <= set(m.landmarks)
        assert not any("geometrically" in n for n in m.notes)


def test_ict_subset(ict_model):
    m = ict_model
    assert m.n_components == 20 and _orthonormal(m)
    # The tip is the pronasale (the most anterior skin vertex); iBUG 30, 3 mm above it, is
    # what localisation and fitting anchor.
    assert m.nose_tip == 4841 and m.nose_anchor == 4857
    skin = np.unique(m.triangles)
    near = skin[np.linalg.norm(m.mean[skin] - m.mean[4857], axis=1) < 10]
    assert m.mean[m.nose_tip, 2] == m.mean[near, 2].max()
    assert set(m.expression_names) == {"jawOpen", "eyeBlink_L", "eyeBlink_R"}
    # cm -> mm: a head is ~150 mm wide, not 15
    assert 120 < np.ptp(m.mean[:9409, 0]) < 300
    # the crop keeps the face and drops the ears
    assert m.regions["crop"][m.nose_tip] and m.regions["crop"].sum() < 9409


def test_procedural_model_is_deterministic_and_cached(procedural_model):
    from pointface.models import procedural

    again = load_model("procedural")
    assert again.fingerprint == procedural_model.fingerprint
    start = time.perf_counter()
    load_model("procedural")
    assert time.perf_counter() - start < 1.5  # loose: read from the cache, not rebuilt
    fresh = procedural.build()
    np.testing.assert_allclose(fresh.sigma, procedural_model.sigma)
    assert _orthonormal(procedural_model)
    # ears and neck exist, so the crop matters
    assert procedural_model.regions["ears"].any() and not (procedural_model.regions["crop"]
                                                          & procedural_model.regions["ears"]).any()


def _face_in_bfm2009_layout(path, *, unit_per_mm=1000.0, reverse=False, scaled_basis=False):
    """The packaged default face (a real face, 11,248 vertices) written in the BFM 2009 layout:
    a vertex count for which BFM's landmark table (nose tip 8319, ...) is wrong."""
    face = load_model("default")
    k = 8
    tl = face.triangles[:, [0, 2, 1]] if not reverse else face.triangles  # BFM winds the other way
    pc = face.basis[:, :k] * (face.sigma[:k] if scaled_basis else 1.0)
    scipy.io.savemat(path, {"shapeMU": (face.mean.reshape(-1, 1) * unit_per_mm).astype(np.float32),
                            "shapePC": pc.astype(np.float32),
                            "shapeEV": (face.sigma[:k] * 1000).reshape(-1, 1).astype(np.float32),
                            "tl": (tl + 1).astype(np.float64)})
    return face


def test_a_derivative_in_the_bfm_layout_gets_its_own_landmarks_units_and_winding(tmp_path):
    face = _face_in_bfm2009_layout(tmp_path / "mm.mat", unit_per_mm=1.0, reverse=True)
    model = load_model(tmp_path / "mm.mat")
    notes = " ".join(model.notes)
    assert "units" in notes and "x1000" in notes  # millimetres where BFM has micrometres
    assert "winding" in notes
    assert "found geometrically" in notes  # BFM's table (nose tip 8319) is not for this mesh
    assert np.linalg.norm(model.mean[model.nose_tip] - face.mean[face.nose_tip]) < 10
    assert np.allclose(model.mean, face.mean, atol=0.01)
    assert np.array_equal(model.triangles, face.triangles)  # flipped back to face outward
    assert model.regions["crop"].sum() > 3000  # the crop follows the right nose tip


def test_a_landmark_table_of_another_mesh_is_dropped(tmp_path):
    from pointface.models.conform import conform

    face = load_model("default")
    wrong = replace(face, landmarks={"nose_tip": 8319, "eye_outer_left": 5})
    model = conform(wrong, "test")
    assert model.landmarks == face.landmarks  # carried over from the reference face: the same face
    assert any("dropped" in n for n in model.notes)


def test_landmarks_carried_over_to_another_face_model():
    """The procedural model's faces are not ICT's: landmarks carried over by ICP land within
    10 mm of the procedural model's own."""
    from pointface.models.conform import geometric_nose_tip, transfer_landmarks

    other = load_model("procedural")
    found = transfer_landmarks(other.mean, geometric_nose_tip(other.mean))
    assert set(found) == set(other.landmarks) | {"nose_anchor"}  # the reference's anchor too
    for name in other.landmarks:
        assert np.linalg.norm(other.mean[found[name]] - other.mean[other.landmarks[name]]) < 10, name


def test_forcing_a_layout(tmp_path):
    face = load_model("default")
    np.savez(tmp_path / "model.bin", mean=face.mean, basis=face.basis, sigma=face.sigma,
             triangles=face.triangles, landmark_names=np.array(["nose_tip"]),
             landmark_index=np.array([face.nose_tip]))
    (tmp_path / "model.bin.npz").rename(tmp_path / "model.weights")
    with pytest.raises(ModelError, match="unknown model layout"):
        load_model(tmp_path / "model.weights")
    assert load_model(tmp_path / "model.weights", layout="npz").n_vertices == face.n_vertices
    with pytest.raises(ModelError, match="choose one of"):
        load_model(tmp_path / "model.weights", layout="nonsense")


def test_a_scaled_basis_is_reexpressed_and_the_override_wins(tmp_path):
    import json

    from click.testing import CliRunner

    from pointface.cli import cli

    face = _face_in_bfm2009_layout(tmp_path / "scaled.mat", scaled_basis=True)
    model = load_model(tmp_path / "scaled.mat")
    assert _orthonormal(model)
    mixed = face.basis[:, :4] @ np.array([[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.2], [0, 0, 0, 1]])
    np.savez(tmp_path / "mixed.npz", mean=face.mean, basis=mixed, sigma=face.sigma[:4],
             triangles=face.triangles, landmark_names=np.array(["nose_tip"]),
             landmark_index=np.array([face.nose_tip]))
    mixed_model = load_model(tmp_path / "mixed.npz")
    assert _orthonormal(mixed_model) and any("re-expressed" in n for n in mixed_model.notes)
    span = mixed * face.sigma[:4]  # the same space of faces
    residual = span - mixed_model.basis @ (mixed_model.basis.T @ span)
    assert np.abs(residual).max() < 1e-6
    (tmp_path / "marks.json").write_text(json.dumps({"nose_tip": int(face.nose_tip), "eye_inner_left": 5}))
    again = load_model(tmp_path / "scaled.mat", landmarks=tmp_path / "marks.json")
    assert again.landmarks == {"nose_tip": face.nose_tip, "eye_inner_left": 5}
    (tmp_path / "bad.json").write_text(json.dumps({"nose_tip": 10 ** 7}))
    with pytest.raises(ModelError, match="not a vertex index"):
        load_model(tmp_path / "scaled.mat", landmarks=tmp_path / "bad.json")
    out = CliRunner().invoke(cli, ["model", "info", str(tmp_path / "scaled.mat")])
    assert out.exit_code == 0 and "corrections" in out.output


def test_a_basis_carrying_the_standard_deviations_beside_unit_ones_keeps_its_variation(tmp_path):
    """BFM's formula is mean + shapePC (alpha .* shapeEV): a file whose shapePC columns carry the
    scale, with shapeEV all 1, is the same model; its column lengths are its sigmas."""
    face = load_model("default")
    k = 8
    scipy.io.savemat(tmp_path / "scaled.mat", {
        "shapeMU": (face.mean.reshape(-1, 1) * 1000).astype(np.float32),
        "shapePC": (face.basis[:, :k] * face.sigma[:k] * 1000).astype(np.float32),
        "shapeEV": np.ones((k, 1), np.float32),
        "tl": (face.triangles[:, [0, 2, 1]] + 1).astype(np.float64)})
    model = load_model(tmp_path / "scaled.mat")
    np.testing.assert_allclose(model.sigma, face.sigma[:k], rtol=1e-3)
    assert _orthonormal(model, 1e-3) and any("not of unit length" in n for n in model.notes)


def test_a_model_that_cannot_fit_a_face_is_refused_by_fit_but_still_described(tmp_path):
    from pointface.fitting import fit
    from pointface.models.export import write_layout
    from pointface.synth import synthesize

    face = load_model("default")
    scan, _ = synthesize(face, rng=np.random.default_rng(0))
    from pointface.camera import KINECT_V1
    from pointface.depth import DepthMap, check_depth_map

    depth = DepthMap(check_depth_map(scan), KINECT_V1)
    tiny = write_layout(replace(face, mean=face.mean * 0.02, sigma=face.sigma * 0.02),
                        tmp_path / "tiny.npz", "npz")
    still = write_layout(replace(face, sigma=face.sigma * 1e-7), tmp_path / "still.npz", "npz")
    for path, message in ((tiny, "size in no unit"), (still, "no component moves a vertex")):
        model = load_model(path)  # loads (`pointface model info` shows it, with the note)
        with pytest.raises(ModelError, match=message):
            fit(depth, model)


def test_a_batch_with_a_model_no_face_fits_leaves_no_file(tmp_path):
    from click.testing import CliRunner

    from pointface.cli import cli
    from pointface.models.export import write_layout

    face = load_model("default")
    tiny = write_layout(replace(face, mean=face.mean * 0.02, sigma=face.sigma * 0.02), tmp_path / "tiny.npz", "npz")
    scans = [str(tmp_path / f"s{i}.png") for i in range(2)]
    for i, scan in enumerate(scans):
        CliRunner().invoke(cli, ["synth", scan, "--seed", str(i)])
    before = set(tmp_path.iterdir())
    out = CliRunner().invoke(cli, ["fit", *scans, "--table", str(tmp_path / "t.csv"), "--model", str(tiny)])
    assert out.exit_code == 2 and "size in no unit" in out.output and out.output.count("\n") == 1
    assert set(tmp_path.iterdir()) == before  # no table, no journal
