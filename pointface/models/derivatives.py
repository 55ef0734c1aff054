"""The BFM 2009 derivatives in circulation, and FLAME.

- face3d / 3DDFA `BFM.mat`: a `model` struct with shapeMU (3N, 1), shapePC (3N, K), shapeEV (K, 1)
  standard deviations, expMU, expPC, expEV (the expression PCA), tri (T, 3) and kpt_ind (68,)
  1-based (the ibug 68 points); 53,215 vertices; BFM's unit and winding.
- Deep3DFaceRecon `BFM_model_front.mat`: meanshape (1, 3N), idBase (3N, 80) and exBase (3N, 64)
  already multiplied by their standard deviations, in the file's own unit, tri (T, 3) and
  keypoints (1, 68) 1-based; 35,709 vertices.
- FLAME 2020 / 2023 (`generic_model.pkl`, `flame2023.pkl`): a pickle of a dict with v_template
  (5023, 3) metres, shapedirs (5023, 3, 400: 300 shape then 100 expression directions), f (9976, 3)
  0-based, and more. The file holds chumpy objects; it is read by a restricted unpickler that
  builds only number arrays (rebuilt here from their checked bytes) and inert stand-ins for
  chumpy's classes and sparse matrices (their stored state), and refuses every other class: a pickle is a program, and this one is only
  allowed to describe arrays. Identity comes from the shape directions; the expression
  directions are kept apart as for BFM 2017.

Units, the scaled bases and the winding are corrected afterwards by conform.py like for every
layout (each noted); MATLAB v5 and v7.3 (HDF5) files are both read.
"""
from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from ..errors import ModelError
from .base import MorphableModel

# ibug 68-point indices (0-based) of the landmarks pointface names ("right" = the subject's right)
IBUG = {"nose_tip": 30, "eye_outer_right": 36, "eye_inner_right": 39, "eye_inner_left": 42,
        "eye_outer_left": 45, "mouth_right": 48, "mouth_left": 54}


def mat_variables(path: Path) -> set:
    """The top-level variable names of a MATLAB file (v5 or v7.3)."""
    import scipy.io

    try:
        return {name for name, _, _ in scipy.io.whosmat(path)}
    except NotImplementedError:  # v7.3 is HDF5
        import h5py

        with h5py.File(path, "r") as f:
            return set(f.keys())
    except Exception as exc:  # scipy raises several unrelated types for a bad file
        raise ModelError(f"{path}: not a readable MATLAB model file ({exc.__class__.__name__})") from None


def _read(path: Path, names, struct: str | None = None) -> dict:
    """Arrays `names` (from inside `struct` when given) of a v5 or v7.3 MATLAB file."""
    import scipy.io

    try:
        data = scipy.io.loadmat(path)
        if struct is not None:
            record = data[struct][0, 0]
            return {n: np.asarray(record[n]) for n in names if n in record.dtype.names}
        return {n: np.asarray(data[n]) for n in names if n in data}
    except NotImplementedError:
        import h5py

        with h5py.File(path, "r") as f:
            group = f[struct] if struct is not None else f
            return {n: np.asarray(group[n]).T for n in names if n in group}  # MATLAB stores transposed


def _landmarks_68(indices, n: int, one_based: bool) -> dict:
    idx = np.asarray(indices).ravel().astype(np.int64) - (1 if one_based else 0)
    if len(idx) != 68 or idx.min() < 0 or idx.max() >= n:
        return {}
    return {name: int(idx[i]) for name, i in IBUG.items()}


def _triangles(tri, n: int, path: Path, one_based: bool) -> np.ndarray:
    tri = np.asarray(tri)
    if tri.ndim != 2 or 3 not in tri.shape or tri.size == 0:
        raise ModelError(f"{path}: triangles of shape {tri.shape}, expected (T, 3)")
    if tri.shape[1] != 3:
        tri = tri.T
    tri = tri.astype(np.int64) - (1 if one_based else 0)
    if tri.min() < 0 or tri.max() >= n:
        raise ModelError(f"{path}: triangle indices outside the {n} vertices")
    return tri.astype(np.int32)


def _basis(columns: np.ndarray, sigma: np.ndarray | None):
    """(basis, sigma): unit columns; without sigma the columns' norms are the sigmas (a basis
    already multiplied by its standard deviations)."""
    norms = np.linalg.norm(columns, axis=0)
    keep = norms > 0
    columns, norms = columns[:, keep], norms[keep]
    if sigma is None:
        return columns / norms, norms
    sigma = np.asarray(sigma, float).ravel()[keep]
    return columns / norms, sigma * (norms if not np.allclose(norms, 1, atol=1e-3) else 1.0)


