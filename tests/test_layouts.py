"""Every layout in circulation, written by the tests with the real key names, shapes, dtypes and
units (the geometry is the packaged default face, so that units, winding and landmarks can be
checked against a real face)."""
import pickle
import sys
import types

import h5py
import numpy as np
import pytest
import scipy.io

from pointface.errors import ModelError
from pointface.models import load_model

K, E = 6, 3


@pytest.fixture(scope="module")
def face():
    return load_model("default")


def _ibug68(face):
    """68 vertex indices with pointface's landmarks at their ibug positions (0-based)."""
    from pointface.models.derivatives import IBUG

    idx = np.arange(68) * 7
    for name, i in IBUG.items():
        idx[i] = face.landmarks[name]
    return idx


def _check(model, face, *, expressions=E, tol_mm=0.05, nose_mm=1.0):
    assert model.n_vertices == face.n_vertices and model.n_components == K
    assert np.allclose(model.mean, face.mean, atol=tol_mm)
    assert np.linalg.norm(model.mean[model.nose_tip] - face.mean[face.nose_tip]) < nose_mm
    alpha = np.array([1.0, -2.0, 0.5, 0.0, 1.5, -1.0])
    # the same faces: the fitted model reaches the true instance (coefficients may be re-expressed)
    target = face.instance(alpha)
    coeffs = model.basis.T @ (target - model.mean).ravel() / model.sigma
    assert np.abs(model.instance(coeffs) - target).max() < tol_mm
    assert model.n_expressions == expressions
    g = model.basis.T @ model.basis
    assert np.abs(g - np.eye(len(g))).max() < 1e-4
    normals_ok = not any("winding" in n for n in model.notes) or np.array_equal(model.triangles, face.triangles)
    assert normals_ok


def _face3d_arrays(face):
    n = face.n_vertices
    return {"shapeMU": (face.mean.reshape(-1, 1) * 1000).astype(np.float32),  # BFM's micrometres
            "shapePC": face.basis[:, :K].astype(np.float32),
            "shapeEV": (face.sigma[:K] * 1000).reshape(-1, 1).astype(np.float32),
            "expMU": np.zeros((3 * n, 1), np.float32),
            "expPC": face.expression_basis.astype(np.float32),
            "expEV": (face.expression_sigma * 1000).reshape(-1, 1).astype(np.float32),
            "tri": (face.triangles[:, [0, 2, 1]] + 1).astype(np.float64),  # 1-based, BFM winding
            "kpt_ind": (_ibug68(face) + 1).astype(np.float64)}


def test_face3d_bfm_mat_v5(tmp_path, face):
    scipy.io.savemat(tmp_path / "BFM.mat", {"model": _face3d_arrays(face)})
    model = load_model(tmp_path / "BFM.mat")
    _check(model, face)
    assert model.landmarks["eye_outer_left"] == face.landmarks["eye_outer_left"]
    assert "face3d" in model.name


def _write_v73(path, groups):
    """An HDF5 file with MATLAB 7.3's 512-byte header, matrices stored transposed."""
    with h5py.File(path, "w", userblock_size=512) as f:
        for group, arrays in groups.items():
            target = f.create_group(group) if group else f
            for name, a in arrays.items():
                target[name] = np.asarray(a).T
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Dec 14 2026 HDF5 schema 1.00 ."
    with open(path, "r+b") as f:
        f.write(header.ljust(116, b" ") + b"\0" * 8 + b"\x00\x02" + b"IM")


def test_face3d_bfm_mat_v73(tmp_path, face):
    _write_v73(tmp_path / "BFM73.mat", {"model": _face3d_arrays(face)})
    _check(load_model(tmp_path / "BFM73.mat"), face)


def test_deep3dfacerecon_front_model(tmp_path, face):
    unit = 0.1  # "their own unit": here cm
    scipy.io.savemat(tmp_path / "BFM_model_front.mat", {
        "meanshape": (face.mean.reshape(1, -1) * unit).astype(np.float32),
        "idBase": (face.basis[:, :K] * face.sigma[:K] * unit).astype(np.float32),
        "exBase": (face.expression_basis * face.expression_sigma * unit).astype(np.float32),
        "tri": (face.triangles + 1).astype(np.float64),
        "keypoints": (_ibug68(face) + 1).reshape(1, -1).astype(np.float64)})
    model = load_model(tmp_path / "BFM_model_front.mat")
    _check(model, face, tol_mm=0.1)
    assert any("x10" in n for n in model.notes)  # cm -> mm, found from the face's extent


