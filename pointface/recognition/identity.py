"""What recognition compares of a fit: its identity surface (default) or its shape coefficients.

- "surface": the measured face above the mouth as heights over the mean face, one per cell of
  10 mm (fitting/identity_surface.py). On the real people of kinect2-faces the whitened classifier
  named 97.6 % of the frames right with it (83.5 % with the coefficients; session 14): the
  model's 20 components cannot follow a real face, the scan can. On simulated people of the
  model itself (in its span) the coefficients reject strangers a little better (93 % against
  88 %).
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


def population(identity: str, k: int, model=None) -> tuple[np.ndarray, np.ndarray | None]:
    """What the open-set gate needs to know of identities of length k, as the Identifier's
    `population_covariance` and `space`: for coefficients (in sigmas) the identity matrix and all
    of their space (None); for identity surfaces (which need the model) the model's surface
    covariance and the space they live in, without their 6 rigid directions."""
    if identity == "coefficients":
        return np.eye(k), None
    if model is None:
        raise ValueError("the population of identity surfaces needs the model")
    from ..fitting.identity_surface import surface_layout, surface_population_covariance

    space = surface_layout(model).space
    if len(space) != k:
        raise ValueError(f"the model's identity surface has {len(space)} cells, not {k}")
    return surface_population_covariance(model), space
