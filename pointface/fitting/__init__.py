"""Fitting a morphable model to a depth map: objective, ICP start, search methods, Gauss-Newton.

Imported lazily (like the package itself): `from pointface.fitting.result import METHODS`, which
the CLI's option definitions need, does not pull in Open3D or SciPy, so `pointface --help` stays
fast."""
_API = {
    "fit": "fit", "fit_scan": "fit", "fitted_depth": "fit", "fitted_mesh": "fit",
    "fitted_triangle_mesh": "fit", "QualityLimits": "quality", "FitProblem": "problem",
    "DEFAULT_METHOD": "result", "METHODS": "result", "SEARCH_METHODS": "result",
    "FitOptions": "result", "FitResult": "result", "default_components": "result",
}
__all__ = sorted(_API)


def __getattr__(name):
    if name in _API:
        import importlib

        module = importlib.import_module(f".{_API[name]}", __name__)
        # Bind every name of that module now: importing the submodule `fit` has just set this
        # package's attribute `fit` to the module, and the function must win, as it used to.
        for other, where in _API.items():
            if where == _API[name]:
                globals()[other] = getattr(module, other)
        return globals()[name]
    raise AttributeError(f"module 'pointface.fitting' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
