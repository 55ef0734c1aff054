"""What a fit returns: a frozen FitResult with a JSON form, and the options that produced it."""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace

from ..pose import Pose

METHODS = ("gauss-newton", "crs2", "isres", "mlsl", "anneal")
SEARCH_METHODS = METHODS[1:]
DEFAULT_METHOD = "gauss-newton"


def default_components(method: str) -> int:
    """Shape components fitted unless told: 20 for Gauss-Newton (dense least squares handles
    them in the same time), 10 for the searches (the thesis's; their cost grows with each)."""
    return 20 if method == "gauss-newton" else 10


@dataclass(frozen=True)
class FitOptions:
    """Every choice a fit makes, with the thesis's defaults.

    method : one of METHODS
    components : how many shape components to fit (the first N, in the model's order); None:
        `default_components(method)`, 20 for gauss-newton and 10 for the searches, as in the CLI
    expression : also fit the model's expression coefficients (kept out of identity); None:
        whenever the model has them and the method is gauss-newton (real faces smile, blink and
        open their mouths: on real Kinect v2 frames fitting them moves the nose 4-10 mm nearer
        its label)
    evaluations_per_phase : budget of each search phase (the thesis's best split: 4 x 250)
    phases : the search schedule, "pose" / "shape" phases in order
    bound_sigma : shape coefficients are searched within +-bound_sigma
    miss_penalty_mm : cost of a scan pixel the model does not cover; also caps each pixel's error
    landmarks_px : optional reference points {name: (u, v)} in the original scan's pixels
    landmark_weight : weight of the mean reference-point distance (mm) against the mean pixel
        error (mm), thesis eq. 7.2
    prior_weight : Tikhonov weight on the coefficients (Gauss-Newton), in units of the sensor noise;
        3 rather than 1: on real frames a person's coefficients varied more from frame to frame
        than the model's population does (within-person variance 1-5 sigma^2 at 1, 0.6-1.9 at 3)
    seed : makes the search methods repeatable
    """

    method: str = DEFAULT_METHOD
    components: int | None = None
    expression: bool | None = None
    evaluations_per_phase: int = 250
    phases: tuple = ("pose", "shape", "pose", "shape")
    bound_sigma: float = 3.0
    miss_penalty_mm: float = 25.0
    landmarks_px: dict | None = None
    landmark_weight: float = 1.0
    prior_weight: float = 3.0
    seed: int = 0

    def resolved(self) -> "FitOptions":
        """These options checked, with `components` given (its default for the method when
        None): what a fit, a table or a gallery records. InputError for a method or a component
        count no fit can use (a search has no shape to search with 0 components)."""
        from ..errors import InputError

        if self.method not in METHODS:
            raise InputError(f"method {self.method!r}: choose one of {', '.join(METHODS)}")
        options = (self if self.components is not None
                   else replace(self, components=default_components(self.method)))
        if options.components < 0:
            raise InputError(f"components must be >= 0, got {options.components}")
        if options.components == 0 and options.method in SEARCH_METHODS:
            raise InputError(f"--method {options.method} searches shape coefficients: components "
                             f"must be >= 1 (gauss-newton fits the pose alone with 0)")
        return options


