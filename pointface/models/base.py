"""The one morphable-model type every loader returns."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

# The thesis's crop (section 4.6), made model-independent: vertices further than this from the
# nose tip, or further behind it along the face's viewing axis, are ears, neck and back of head.
CROP_RADIUS_MM = 100.0
CROP_DEPTH_MM = 70.0
INNER_FACE_RADIUS_MM = 75.0
NOSE_ANCHOR = "nose_anchor"  # landmark name: see MorphableModel.nose_anchor


@dataclass(frozen=True, eq=False)
class MorphableModel:
    """A linear 3-D shape model: shape = mean + basis @ (alpha * sigma).

    mean : (n, 3) float64, model frame (y up, face toward +z), mm
    basis : (3n, k) float64, orthonormal columns, x,y,z interleaved per vertex
    sigma : (k,) float64, standard deviation of each component in mm
    triangles : (t, 3) int32, 0-based
    landmarks : name -> vertex index ("nose_tip", "eye_outer_right", ...)
    regions : name -> (n,) bool mask ("crop" and "inner_face" at least; see `with_default_regions`)
    expression_basis : (3n, e) float64 or None; expression coefficients are kept out of identity
    expression_sigma : (e,) float64 or None
    """

    name: str
    mean: np.ndarray
    basis: np.ndarray
    sigma: np.ndarray
    triangles: np.ndarray
    landmarks: dict = field(default_factory=dict)
    regions: dict = field(default_factory=dict)
    expression_basis: np.ndarray | None = None
    expression_sigma: np.ndarray | None = None
    expression_names: tuple = ()
    expression_kind: str = "pca"  # "pca" (Gaussian, +-3 sigma) or "blendshape" (weights 0..1)
    source: str = "<memory>"
    notes: tuple = ()  # what was found and corrected when it was loaded (models/conform.py)

    @property
    def n_vertices(self) -> int:
        return self.mean.shape[0]

    @property
    def n_components(self) -> int:
        return self.basis.shape[1]

    @property
    def n_expressions(self) -> int:
        return 0 if self.expression_basis is None else self.expression_basis.shape[1]

    @cached_property
    def fingerprint(self) -> str:
        """A short hash of the geometry (mean, basis, sigma, triangles): same model, same print.
        Hashed once per model object (6 ms for ICT, every fit asked for it): a model is frozen,
        its arrays are not edited in place."""
        h = hashlib.sha256()
        for a in (self.mean, self.basis, self.sigma, self.triangles):
            h.update(np.ascontiguousarray(a, dtype=np.float32 if a.dtype.kind == "f" else np.int64)
                     .tobytes())
        return h.hexdigest()[:16]

    @cached_property
    def largest_component_mm(self) -> float:
        """The largest coordinate change any vertex makes for one sigma of any shape component
        (0 without components); once per model (the basis is not copied)."""
        if not self.n_components:
            return 0.0
        b = self.basis
        return float((np.maximum(b.max(axis=0), -b.min(axis=0)) * self.sigma).max())

    @cached_property
    def expression_fingerprint(self) -> str:
        """The same for the expression part ("none" without one): `fingerprint` predates it and
        is kept as it is (galleries and fit tables record it), so a model's expressions are
        told apart by this one."""
        if self.expression_basis is None:
            return "none"
        h = hashlib.sha256()
        for a in (self.expression_basis, self.expression_sigma):
            h.update(np.ascontiguousarray(a, dtype=np.float32).tobytes())
        h.update(repr(self.expression_kind).encode())
        return h.hexdigest()[:16]

    def instance(self, alpha=None, expression=None, vertices=None) -> np.ndarray:
        """Vertices (n, 3) mm of the face with shape coefficients alpha (in sigmas, the first
        len(alpha) components) and optional expression coefficients; `vertices` selects a subset."""
        idx = slice(None) if vertices is None else np.asarray(vertices)
        out = self.mean[idx].copy()
        if alpha is not None and len(alpha):
            a = np.asarray(alpha, dtype=np.float64)
            out += self.component_block(len(a), idx) @ (a * self.sigma[:len(a)])
        if expression is not None and len(expression) and self.expression_basis is not None:
            e = np.asarray(expression, dtype=np.float64)
            eb = self.expression_basis.reshape(self.n_vertices, 3, -1)[idx][..., :len(e)]
            out += eb @ (e * self.expression_sigma[:len(e)])
        return out

    def component_block(self, k: int, vertices=slice(None)) -> np.ndarray:
        """The first k basis columns for the selected vertices as (m, 3, k)."""
        return self.basis.reshape(self.n_vertices, 3, -1)[vertices][..., :k]

    @property
    def nose_tip(self) -> int:
        """The nose tip landmark (the most anterior point, where people label it), else the most
        anterior vertex."""
        if "nose_tip" in self.landmarks:
            return int(self.landmarks["nose_tip"])
        return int(np.argmax(self.mean[:, 2]))

    @property
    def nose_anchor(self) -> int:
        """The vertex that localisation and fitting put on the scan's nose candidate, which is
        the peak of prominence over ~20 mm of surroundings, not the tip itself: the "nose_anchor"
        landmark where the model has one (ICT: iBUG point 30, 3 mm up the ridge), else the tip.
        Anchoring the tip instead cost real-frame recognition 3 points (82.2 -> 79.3 %)."""
        if NOSE_ANCHOR in self.landmarks:
            return int(self.landmarks[NOSE_ANCHOR])
        return self.nose_tip

    def summary(self) -> dict:
        return {
            "name": self.name, "source": self.source, "fingerprint": self.fingerprint,
            "vertices": self.n_vertices, "triangles": int(len(self.triangles)),
            "shape_components": self.n_components,
            # one sigma of each of the first components as the RMS displacement of a vertex
            # (sigma itself scales a unit basis vector over all 3n coordinates)
            "vertex_rms_mm_at_1_sigma_first": [round(float(s / np.sqrt(self.n_vertices)), 3)
                                               for s in self.sigma[:5]],
            "expression_components": self.n_expressions,
            "expression_names": list(self.expression_names),
            "landmarks": {k: int(v) for k, v in self.landmarks.items()},
            "regions": {k: int(np.count_nonzero(v)) for k, v in self.regions.items()},
            "extent_mm": [round(float(x), 1) for x in np.ptp(self.mean, axis=0)],
            "corrections": list(self.notes) or ["none needed"],
        }


def crop_by_depth(mean: np.ndarray, nose_tip: int, radius_mm: float = CROP_RADIUS_MM,
                  depth_mm: float = CROP_DEPTH_MM) -> np.ndarray:
    """The fixed vertex set of thesis 4.6, chosen once from the mean face: near the nose tip and
    not too far behind it (ears, neck and the back of the head fall outside)."""
    tip = mean[nose_tip]
    near = np.linalg.norm(mean - tip, axis=1) <= radius_mm
    in_front = (tip[2] - mean[:, 2]) <= depth_mm
    return near & in_front


def validated(model: MorphableModel, source: str) -> MorphableModel:
    """The model when its arrays are what the type promises (numbers of the right shapes, finite,
    triangles and landmarks indexing existing vertices), else a one-line ModelError."""
    from ..errors import ModelError

    def fail(problem):
        raise ModelError(f"{source}: {problem}")

    arrays = {"mean": model.mean, "basis": model.basis, "sigma": model.sigma,
              "triangles": model.triangles}
    for name, a in arrays.items():
        if not isinstance(a, np.ndarray) or a.dtype.kind not in "fiu":
            fail(f"the {name} is not an array of numbers")
    n = model.mean.shape[0] if model.mean.ndim == 2 else 0
    if model.mean.ndim != 2 or model.mean.shape[1] != 3 or n < 3:
        fail(f"the mean must be (vertices, 3), not {model.mean.shape}")
    if model.basis.ndim != 2 or model.basis.shape[0] != 3 * n or model.basis.shape[1] == 0:
        fail(f"the shape basis is {model.basis.shape}, expected ({3 * n}, components) for {n} vertices")
    if model.sigma.shape != (model.basis.shape[1],):
        fail(f"{model.sigma.size} standard deviations for {model.basis.shape[1]} components")
    for name in ("mean", "basis", "sigma"):
        if not np.isfinite(arrays[name]).all():
            fail(f"the {name} holds NaN or infinite values")
    if (model.sigma <= 0).any():
        fail("a standard deviation is zero or negative")
    t = model.triangles
    if t.dtype.kind not in "iu" or t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
        fail(f"the triangles must be a non-empty (t, 3) integer array, not {t.shape} {t.dtype}")
    if t.min() < 0 or t.max() >= n:
        fail(f"a triangle uses vertex {int(t.max()) if t.max() >= n else int(t.min())}, "
             f"the mesh has {n} (0..{n - 1})")
    for name, index in model.landmarks.items():
        if not isinstance(index, (int, np.integer)) or not 0 <= index < n:
            fail(f"landmark {name!r} is vertex {index!r}, the mesh has {n} (0..{n - 1})")
    if model.expression_basis is not None:
        e = model.expression_basis
        if e.ndim != 2 or e.shape[0] != 3 * n or not np.isfinite(e).all() or \
                model.expression_sigma is None or model.expression_sigma.shape != (e.shape[1],):
            fail("the expression basis does not match the mesh or holds NaN")
    return model


def with_default_regions(model: MorphableModel) -> MorphableModel:
    """Add the "crop" and "inner_face" regions where the loader did not define them."""
    regions = dict(model.regions)
    tip = model.nose_anchor
    if "crop" not in regions:
        base = regions.get("face", np.ones(model.n_vertices, bool))
        regions["crop"] = base & crop_by_depth(model.mean, tip)
    if "inner_face" not in regions:
        regions["inner_face"] = regions["crop"] & crop_by_depth(model.mean, tip,
                                                                INNER_FACE_RADIUS_MM, 60.0)
    return replace(model, regions=regions)


def orthonormalise(basis: np.ndarray, sigma: np.ndarray, source: str, *,
                   lengths_are_sigmas: bool = False) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Columns of unit length, with the file's meaning kept: (basis, sigma, a note or None).

    The layouts mean instance = mean + basis (alpha * sigma), so a basis whose columns are not
    of unit length is read that way: each column's length moves into its sigma. A statismo 0.8
    file stored U * sqrt(variance) beside the variances (`lengths_are_sigmas`, from its version):
    there the file's sigmas stay and the lengths go, or every component would count its
    standard deviation twice."""
    norms = np.linalg.norm(basis, axis=0)
    if np.any(norms == 0):
        from ..errors import ModelError
        raise ModelError(f"{source}: basis has an all-zero component")
    if np.allclose(norms, 1.0, atol=1e-3):
        return basis, sigma, None
    if lengths_are_sigmas:
        return basis / norms, sigma, ("basis: scaled by the standard deviations (statismo 0.8's "
                                      "layout); made unit, the file's standard deviations kept")
    return basis / norms, sigma * norms, ("basis: its columns are not of unit length; read as the "
                                          "layout says (basis x standard deviations), each column's "
                                          "length moved into its standard deviation")
