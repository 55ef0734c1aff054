"""What recognition compares of a fit: its identity surface (default) or its shape coefficients.

- "surface": the measured face above the mouth as heights over the mean face, one per cell of
  10 mm (fitting/identity_surface.py). On the real people of kinect2-faces the whitened classifier
  named 97.5 % of the frames right with it (83.2 % with the coefficients): the model's 20
  components cannot follow a real face, the scan can. On simulated people of the model itself
  (in its span) the coefficients reject strangers a little better (93 % against 88 %).
- "coefficients": the fitted shape coefficients in sigmas, as in the thesis.

A gallery records which one it was enrolled with; galleries made before the identity surface
existed hold coefficients and go on using them.
"""
from __future__ import annotations

import numpy as np

IDENTITIES = ("surface", "coefficients")
DEFAULT_IDENTITY = "surface"
TABLE_PREFIX = {"surface": "s", "coefficients": "a"}  # fit-table columns s1..sC, a1..aN


def identity_vector(result, identity: str) -> np.ndarray:
    """The vector of a FitResult that `identity` names."""
    if identity not in IDENTITIES:
        raise ValueError(f"identity must be one of {', '.join(IDENTITIES)}, got {identity!r}")
    values = result.identity_surface if identity == "surface" else result.shape_coefficients
    return np.asarray(values, float)


def population_covariance(identity: str, k: int, model=None) -> np.ndarray:
    """The covariance of identities in the population, for the open-set gate: the identity
    matrix for coefficients (they are in sigmas), the model's surface covariance for identity
    surfaces (which needs the model)."""
    if identity == "coefficients":
        return np.eye(k)
    if model is None:
        raise ValueError("the population covariance of identity surfaces needs the model")
    from ..fitting.identity_surface import surface_population_covariance

    cov = surface_population_covariance(model)
    if cov.shape != (k, k):
        raise ValueError(f"the model's identity surface has {len(cov)} cells, not {k}")
    return cov


def identity_space(identity: str, k: int, model=None) -> np.ndarray | None:
    """The space identities of `identity` live in, as (k, r) orthonormal columns, for the
    Identifier's `space`: identity surfaces have their rigid part taken out (6 directions no
    surface has); None for coefficients (all of it)."""
    if identity == "coefficients":
        return None
    if model is None:
        raise ValueError("the space of identity surfaces needs the model")
    from ..fitting.identity_surface import surface_layout

    space = surface_layout(model).space
    if len(space) != k:
        raise ValueError(f"the model's identity surface has {len(space)} cells, not {k}")
    return space