@dataclass(frozen=True)
class FitResult:
    """A fitted model instance: identity (shape) and expression coefficients in sigmas, the pose,
    the thesis's error metrics on the scan, and how long it took. `identity_surface` (mm, one
    height per cell of the face above the mouth; see identity_surface.py) is what recognition
    compares; it is empty unless the fit is ok."""

    shape_coefficients: tuple
    expression_coefficients: tuple
    pose: Pose
    metrics: dict
    initial_metrics: dict
    method: str
    model_name: str
    model_path: str
    model_fingerprint: str
    timings: dict
    convergence: dict = field(default_factory=dict)
    scan: str = ""
    status: str = "ok"
    reasons: tuple = ()
    checks: dict = field(default_factory=dict)
    localisation: dict = field(default_factory=dict)
    camera: dict = field(default_factory=dict)
    identity_surface: tuple = ()
    identity_surface_version: int = 0  # identity_surface.SURFACE_VERSION that measured it; 0: none

    @property
    def ok(self) -> bool:
        """True when a face was found and the fit passed every plausibility check."""
        return self.status == "ok"

    def raise_for_status(self) -> "FitResult":
        """Raise FitFailed (with the reasons) unless the fit is ok; returns self otherwise."""
        if not self.ok:
            from ..errors import FitFailed

            raise FitFailed(f"{self.scan or 'scan'}: {describe_failure(self)}")
        return self

    def to_dict(self) -> dict:
        """Plain JSON-ready values; NaN and infinities (a metric of a fit that covered nothing)
        become None, so that the JSON is strict."""
        from .quality import enrollable

        return finite({
            "scan": self.scan,
            "status": self.status,
            "reasons": list(self.reasons),
            "enrollable": enrollable(self),  # ok and clean enough to enrol (quality.py)
            "shape_coefficients": list(self.shape_coefficients),
            "expression_coefficients": list(self.expression_coefficients),
            "pose": self.pose.to_dict(),
            "metrics": self.metrics,
            "initial_metrics": self.initial_metrics,
            "method": self.method,
            "model": {"name": self.model_name, "path": self.model_path,
                      "fingerprint": self.model_fingerprint},
            "timings": self.timings,
            "convergence": self.convergence,
            "checks": self.checks,
            "localisation": self.localisation,
            "camera": self.camera,
            "identity_surface_mm": list(self.identity_surface),
            "identity_surface_version": self.identity_surface_version,
        })

    def to_open3d(self, model):
        """The fitted instance as an Open3D TriangleMesh (camera frame, mm, vertex normals).
        FitFailed for a fit that found no face (it has no pose nor shape to show); an
        implausible fit has both and is shown as fitted."""
        from .fit import fitted_triangle_mesh

        from .quality import STATUS_NO_FACE

        if self.status == STATUS_NO_FACE:
            from ..errors import FitFailed

            raise FitFailed(f"{self.scan or 'scan'}: no fitted face to show ({describe_failure(self)})")

        return fitted_triangle_mesh(self, model)

    def to_json(self, **kwargs) -> str:
        """Strict JSON (no NaN or infinity: a fit that made them is not ok, see quality.py)."""
        return json.dumps(self.to_dict(), indent=kwargs.pop("indent", 2), allow_nan=False, **kwargs)

    @classmethod
    def from_dict(cls, d: dict) -> "FitResult":
        return cls(tuple(d["shape_coefficients"]), tuple(d.get("expression_coefficients", ())),
                   Pose.from_dict(d["pose"]), d["metrics"], d.get("initial_metrics", {}),
                   d["method"], d["model"].get("name", ""), d["model"]["path"],
                   d["model"]["fingerprint"], d["timings"], d.get("convergence", {}),
                   d.get("scan", ""), d.get("status", "ok"), tuple(d.get("reasons", ())),
                   d.get("checks", {}), d.get("localisation", {}), d.get("camera", {}),
                   tuple(d.get("identity_surface_mm") or ()),
                   _surface_version(d))


def _surface_version(d: dict) -> int:
    """The surface version a fit's JSON records (0 without a surface; see recorded_version)."""
    from .identity_surface import recorded_version

    return recorded_version(d.get("identity_surface_version")) if d.get("identity_surface_mm") else 0


def describe_failure(result: FitResult) -> str:
    """One line: why a fit is not ok."""
    what = "no face found" if result.status == "no-face" else "no plausible fit"
    return f"{what}: {'; '.join(result.reasons) or result.status}"


def finite(value):
    """A copy of nested dicts/lists with NaN and infinities replaced by None (JSON null)."""
    import math

    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):  # numpy values
        return finite(value.tolist())
    return value
