"""Property-based tests (hypothesis): hostile scans, JSON files, model files and gallery states
keep the contract: a result or one of pointface's own errors (InputError, ModelError,
GalleryError), never another exception. Bounded to a few seconds."""
import json

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from pointface.errors import GalleryError, InputError, ModelError  # noqa: E402

# derandomize: `make test` explores the same cases on every machine (a red CI must be
# reproducible); run with POINTFACE_HYPOTHESIS_EXAMPLES=2000 to search wider.
EXAMPLES = int(__import__("os").environ.get("POINTFACE_HYPOTHESIS_EXAMPLES", 40))
FAST = settings(max_examples=EXAMPLES, deadline=None, derandomize=EXAMPLES <= 40,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=5),
    max_leaves=20)


def _intrinsics_like():
    """Well-formed intrinsics with one or two fields replaced by hostile values."""
    hostile = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**12, 10**12),
                        st.text(max_size=4), st.lists(st.integers(), max_size=2), st.none(), st.booleans())
    base = {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    return st.dictionaries(st.sampled_from(sorted(base)), hostile, min_size=1, max_size=2).map(
        lambda changes: {**base, **changes})


def _read_or_refused(reader, path, content):
    """reader(path) of a file holding `content`: its result, or None after a one-line
    InputError naming the file (anything else fails the test)."""
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    try:
        return reader(path)
    except InputError as exc:
        assert str(exc).startswith(str(path)) and "\n" not in str(exc)
        return None


@FAST
@given(content=st.one_of(st.binary(max_size=200), json_values.map(json.dumps),
                         _intrinsics_like().map(lambda d: json.dumps(d, allow_nan=True))))
def test_any_intrinsics_file_is_read_or_refused(tmp_path, content):
    from pointface.camera import load_intrinsics_json

    k = _read_or_refused(load_intrinsics_json, tmp_path / "k.json", content)
    assert k is None or k.fx > 0 and k.fy > 0 and np.isfinite([k.fx, k.fy, k.cx, k.cy]).all()


@FAST
@given(content=st.one_of(st.binary(max_size=200), json_values.map(json.dumps)))
def test_any_landmark_file_is_read_or_refused(tmp_path, content):
    from pointface.pipeline import load_landmarks

    points = _read_or_refused(load_landmarks, tmp_path / "points.json", content)
    assert points is None or all(np.isfinite(p).all() for p in points.values())


@FAST
@given(depth=hnp.arrays(np.uint16, hnp.array_shapes(min_dims=1, max_dims=3, min_side=1, max_side=40)),
       kind=st.sampled_from(["png", "npy"]))
def test_any_small_array_as_a_scan_is_read_or_refused(tmp_path, depth, kind):
    from PIL import Image

    from pointface.depth import load_depth

    path = tmp_path / f"scan.{kind}"
    if kind == "npy":
        np.save(path, depth)
    else:
        try:
            Image.fromarray(depth).save(path)
        except (TypeError, ValueError, OSError):
            return  # PIL cannot write that shape as a PNG: nothing to read
    try:
        scan = load_depth(path)
    except InputError as exc:
        assert "\n" not in str(exc)
        return
    assert scan.depth_mm.ndim == 2 and np.isfinite(scan.depth_mm).all()


@FAST
@given(n=st.integers(0, 12), k=st.integers(0, 3), triangles=st.lists(st.tuples(*[st.integers(-2, 14)] * 3), max_size=4),
       poison=st.sampled_from([None, "nan", "inf", "negative_sigma"]), landmark=st.integers(-3, 20))
def test_any_npz_model_is_loaded_or_refused(tmp_path, n, k, triangles, poison, landmark):
    from pointface.models import load_model

    rng = np.random.default_rng(0)
    mean = rng.normal(0, 50, (n, 3))
    basis = rng.normal(size=(3 * n, k))
    sigma = np.ones(k)
    if poison == "nan" and n:
        mean[0, 0] = np.nan
    if poison == "inf" and basis.size:
        basis[0, 0] = np.inf
    if poison == "negative_sigma" and k:
        sigma[0] = -1
    path = tmp_path / "m.npz"
    np.savez(path, mean=mean, basis=basis, sigma=sigma,
             triangles=np.array(triangles, np.int32).reshape(-1, 3),
             landmark_names=np.array(["nose_tip"]), landmark_index=np.array([landmark]))
    try:
        model = load_model(path)
    except ModelError as exc:
        assert "\n" not in str(exc)
        return
    assert np.isfinite(model.mean).all() and model.triangles.max() < model.n_vertices


names = st.text(st.characters(codec="utf-8"), min_size=1, max_size=12).filter(lambda s: s.strip())


@settings(max_examples=max(15, EXAMPLES // 4), deadline=None, derandomize=EXAMPLES <= 40,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(operations=st.lists(st.tuples(st.sampled_from(["enrol", "remove"]), names,
                                     st.lists(st.floats(-3, 3), min_size=3, max_size=3)),
                           min_size=1, max_size=8))
def test_gallery_states_stay_consistent(tmp_path_factory, operations):
    from pointface.fitting import FitResult
    from pointface.pose import Pose
    from pointface.recognition import Gallery
    from pointface.recognition.gallery import printable

    path = tmp_path_factory.mktemp("g") / "g.sqlite"
    g = Gallery(path)
    settings_ = {"model_path": "default", "model_fingerprint": "abc", "method": "gauss-newton",
                 "components": 3, "band": "auto"}
    expected = {}
    for i, (op, name, coefficients) in enumerate(operations):
        if op == "enrol":
            result = FitResult(tuple(coefficients), (), Pose(), {}, {}, "gauss-newton", "m", "default", "abc",
                               {"fit_s": 0.0}, checks={"inlier_share": 0.9, "robust_residual_mm": 1.0})
            added, _ = g.enrol(name, [(f"{i}.png", f"sha{i}", result)], settings_)
            expected[name] = expected.get(name, 0) + added
        else:
            try:
                g.remove(name)
                expected.pop(name)
            except GalleryError:
                assert name not in expected
    assert dict(g.people()) == expected
    for name in expected:
        assert "\n" not in printable(name) and "\r" not in printable(name)
    if expected:
        identifier = Gallery(path, create=False, readonly=True).identifier("whitened", 0.05)
        assert sorted(identifier.classes_) == sorted(expected)
