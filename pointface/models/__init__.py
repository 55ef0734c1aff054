"""Morphable models behind one type, with one small loader module per file layout."""
from __future__ import annotations

import zipfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import ModelError
from .base import MorphableModel, validated, with_default_regions

__all__ = ["MorphableModel", "ModelSpec", "load_model", "procedural_model", "DEFAULT_MODEL", "PROCEDURAL_MODEL"]

# "default": a real face model shipped with the package (the skin of ICT-FaceKit's neutral face
# and 20 identity modes, MIT; scripts/make_ict_subset.py), so that a real frame fits out of the
# box. "procedural": pointface's synthetic model, built on first use, for demos and tests.
DEFAULT_MODEL = "default"
PROCEDURAL_MODEL = "procedural"
PACKAGED_DEFAULT = Path(__file__).resolve().parents[1] / "data" / "ict-face20.npz"


class ModelSpec(NamedTuple):
    """A model file and an optional landmark override (a JSON file of name -> vertex index)."""
    path: str
    landmarks: str | None = None

    def __str__(self):
        return self.path if self.landmarks is None else f"{self.path} (landmarks {self.landmarks})"


def load_model(path=None, *, landmarks=None, layout: str | None = None) -> MorphableModel:
    """Load a model by path: a BFM 2009 `.mat` (or its face3d / 3DDFA `BFM.mat` and
    Deep3DFaceRecon `BFM_model_front.mat` derivatives), a statismo `.h5` (BFM 2017/2019), a FLAME
    `.pkl`, an ICT-FaceKit `FaceXModel/` folder, a pointface `.npz`, None / "default" for the
    packaged ICT-FaceKit subset, or "procedural" for pointface's synthetic model. A ModelSpec
    carries its own landmarks.

    Files are checked and, where the layout allows, corrected (models/conform.py: units, winding,
    basis, landmarks), each correction noted in `model.notes`. `landmarks`: a dict or a JSON
    file of name -> vertex index that replaces the model's own. `layout`: force one of
    registry.LAYOUTS (by name) instead of recognising the file."""
    if isinstance(path, ModelSpec):
        path, landmarks = path.path, landmarks or path.landmarks
    if landmarks is not None and not isinstance(landmarks, dict):
        landmarks = _landmark_file(landmarks)
    if landmarks is not None:
        from dataclasses import replace

        from .conform import conform

        model = load_model(path, layout=layout)
        return with_default_regions(replace(conform(model, str(path), landmarks), regions={}))
    if path is None or str(path) == DEFAULT_MODEL:
        return with_default_regions(_from_npz(PACKAGED_DEFAULT, source=DEFAULT_MODEL))
    if str(path) == PROCEDURAL_MODEL:
        return procedural_model()
    path = Path(path)
    if not path.exists():
        raise ModelError(f"{path}: model file not found")
    if not path.is_dir() and not path.is_file():
        raise ModelError(f"{path}: not a regular file (a pipe or a device), expected a model")
    from .conform import conform
    from .registry import find_layout

    try:
        model = conform(validated(find_layout(path, layout).load(path), str(path)), str(path))
    except (ValueError, TypeError, IndexError, KeyError, OSError, MemoryError) as exc:
        # a layout's loader met something its documentation does not allow (a word where a
        # vertex index should be, text that is not UTF-8, a string for the mean, ...)
        what = str(exc).splitlines()[0][:160] if str(exc) else ""
        raise ModelError(f"{path}: malformed model file ({exc.__class__.__name__}"
                         + (f": {what}" if what else "") + ")") from None
    return with_default_regions(model)


def load_npz(path: Path) -> MorphableModel:
    """A pointface .npz model file (plain arrays; allow_pickle=False)."""
    try:
        return _from_npz(path, source=str(path))
    except (KeyError, zipfile.BadZipFile) as exc:
        raise ModelError(f"{path}: not a pointface .npz model ({exc.__class__.__name__}: {exc})") from None


def _landmark_file(path) -> dict:
    from ..safeio import read_json

    data = read_json(path, "landmark file")
    if not isinstance(data, dict) or not all(isinstance(v, int) and not isinstance(v, bool)
                                             for v in data.values()):
        raise ModelError(f"{path}: expected {{\"nose_tip\": vertex index, ...}}")
    return {str(k): int(v) for k, v in data.items()}


def procedural_model() -> MorphableModel:
    """The procedural (synthetic) model, built once and cached in the user's cache directory."""
    from . import procedural

    cache = _cache_dir() / f"default-model-v{procedural.GENERATOR_VERSION}.npz"
    if cache.exists():
        try:
            return _from_npz(cache)
        except (OSError, KeyError, ValueError, zipfile.BadZipFile):
            pass  # a damaged cache is rebuilt below
    model = with_default_regions(procedural.build())
    _to_npz(model, cache)
    return model


def _cache_dir() -> Path:
    import os
    import platformdirs

    return Path(os.environ.get("POINTFACE_CACHE") or platformdirs.user_cache_dir("pointface"))


def _to_npz(model: MorphableModel, path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, mean=model.mean, basis=model.basis, sigma=model.sigma,
                 triangles=model.triangles, landmark_names=np.array(list(model.landmarks)),
                 landmark_index=np.array(list(model.landmarks.values())),
                 region_names=np.array(list(model.regions)),
                 regions=np.stack(list(model.regions.values())))
        tmp.replace(path)  # atomic: a concurrent reader never sees half a file
    except OSError:
        pass  # no writable cache: the model is simply rebuilt next time


def _from_npz(path: Path, source: str = "embedded") -> MorphableModel:
    """A pointface .npz model (the packaged default, the procedural model's cache): plain
    arrays, read without unpickling anything (allow_pickle=False)."""
    with np.load(path, allow_pickle=False) as z:
        landmarks = dict(zip(z["landmark_names"].tolist(), z["landmark_index"].tolist()))
        regions = (dict(zip(z["region_names"].tolist(), z["regions"])) if "regions" in z.files
                   else {})
        name = str(z["name"]) if "name" in z.files else (
            "pointface procedural" if source == "embedded" else Path(path).stem)
        expression = {}
        if "expression_basis" in z.files:
            expression = {"expression_basis": z["expression_basis"].astype(np.float64),
                          "expression_sigma": z["expression_sigma"].astype(np.float64),
                          "expression_names": tuple(z["expression_names"].tolist()),
                          "expression_kind": str(z["expression_kind"])}
        return MorphableModel(name=name, mean=z["mean"].astype(np.float64),
                              basis=z["basis"].astype(np.float64), sigma=z["sigma"].astype(np.float64),
                              triangles=z["triangles"], landmarks=landmarks, regions=regions,
                              source=source, **expression)
