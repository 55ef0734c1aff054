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


def _ict(path):
    from . import ict
    return ict.load(path)


def _bfm2009(path):
    from . import bfm2009
    return bfm2009.load(path)


def _face3d(path):
    from . import derivatives
    return derivatives.load_face3d(path)


def _deep3d(path):
    from . import derivatives
    return derivatives.load_deep3d(path)


def _flame(path):
    from . import derivatives
    return derivatives.load_flame(path)


def _statismo(path):
    from . import statismo
    return statismo.load(path)


def _npz(path):
    from . import load_npz
    return load_npz(path)


LAYOUTS = (
    Layout("ict", "ICT-FaceKit FaceXModel/ folder", lambda p: p.is_dir(), _ict),
    Layout("face3d", "face3d / 3DDFA BFM.mat (a model struct)", _mat_with("model"), _face3d),
    Layout("deep3d", "Deep3DFaceRecon BFM_model_front.mat", _mat_with("meanshape", "idBase"), _deep3d),
    Layout("bfm2009", "BFM 2009 01_MorphableModel.mat (v5 or v7.3)", _suffix(".mat"), _bfm2009),
    Layout("statismo", "BFM 2017 / 2019 statismo HDF5", _suffix(".h5", ".hdf5"), _statismo),
    Layout("flame", "FLAME 2020 / 2023 pickle", _suffix(".pkl"), _flame),
    Layout("npz", "pointface .npz (plain arrays)", _suffix(".npz"), _npz),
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
