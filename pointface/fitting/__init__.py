"""Fitting a morphable model to a depth map: objective, ICP start, search methods, Gauss-Newton."""
from .fit import fit, fitted_depth, fitted_mesh
from .problem import FitProblem
from .result import DEFAULT_METHOD, METHODS, SEARCH_METHODS, FitOptions, FitResult

__all__ = ["fit", "fitted_depth", "fitted_mesh", "FitProblem", "FitOptions", "FitResult", "METHODS",
           "SEARCH_METHODS", "DEFAULT_METHOD"]