def load_face3d(path: Path) -> MorphableModel:
    names = ("shapeMU", "shapePC", "shapeEV", "expMU", "expPC", "expEV", "tri", "kpt_ind")
    d = _read(path, names, struct="model")
    missing = [k for k in ("shapeMU", "shapePC", "shapeEV", "tri") if k not in d]
    if missing:
        raise ModelError(f"{path}: a face3d BFM.mat needs model.{', model.'.join(missing)}")
    mu = d["shapeMU"].astype(np.float64).ravel()
    if "expMU" in d:
        mu = mu + d["expMU"].astype(np.float64).ravel()  # face3d's neutral face is shapeMU + expMU
    n = mu.size // 3
    pc = d["shapePC"].astype(np.float64)
    if mu.size % 3 or pc.shape[0] != mu.size:
        raise ModelError(f"{path}: shapeMU {d['shapeMU'].shape} and shapePC {pc.shape} do not match")
    basis, sigma = _basis(pc, d["shapeEV"])
    expression = {}
    if "expPC" in d and "expEV" in d and d["expPC"].shape[0] == mu.size:
        e_basis, e_sigma = _basis(d["expPC"].astype(np.float64), d["expEV"])
        expression = {"expression_basis": e_basis, "expression_sigma": e_sigma,
                      "expression_names": tuple(f"exp{i + 1}" for i in range(e_basis.shape[1]))}
    tri = _triangles(d["tri"], n, path, one_based=True)
    return MorphableModel(name="BFM (face3d / 3DDFA layout)", mean=mu.reshape(n, 3), basis=basis,
                          sigma=sigma, triangles=tri[:, [0, 2, 1]],  # BFM's winding, flipped
                          landmarks=_landmarks_68(d.get("kpt_ind", []), n, one_based=True),
                          source=str(path), **expression)


def load_deep3d(path: Path) -> MorphableModel:
    d = _read(path, ("meanshape", "idBase", "exBase", "tri", "keypoints"))
    missing = [k for k in ("meanshape", "idBase", "tri") if k not in d]
    if missing:
        raise ModelError(f"{path}: a Deep3DFaceRecon BFM_model_front.mat needs {', '.join(missing)}")
    mu = d["meanshape"].astype(np.float64).ravel()
    n = mu.size // 3
    if mu.size % 3 or d["idBase"].shape[0] != mu.size:
        raise ModelError(f"{path}: meanshape {d['meanshape'].shape} and idBase {d['idBase'].shape} do not match")
    basis, sigma = _basis(d["idBase"].astype(np.float64), None)  # already x sigma
    expression = {}
    if "exBase" in d and d["exBase"].shape[0] == mu.size:
        e_basis, e_sigma = _basis(d["exBase"].astype(np.float64), None)
        expression = {"expression_basis": e_basis, "expression_sigma": e_sigma,
                      "expression_names": tuple(f"exp{i + 1}" for i in range(e_basis.shape[1]))}
    tri = _triangles(d["tri"], n, path, one_based=True)
    return MorphableModel(name="BFM (Deep3DFaceRecon front face)", mean=mu.reshape(n, 3), basis=basis,
                          sigma=sigma, triangles=tri, source=str(path),
                          landmarks=_landmarks_68(d.get("keypoints", []), n, one_based=True),
                          **expression)


# ---- FLAME: a pickle, read by an unpickler that may only build arrays -------------------------

class _Inert:
    """What a chumpy object (or a sparse matrix) becomes: its pickled state, nothing that runs."""

    def __init__(self, *args, **kwargs):
        self.state = {}

    def __setstate__(self, state):
        self.state = state if isinstance(state, dict) else {"x": state}

    def array(self):
        for key in ("x", "a", "r"):
            value = self.state.get(key)
            if isinstance(value, _ArraySpec):
                return value.array
            if isinstance(value, np.ndarray):
                return value
        raise ModelError("an object of the pickle (chumpy or sparse) holds no plain array where one is needed")


class _DtypeSpec:
    """numpy.dtype as a pickle rebuilds it, reduced to what a number array needs: the type code
    and the byte order. Nothing of the pickled state reaches numpy (a forged dtype state can make
    numpy read raw bytes as object pointers)."""

    def __init__(self, code=None, *_):
        self.code, self.order = code, None

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) > 1 and state[1] in ("<", ">", "|", "="):
            self.order = state[1]

    def dtype(self) -> np.dtype:
        code = self.code.decode("latin1") if isinstance(self.code, bytes) else self.code
        if not isinstance(code, str):
            raise pickle.UnpicklingError("a dtype that is not a type code")
        dtype = np.dtype(code)
        if dtype.kind not in "biufc" or dtype.fields is not None:
            raise pickle.UnpicklingError(f"refused to build an array of {dtype} (numbers only)")
        return dtype.newbyteorder(self.order) if self.order in ("<", ">") else dtype


