import time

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


def test_ict_subset(ict_model):
    m = ict_model
    assert m.n_components == 20 and _orthonormal(m)
    assert m.nose_tip == 4857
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
