"""Basel Face Model 2017/2019 and other statismo HDF5 files (`/shape/model/...`, mm, variances)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import ModelError
from .base import MorphableModel, orthonormalise

# BFM 2017 bfm_nomouth's nose tip (FORMATS.md); conform.py checks it against the geometry.
BFM2017_NOMOUTH_VERTICES = 53149
BFM2017_NOSE_TIP = 8156

# Names in BFM 2017's landmark metadata that we map onto our own landmark names.
LANDMARK_NAMES = {"center.nose.tip": "nose_tip", "right.eye.corner_outer": "eye_outer_right",
                  "left.eye.corner_outer": "eye_outer_left", "right.eye.corner_inner": "eye_inner_right",
                  "left.eye.corner_inner": "eye_inner_left", "right.lips.corner": "mouth_right",
                  "left.lips.corner": "mouth_left",
                  # not BFM's: the fit's nose anchor (models/base.py), so that a model pointface
                  # writes in this layout fits as it did (export.py)
                  "pointface.nose.anchor": "nose_anchor"}


def load(path: Path) -> MorphableModel:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ModelError(f"{path}: not a readable HDF5 file ({exc})") from None
    with f:
        if "shape/model/mean" not in f:
            raise ModelError(f"{path}: not a statismo model (no /shape/model/mean)")
        try:
            mean, basis, sigma, shape_note = _pca(f, "shape", path)
            cells = np.asarray(f["shape/representer/cells"])
        except KeyError as exc:
            raise ModelError(f"{path}: statismo layout incomplete ({exc})") from None
        n = mean.size // 3
        triangles = cells.T if cells.shape[0] == 3 else cells
        if triangles.size == 0:
            raise ModelError(f"{path}: the mesh has no triangles (/shape/representer/cells is empty)")
        if triangles.max() >= n:
            raise ModelError(f"{path}: triangle indices beyond the {n} vertices")
        expression_basis = expression_sigma = expression_note = None
        if "expression/model/mean" in f:
            e_mean, expression_basis, expression_sigma, expression_note = _pca(f, "expression", path)
            if e_mean.size != mean.size:
                raise ModelError(f"{path}: expression model has {e_mean.size // 3} vertices, "
                                 f"shape has {n}")
            # statismo's expression mean is an offset added to the shape mean.
            mean = mean + e_mean
        mean = mean.reshape(n, 3)
        landmarks = _landmarks(f, mean)
        if not landmarks and n == BFM2017_NOMOUTH_VERTICES:  # the known table, for its mesh only
            landmarks = {"nose_tip": BFM2017_NOSE_TIP}
    names = tuple(f"expression{i:02d}" for i in range(0 if expression_basis is None
                                                       else expression_basis.shape[1]))
    return MorphableModel(name=f"statismo {path.name}", mean=mean, basis=basis, sigma=sigma,
                          triangles=triangles.astype(np.int32), landmarks=landmarks,
                          expression_basis=expression_basis, expression_sigma=expression_sigma,
                          expression_names=names, source=str(path),
                          notes=tuple(n for n in (shape_note, expression_note and
                                                  f"expression {expression_note}") if n))


def _pca(f, group: str, path: Path):
    mean = np.asarray(f[f"{group}/model/mean"], dtype=np.float64).ravel()
    basis = np.asarray(f[f"{group}/model/pcaBasis"], dtype=np.float64)
    variance = np.asarray(f[f"{group}/model/pcaVariance"], dtype=np.float64).ravel()
    if basis.shape != (mean.size, variance.size) or mean.size % 3:
        raise ModelError(f"{path}: /{group} sizes disagree: mean {mean.shape}, pcaBasis "
                         f"{basis.shape}, pcaVariance {variance.shape}")
    if (variance < 0).any():
        raise ModelError(f"{path}: /{group}/model/pcaVariance has negative variances")
    # statismo before 0.9 stored the basis scaled by sqrt(variance) (FORMATS.md)
    version = tuple(int(np.asarray(f[f"version/{k}"])) if f"version/{k}" in f else -1
                    for k in ("majorVersion", "minorVersion"))
    basis, sigma, note = orthonormalise(basis, np.sqrt(variance), str(path),
                                        lengths_are_sigmas=(0, 0) <= version < (0, 9))
    return mean, basis, sigma, note


def _landmarks(f, mean: np.ndarray) -> dict:
    """Named 3-D positions in /metadata/landmarks/json (a list of {"id", "coordinates"}) or
    /metadata/landmarks/text (scalismo's lines "id visible x y z"), snapped to the nearest vertex."""
    def text(key):
        raw = np.asarray(f[key]).ravel()[0]
        return raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)

    points = []
    if "metadata/landmarks/json" in f:
        try:
            items = json.loads(text("metadata/landmarks/json"))
        except ValueError:
            items = []
        points = [(item.get("id", ""), item.get("coordinates")) for item in
                  (items if isinstance(items, list) else []) if isinstance(item, dict)]
    elif "metadata/landmarks/text" in f:
        for line in text("metadata/landmarks/text").splitlines():
            fields = line.split()
            if len(fields) == 5:
                try:
                    points.append((fields[0], [float(v) for v in fields[2:]]))
                except ValueError:
                    continue
    out = {}
    for key, coords in points:
        name = LANDMARK_NAMES.get(key)
        if name and coords is not None and len(coords) == 3 and np.all(np.isfinite(coords)):
            out[name] = int(np.argmin(np.linalg.norm(mean - np.asarray(coords, float), axis=1)))
    return out
