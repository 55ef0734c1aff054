"""Fitting a morphable model to a depth map: objective, ICP start, search methods, Gauss-Newton."""
from .fit import fit, fit_scan, fitted_depth, fitted_mesh, fitted_triangle_mesh
from .quality import QualityLimits
from .problem import FitProblem
from .result import (DEFAULT_METHOD, METHODS, SEARCH_METHODS, FitOptions, FitResult,
                     default_components)

__all__ = ["fit", "fit_scan", "fitted_triangle_mesh", "QualityLimits", "fitted_depth", "fitted_mesh", "FitProblem", "FitOptions", "FitResult", "METHODS",
           "SEARCH_METHODS", "DEFAULT_METHOD", "default_components"]