class _ArraySpec:
    """numpy.ndarray as a pickle rebuilds it (_reconstruct, then the state (version, shape,
    dtype, fortran order, raw bytes)): the array is built here from the bytes, after checking
    that the shape and the type account for exactly those bytes."""

    def __init__(self, *_):
        self.array = None

    def __setstate__(self, state):
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise pickle.UnpicklingError("not an array's state")
        shape, dtype, fortran, raw = state[-4:]
        if not isinstance(dtype, _DtypeSpec) or not isinstance(shape, tuple) or \
                not all(isinstance(d, int) and d >= 0 for d in shape):
            raise pickle.UnpicklingError("not a number array's state")
        dt = dtype.dtype()  # first: an object array's state is a list of objects, not bytes
        if isinstance(raw, str):
            raw = raw.encode("latin1")  # a Python 2 pickle read with encoding="latin1"
        if not isinstance(raw, (bytes, bytearray)):
            raise pickle.UnpicklingError("an array without its bytes")
        if int(np.prod(shape, dtype=np.float64)) * dt.itemsize != len(raw):
            raise pickle.UnpicklingError(f"an array of shape {shape} and type {dt} that does not "
                                         f"match its {len(raw)} bytes")
        self.array = np.frombuffer(bytes(raw), dtype=dt).reshape(shape, order="F" if fortran else "C")


def _reconstruct(*_):
    return _ArraySpec()


def _scalar(dtype, raw=b""):
    if not isinstance(dtype, _DtypeSpec):
        raise pickle.UnpicklingError("a scalar of an unknown type")
    raw = raw.encode("latin1") if isinstance(raw, str) else raw
    dt = dtype.dtype()
    if not isinstance(raw, (bytes, bytearray)) or len(raw) != dt.itemsize:
        raise pickle.UnpicklingError("a scalar without its bytes")
    return np.frombuffer(bytes(raw), dtype=dt)[0]


# What a FLAME pickle may build. Arrays and their types are rebuilt by the stand-ins above, never
# by numpy's own unpickling; chumpy objects and sparse matrices become inert states; copyreg and
# object are what protocol 2 uses to make those; bytes come through _codecs.encode.
_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy", "ndarray"): _ArraySpec, ("numpy", "dtype"): _DtypeSpec,
    ("numpy.core.multiarray", "scalar"): _scalar, ("numpy._core.multiarray", "scalar"): _scalar,
}
_PLAIN = {("copy_reg", "_reconstructor"), ("copyreg", "_reconstructor"), ("__builtin__", "object"),
          ("builtins", "object"), ("builtins", "set"), ("__builtin__", "set"),
          ("builtins", "bytes"), ("__builtin__", "bytes"), ("_codecs", "encode")}


class _ArraysOnly(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if (module, name) in _PLAIN:
            import importlib

            module = {"__builtin__": "builtins", "copy_reg": "copyreg"}.get(module, module)
            return getattr(importlib.import_module(module), name)
        if module.split(".")[0] in ("chumpy", "scipy"):  # chumpy objects; scipy.sparse matrices
            return _Inert
        raise pickle.UnpicklingError(f"refused to build {module}.{name}")


def _as_array(value) -> np.ndarray:
    if isinstance(value, _Inert):
        return np.asarray(value.array())
    if isinstance(value, _ArraySpec):
        if value.array is None:
            raise ModelError("an array without its state")
        return value.array
    if isinstance(value, (list, tuple)):
        return np.asarray([_as_array(v) for v in value])
    return np.asarray(value)


def load_flame(path: Path, shape_components: int = 300) -> MorphableModel:
    try:
        with open(path, "rb") as f:
            data = _ArraysOnly(f, encoding="latin1").load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, TypeError,
            ValueError, MemoryError, RecursionError) as exc:
        raise ModelError(f"{path}: not a FLAME model pickle pointface reads ({exc})") from None
    if not isinstance(data, dict) or not {"v_template", "shapedirs", "f"} <= set(data):
        raise ModelError(f"{path}: not a FLAME model (needs v_template, shapedirs, f)")
    try:
        template = _as_array(data["v_template"]).astype(np.float64)
        dirs = _as_array(data["shapedirs"]).astype(np.float64)
        faces = _as_array(data["f"])
    except ModelError as exc:
        raise ModelError(f"{path}: {exc}") from None
    if dirs.ndim != 3:
        raise ModelError(f"{path}: shapedirs of shape {dirs.shape}, expected (vertices, 3, directions)")
    if template.ndim != 2 or template.shape[1] != 3 or dirs.shape[:2] != template.shape:
        raise ModelError(f"{path}: v_template {template.shape} and shapedirs {dirs.shape} do not match")
    n = len(template)
    k = min(shape_components, dirs.shape[2])
    flat = dirs.reshape(3 * n, -1)  # (n, 3, d) -> x,y,z interleaved per vertex
    basis, sigma = _basis(flat[:, :k], None)  # FLAME's directions carry their scale
    expression = {}
    if dirs.shape[2] > k:
        e_basis, e_sigma = _basis(flat[:, k:], None)
        expression = {"expression_basis": e_basis, "expression_sigma": e_sigma,
                      "expression_names": tuple(f"exp{i + 1}" for i in range(e_basis.shape[1]))}
    tri = _triangles(faces, n, path, one_based=False)
    return MorphableModel(name=f"FLAME ({Path(path).name})", mean=template, basis=basis, sigma=sigma,
                          triangles=tri, source=str(path), **expression)
