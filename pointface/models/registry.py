"""One registry of model layouts: name, how a file is recognised, and its loader. A new layout is
one module and one entry here; `load_model(path, layout=NAME)` forces one."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable


@dataclass(frozen=True)
class Layout:
    name: str
    description: str
    detect: Callable[[Path], bool]   # cheap: the suffix, a folder's file, a MATLAB file's names
    load: Callable[[Path], object]   # -> MorphableModel (checked and conformed by load_model)


def _suffix(*suffixes):
    return lambda path: path.is_file() and path.suffix.lower() in suffixes


def _mat_with(*names):
    def detect(path):
        from .derivatives import mat_variables

        return _suffix(".mat")(path) and set(names) <= mat_variables(path)
    return detect


def _lazy(module: str | None, function: str):
    """A loader that imports its layout's module (None: this package) only when a file of that
    layout is loaded."""
    def load(path):
        import importlib

        where = importlib.import_module(f".{module}", __package__) if module else \
            importlib.import_module(__package__)
        return getattr(where, function)(path)
    return load


LAYOUTS = (
    Layout("ict", "ICT-FaceKit FaceXModel/ folder", lambda p: p.is_dir(), _lazy("ict", "load")),
    Layout("face3d", "face3d / 3DDFA BFM.mat (a model struct)", _mat_with("model"),
           _lazy("derivatives", "load_face3d")),
    Layout("deep3d", "Deep3DFaceRecon BFM_model_front.mat", _mat_with("meanshape", "idBase"),
           _lazy("derivatives", "load_deep3d")),
    Layout("bfm2009", "BFM 2009 01_MorphableModel.mat (v5 or v7.3)", _suffix(".mat"),
           _lazy("bfm2009", "load")),
    Layout("statismo", "BFM 2017 / 2019 statismo HDF5", _suffix(".h5", ".hdf5"),
           _lazy("statismo", "load")),
    Layout("flame", "FLAME 2020 / 2023 pickle", _suffix(".pkl"), _lazy("derivatives", "load_flame")),
    Layout("npz", "pointface .npz (plain arrays)", _suffix(".npz"), _lazy(None, "load_npz")),
)


def find_layout(path: Path, name: str | None = None) -> Layout:
    """The layout named `name`, else the first whose detection accepts `path`."""
    from ..errors import ModelError

    if name is not None:
        for layout in LAYOUTS:
            if layout.name == name:
                return layout
        raise ModelError(f"layout {name!r}: choose one of {', '.join(l.name for l in LAYOUTS)}")
    for layout in LAYOUTS:
        if layout.detect(path):
            return layout
    raise ModelError(f"{path}: unknown model layout (expected " + "; ".join(l.description for l in LAYOUTS) + ")")
