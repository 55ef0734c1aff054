"""Open3D, imported without the web stack of its plotly viewer.

`import open3d` (0.18-0.20) imports dash, flask and plotly for
`open3d.visualization.draw_plotly`, which pointface never calls: on a 2-core machine 0.35-0.6 s
of every `pointface fit`, about a sixth of it start to finish (BENCHMARKS.md, issue 8). While
open3d is first imported here, `dash` is a stand-in whose names (`html`, `dcc`, `Dash`) import
the real dash when first used, so draw_plotly still works for a caller who wants it; the
stand-in is gone from `sys.modules` once open3d is in, so `import dash` anywhere later is the
real one. Where that does not work (a dash already imported, or an open3d that imports dash
differently) open3d is imported as it is. While open3d is being imported (well under a second,
once per process) another thread's `import dash` would get the stand-in: pointface imports
open3d before it starts threads of its own, and a program that imports dash in a thread at the
same moment should import dash (or open3d) first.
"""
from __future__ import annotations

import importlib
import sys
import threading
import types

_LOCK = threading.RLock()  # re-entrant: open3d's own import may ask again, as in a circular import


class _DashName:
    """A name of the real dash, imported on first use."""

    def __init__(self, name: str):
        self._name = name

    def _real(self):
        dash = importlib.import_module("dash")
        if getattr(dash, "_pointface_stand_in", False):
            # Used while open3d is still being imported (by open3d itself, or by another
            # thread): the real dash cannot be imported under the stand-in's name yet.
            raise ImportError("dash is not importable while pointface imports open3d")
        return getattr(dash, self._name)

    def __getattr__(self, attribute):
        return getattr(self._real(), attribute)

    def __call__(self, *args, **kwargs):
        return self._real()(*args, **kwargs)


def _public_dash_name(name: str) -> _DashName:
    if name.startswith("_"):  # __path__, __file__ ...: a plain module, not a package
        raise AttributeError(name)
    return _DashName(name)


def open3d():
    """The open3d module (imported once; see the module's docstring)."""
    module = sys.modules.get("open3d")
    if module is not None and not getattr(getattr(module, "__spec__", None), "_initializing", False):
        return module
    with _LOCK:
        if "open3d" in sys.modules or "dash" in sys.modules:
            return importlib.import_module("open3d")
        stand_in = types.ModuleType("dash", "pointface's stand-in while open3d is imported")
        stand_in.__getattr__ = _public_dash_name
        stand_in._pointface_stand_in = True
        before = set(sys.modules)
        sys.modules["dash"] = stand_in
        try:
            return importlib.import_module("open3d")
        except Exception:
            # An open3d that imports dash's submodules or uses a dash name while it is
            # imported: forget what it half imported and import it as it is (a genuine error
            # comes again from there).
            for name in set(sys.modules) - before:
                if name.partition(".")[0] in ("open3d", "dash"):
                    del sys.modules[name]
            return importlib.import_module("open3d")
        finally:
            if sys.modules.get("dash") is stand_in:
                del sys.modules["dash"]
