"""Write a model in another layout, as that layout's own tools write it (key names, shapes, dtypes,
units, index base, winding): for the layout benchmark, the tests, and users who move a model
between tools. Only the shape (and expression) model is written; colour is not modelled here."""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np

from .derivatives import IBUG
from .statismo import LANDMARK_NAMES as STATISMO_NAMES

LAYOUTS = ("bfm2009", "face3d", "deep3d", "statismo", "flame", "npz")


def _ibug68(model) -> np.ndarray:
    """iBUG's 68 points; point 30 is the nose anchor where the model has one (ICT's own point
    30, which the loaders of these layouts read back as both tip and anchor)."""
    idx = (np.arange(68) * 7) % model.n_vertices
    for name, i in IBUG.items():
        if name in model.landmarks:
            idx[i] = model.landmarks[name]
    idx[IBUG["nose_tip"]] = model.nose_anchor
    return idx


def write_layout(model, path, layout: str) -> Path:
    """Write `model` to `path` in `layout` (one of LAYOUTS); returns the path."""
    import scipy.io

    path = Path(path)
    n, k = model.n_vertices, model.n_components
    mean_mm = model.mean.astype(np.float32)
    if layout == "bfm2009":  # micrometres, sigmas, 1-based triangles in BFM's winding
        scipy.io.savemat(path, {"shapeMU": (mean_mm.reshape(-1, 1) * 1000),
                                "shapePC": model.basis.astype(np.float32),
                                "shapeEV": (model.sigma * 1000).reshape(-1, 1).astype(np.float32),
                                "tl": (model.triangles[:, [0, 2, 1]] + 1).astype(np.float64)})
    elif layout == "face3d":
        arrays = {"shapeMU": mean_mm.reshape(-1, 1) * 1000, "shapePC": model.basis.astype(np.float32),
                  "shapeEV": (model.sigma * 1000).reshape(-1, 1).astype(np.float32),
                  "tri": (model.triangles[:, [0, 2, 1]] + 1).astype(np.float64),
                  "kpt_ind": (_ibug68(model) + 1).astype(np.float64)}
        if model.n_expressions:
            arrays.update({"expMU": np.zeros((3 * n, 1), np.float32),
                           "expPC": model.expression_basis.astype(np.float32),
                           "expEV": (model.expression_sigma * 1000).reshape(-1, 1).astype(np.float32)})
        scipy.io.savemat(path, {"model": arrays})
    elif layout == "deep3d":  # bases already x sigma; Deep3DFaceRecon's unit (here dm: x0.01)
        unit = 0.01
        arrays = {"meanshape": (mean_mm.reshape(1, -1) * unit),
                  "idBase": (model.basis * model.sigma * unit).astype(np.float32),
                  "tri": (model.triangles + 1).astype(np.float64),
                  "keypoints": (_ibug68(model) + 1).reshape(1, -1).astype(np.float64)}
        if model.n_expressions:
            arrays["exBase"] = (model.expression_basis * model.expression_sigma * unit).astype(np.float32)
        scipy.io.savemat(path, arrays)
    elif layout == "statismo":
        import h5py

        with h5py.File(path, "w") as f:
            f["shape/model/mean"] = mean_mm.ravel()
            f["shape/model/pcaBasis"] = model.basis.astype(np.float32)
            f["shape/model/pcaVariance"] = (model.sigma ** 2).astype(np.float32)
            f["shape/model/noiseVariance"] = np.array([0.0], np.float32)
            f["shape/representer/points"] = mean_mm.T
            f["shape/representer/cells"] = model.triangles.T.astype(np.int32)
            f["version/majorVersion"], f["version/minorVersion"] = 0, 9
            names = {v: k for k, v in STATISMO_NAMES.items()}
            marks = [{"id": names[name], "coordinates": [float(c) for c in model.mean[index]]}
                     for name, index in model.landmarks.items() if name in names]
            f["metadata/landmarks/json"] = np.array([json.dumps(marks)], dtype=h5py.string_dtype())
    elif layout == "flame":  # metres, (n, 3, 300 + 100) directions carrying their scale
        dirs = np.zeros((3 * n, 400), np.float32)
        dirs[:, :min(k, 300)] = (model.basis * model.sigma)[:, :300] / 1000.0
        if model.n_expressions:
            e = min(model.n_expressions, 100)
            dirs[:, 300:300 + e] = (model.expression_basis * model.expression_sigma)[:, :e] / 1000.0
        data = {"v_template": model.mean / 1000.0, "shapedirs": dirs.reshape(n, 3, 400),
                "f": model.triangles.astype(np.uint32)}
        path.write_bytes(pickle.dumps(data, protocol=2))
    elif layout == "npz":
        expression = {} if not model.n_expressions else {
            "expression_basis": model.expression_basis, "expression_sigma": model.expression_sigma,
            "expression_names": np.array(model.expression_names), "expression_kind": np.array(model.expression_kind)}
        np.savez(path, mean=model.mean, basis=model.basis, sigma=model.sigma,
                 triangles=model.triangles, landmark_names=np.array(list(model.landmarks)),
                 landmark_index=np.array(list(model.landmarks.values())), **expression)
    else:
        raise ValueError(f"layout {layout!r}: choose one of {', '.join(LAYOUTS)}")
    return path
