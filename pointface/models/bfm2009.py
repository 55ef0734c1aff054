"""Basel Face Model 2009: `01_MorphableModel.mat` (shapeMU in micrometres, shapeEV as sigmas)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ModelError
from .base import MorphableModel, orthonormalise

# 0-based vertex indices (eos' ibug_to_bfm2009 mapping), see FORMATS.md.
LANDMARKS = {"nose_tip": 8319, "eye_outer_right": 2088, "eye_outer_left": 14472,
             "eye_inner_right": 5959, "eye_inner_left": 10603,
             "mouth_right": 5006, "mouth_left": 11714}
UM_PER_MM = 1000.0
BFM2009_VERTICES = 53490


def load(path: Path) -> MorphableModel:
    import scipy.io

    try:
        data = scipy.io.loadmat(path, variable_names=["shapeMU", "shapePC", "shapeEV", "tl", "segbin"])
    except NotImplementedError:  # MATLAB v7.3 files are HDF5
        data = _load_v73(path)
    except Exception as exc:
        raise ModelError(f"{path}: not a readable MATLAB model file ({exc.__class__.__name__})") from None
    missing = [k for k in ("shapeMU", "shapePC", "shapeEV", "tl") if k not in data]
    if missing:
        raise ModelError(f"{path}: not a BFM 2009 file, missing {', '.join(missing)}")
    mu = np.asarray(data["shapeMU"], dtype=np.float64).ravel()
    pc = np.asarray(data["shapePC"], dtype=np.float64)
    ev = np.asarray(data["shapeEV"], dtype=np.float64).ravel()
    tl = np.asarray(data["tl"])
    if mu.size % 3 or pc.shape[0] != mu.size or pc.shape[1] != ev.size:
        raise ModelError(f"{path}: inconsistent sizes shapeMU {mu.shape}, shapePC {pc.shape}, "
                         f"shapeEV {ev.shape}")
    n = mu.size // 3
    if tl.size == 0:
        raise ModelError(f"{path}: the mesh has no triangles (tl is empty)")
    if tl.ndim != 2 or 3 not in tl.shape:
        raise ModelError(f"{path}: tl has shape {tl.shape}, expected (T, 3)")
    if tl.shape[1] != 3:
        tl = tl.T
    tl = tl.astype(np.int64) - 1  # 1-based in the file
    if tl.min() < 0 or tl.max() >= n:
        raise ModelError(f"{path}: triangle indices outside 1..{n}")
    basis, sigma, note = orthonormalise(pc, ev / UM_PER_MM, str(path))
    regions = {}
    if "segbin" in data and np.asarray(data["segbin"]).shape[0] == n:
        seg = np.asarray(data["segbin"]).astype(bool)
        for i, name in enumerate(["nose", "eyes", "mouth", "rest"][:seg.shape[1]]):
            regions[name] = seg[:, i]
    # The index table belongs to the 53,490-vertex mesh only (conform.py also checks that its
    # nose tip is the face's most prominent point); other meshes get their nose tip from geometry.
    landmarks = dict(LANDMARKS) if n == BFM2009_VERTICES else {}
    return MorphableModel(
        name="BFM 2009", mean=mu.reshape(n, 3) / UM_PER_MM, basis=basis, sigma=sigma,
        # BFM's winding is opposite to OpenGL's front faces: flip it so normals point outward.
        triangles=tl[:, [0, 2, 1]].astype(np.int32), landmarks=landmarks, regions=regions,
        source=str(path), notes=(note,) if note else ())


def _load_v73(path: Path) -> dict:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            # MATLAB writes matrices transposed into HDF5.
            return {k: np.asarray(f[k]).T for k in ("shapeMU", "shapePC", "shapeEV", "tl") if k in f}
    except OSError as exc:
        raise ModelError(f"{path}: not a readable MATLAB v7.3 file ({exc})") from None