class _FakeCh:
    """Stands in for chumpy.ch.Ch when the test writes a FLAME-like pickle."""

    def __init__(self, x):
        self.x = x

    def __getstate__(self):
        return {"x": self.x, "_dirty_vars": set()}


def _flame_pickle(path, face, payload=None):
    module = types.ModuleType("chumpy.ch")
    module.Ch = _FakeCh
    _FakeCh.__module__, _FakeCh.__qualname__ = "chumpy.ch", "Ch"
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = types.ModuleType("chumpy"), module
    try:
        n = face.n_vertices
        # FLAME's 400 directions: 300 shape, then 100 expression (here most of them empty)
        dirs = np.zeros((3 * n, 400), np.float32)
        dirs[:, :K] = face.basis[:, :K] * face.sigma[:K] / 1000.0
        dirs[:, 300:300 + E] = face.expression_basis * face.expression_sigma / 1000.0
        data = {"v_template": _FakeCh(face.mean / 1000.0),  # metres
                "shapedirs": _FakeCh(dirs.reshape(n, 3, 400)), "f": face.triangles.astype(np.uint32),
                "posedirs": np.zeros((n, 3, 4)), "kintree_table": np.zeros((2, 5), np.int64)}
        if payload is not None:
            data["extra"] = payload
        path.write_bytes(pickle.dumps(data, protocol=2))
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]
        _FakeCh.__module__, _FakeCh.__qualname__ = __name__, "_FakeCh"


def test_flame_pickle_read_without_chumpy(tmp_path, face):
    _flame_pickle(tmp_path / "generic_model.pkl", face)
    model = load_model(tmp_path / "generic_model.pkl")
    _check(model, face, tol_mm=0.05, nose_mm=5.0)  # FLAME has no landmarks: found geometrically
    assert any("found geometrically" in n for n in model.notes)
    assert any("x1000" in n for n in model.notes)  # metres


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("touch /tmp/pointface-flame-marker",))


def test_a_flame_pickle_that_would_run_code_is_refused(tmp_path, face):
    import os

    marker = "/tmp/pointface-flame-marker"
    if os.path.exists(marker):
        os.unlink(marker)
    _flame_pickle(tmp_path / "evil.pkl", face, payload=_Evil())
    with pytest.raises(ModelError, match="refused to build posix.system|refused to build os.system"):
        load_model(tmp_path / "evil.pkl")
    assert not os.path.exists(marker)


@pytest.mark.parametrize("layout", ["bfm2009", "face3d", "deep3d", "statismo", "flame", "npz"])
def test_every_layout_written_by_export_loads_back_as_the_same_faces(tmp_path, face, layout):
    from pointface.models.export import write_layout

    suffix = {"statismo": ".h5", "flame": ".pkl", "npz": ".npz"}.get(layout, ".mat")
    model = load_model(write_layout(face, tmp_path / f"m{suffix}", layout))
    assert np.allclose(model.mean, face.mean, atol=0.05)
    alpha = np.linspace(-2, 2, face.n_components)
    target = face.instance(alpha)
    coeffs = model.basis.T @ (target - model.mean).ravel() / model.sigma
    assert np.abs(model.instance(coeffs) - target).max() < 0.05
    assert np.linalg.norm(model.mean[model.nose_tip] - face.mean[face.nose_tip]) < 5.0


def test_a_flame_pickle_of_object_arrays_is_refused(tmp_path, face):
    """numpy object arrays (pointers in disguise) are never built: only number arrays."""
    data = {"v_template": np.array([[1, "x", None]], dtype=object), "shapedirs": np.zeros((1, 3, 1)),
            "f": np.zeros((1, 3), np.uint32)}
    (tmp_path / "objects.pkl").write_bytes(pickle.dumps(data, protocol=2))
    with pytest.raises(ModelError, match="numbers only"):
        load_model(tmp_path / "objects.pkl")
