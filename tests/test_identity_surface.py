"""The identity surface: what recognition compares of a fit, and galleries that hold it."""
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from pointface.errors import GalleryError
from pointface.fitting import FitOptions, FitResult, fit
from pointface.fitting.identity_surface import SURFACE_VERSION, surface_layout
from pointface.pose import Pose
from pointface.recognition import Gallery

PEOPLE = Path(__file__).resolve().parents[1] / "data" / "people"


@pytest.fixture(scope="module")
def default_model():
    from pointface.models import load_model

    return load_model("default")


def _true_heights(model, alpha, extra=0.0):
    """The identity surface of the model instance itself (plus `extra` mm per vertex): its
    heights over the mean face along the mean face's normals, per cell, the rigid part out."""
    layout = surface_layout(model)
    shape = model.instance(alpha, vertices=layout.vertices)
    return layout.cell_heights(np.sum(layout.mean_normals * (shape - layout.mean), axis=1) + extra)


def _plain_cell_means(layout, values):
    return (np.bincount(layout.cells, values, layout.n_cells)
            / np.bincount(layout.cells, minlength=layout.n_cells))


def test_a_face_moved_a_little_keeps_its_surface(default_model):
    """A fit whose pose is a few degrees off measures the face tilted about the nose: the
    surface takes that rigid part out, so the heights are those of the face itself."""
    from pointface.pose import rotation_matrix

    layout = surface_layout(default_model)
    rng = np.random.default_rng(4)
    shape = default_model.instance(np.clip(rng.standard_normal(default_model.n_components), -2, 2),
                                   vertices=layout.vertices)
    tip = default_model.mean[default_model.nose_tip]
    moved = (shape - tip) @ rotation_matrix(4.0, -3.0, 2.0).T + tip + [1.0, -1.5, 2.0]

    def heights(points):
        return np.sum(layout.mean_normals * (points - layout.mean), axis=1)

    plain = np.abs(_plain_cell_means(layout, heights(moved)) - _plain_cell_means(layout, heights(shape)))
    kept = np.abs(layout.cell_heights(heights(moved)) - layout.cell_heights(heights(shape)))
    assert np.percentile(plain, 90) > 3.0, plain.max()  # the motion does move the cells
    assert np.percentile(kept, 90) < 0.3 and kept.max() < 1.0, (np.percentile(kept, 90), kept.max())


def test_the_surface_takes_the_whole_meshs_normals_from_the_triangles_around_it(default_model):
    """The layout builds a fitted instance's normals on the triangles around its vertices only:
    they must be the whole mesh's normals there, to the bit."""
    from pointface.mesh import vertex_normals

    layout = surface_layout(default_model)
    shape = default_model.instance(np.linspace(-2, 2, default_model.n_components))
    whole = vertex_normals(shape, default_model.triangles)[layout.vertices]
    assert np.array_equal(layout.normals(shape[layout.around])[layout.at], whole)
    assert np.array_equal(layout.mean_normals, vertex_normals(default_model.mean,
                                                              default_model.triangles)[layout.vertices])
    # and the instance on those vertices alone is the whole instance's there
    alpha, beta = np.linspace(-2, 2, default_model.n_components), None
    assert np.array_equal(default_model.instance(alpha, beta, vertices=layout.around), shape[layout.around])


def test_the_population_of_surfaces_has_no_rigid_part(default_model):
    """The gate's population covariance is made of surfaces like the fits' (the rigid part out),
    and the space it is compared in is what the rigid part leaves."""
    from pointface.fitting.identity_surface import rigid_motion, surface_population_covariance

    layout = surface_layout(default_model)
    rigid = rigid_motion(layout.mean - default_model.mean[default_model.nose_tip], layout.mean_normals,
                         layout.cells, layout.n_cells)
    population = surface_population_covariance(default_model)
    assert np.abs(population @ rigid).max() < 1e-9 * np.abs(population).max()
    assert layout.space.shape == (layout.n_cells, layout.n_cells - 6)
    assert np.abs(layout.space.T @ rigid).max() < 1e-9


@pytest.mark.parametrize("rotation", [(0.0, 30.0, 0.0), (-20.0, -25.0, 15.0)])
def test_with_the_true_pose_and_shape_the_surface_is_the_true_one(default_model, rotation):
    """The geometry alone (pose conventions, normals, facing, cells): a face turned 25-30 deg,
    measured with its own pose and coefficients, gives its own heights."""
    from pointface.camera import KINECT_V1
    from pointface.depth import DepthMap, check_depth_map
    from pointface.fitting.identity_surface import identity_surface
    from pointface.synth import SensorModel, synthesize

    rng = np.random.default_rng(2)
    alpha = np.clip(rng.standard_normal(default_model.n_components), -2, 2)
    pose = Pose(rotation, (0.0, 0.0, 750.0))
    noiseless = SensorModel(noise=False, quantise=False, holes=False)
    depth, _ = synthesize(default_model, rng=rng, coefficients=alpha, pose=pose, sensor=noiseless)
    face = DepthMap(check_depth_map(depth), KINECT_V1)
    measured = identity_surface(face, default_model, pose, alpha)
    error = np.abs(measured - _true_heights(default_model, alpha))
    assert np.median(error) < 0.2 and error.max() < 1.5, (np.median(error), error.max())


def test_the_surface_measures_what_the_model_cannot_make(default_model):
    """A face with a bump on the forehead that no combination of the model's components makes:
    the fitted coefficients miss it, the identity surface measures it from the scan."""
    from dataclasses import replace

    from pointface.camera import KINECT_V1
    from pointface.depth import DepthMap, check_depth_map, preprocess
    from pointface.mesh import vertex_normals
    from pointface.synth import synthesize

    m = default_model
    rel = m.mean - m.mean[m.nose_tip]
    # a bump below the 3 mm clip of the detail, so that all of it can be measured
    bump = 2.5 * np.exp(-((rel[:, 0] / 12.0) ** 2 + ((rel[:, 1] - 55.0) / 12.0) ** 2) / 2)
    bumped = replace(m, mean=m.mean + bump[:, None] * vertex_normals(m.mean, m.triangles))
    rng = np.random.default_rng(5)
    alpha = np.clip(rng.standard_normal(m.n_components), -2, 2)
    depth, _ = synthesize(bumped, rng=rng, coefficients=alpha)
    result = fit(preprocess(DepthMap(check_depth_map(depth), KINECT_V1)), m, FitOptions(components=20))
    assert result.ok, result.reasons
    layout = surface_layout(m)
    bump_cells = _plain_cell_means(layout, bump[layout.vertices])
    truth = _true_heights(m, alpha, bump[layout.vertices])
    measured = np.asarray(result.identity_surface)
    model_only = _true_heights(m, result.shape_coefficients)
    on = bump_cells > 1.0
    assert on.sum() >= 3
    error, model_error = (np.abs(x[on] - truth[on]).mean() for x in (measured, model_only))
    print(f"bump cells: identity surface {error:.2f} mm off, the fitted model {model_error:.2f} mm")
    assert error < 0.65 * model_error and error < 1.0
    assert np.abs(measured - truth)[bump_cells < 0.1].mean() < 1.0  # and nothing where none is


def test_real_frames_of_one_person_are_nearer_than_another_persons(default_model):
    """Four real Kinect v2 frames of two people (data/people: other expressions and head turns):
    each frame's nearest other frame by identity surface is its own person's."""
    from pointface.pipeline import fit_file

    frames = [PEOPLE / p / f for p in ("person01", "person03") for f in ("01.png", "15.png")]
    surfaces = []
    for path in frames:
        result, _ = fit_file(path, default_model)
        assert result.ok, (path, result.reasons)
        surfaces.append(result.identity_surface)
    X = np.array(surfaces)
    distances = np.linalg.norm(X[:, None] - X[None], axis=2)
    np.fill_diagonal(distances, np.inf)
    assert distances.argmin(axis=1).tolist() == [1, 0, 3, 2], distances.round(1)


def _result(surface=(), coefficients=(1.0, 2.0, 3.0)):
    return FitResult(tuple(coefficients), (), Pose(), {"relative_error_percent": 1.0}, {},
                     "gauss-newton", "m", "default", "abc", {"fit_s": 0.1},
                     checks={"inlier_share": 0.9, "robust_residual_mm": 1.0},
                     identity_surface=tuple(surface),
                     identity_surface_version=SURFACE_VERSION if len(surface) else 0)


SETTINGS = {"model_path": "default", "model_fingerprint": "abc", "method": "gauss-newton",
            "components": 3, "band": "auto", "intrinsics": "auto", "identity": "surface",
            "surface_version": SURFACE_VERSION}


def test_a_surface_gallery_compares_surfaces_and_refuses_fits_without_one(tmp_path):
    g = Gallery(tmp_path / "g.sqlite")
    assert g.identity() == "surface"  # a new gallery
    g.enrol("alice", [("a.png", "h1", _result([1, 2, 3, 4])), ("b.png", "h2", _result([1, 2, 3, 5]))],
            SETTINGS)
    X, y, _ = g.samples()
    assert X.tolist() == [[1, 2, 3, 4], [1, 2, 3, 5]] and g.identity() == "surface"
    assert "s4" in g.to_frame().columns
    with pytest.raises(GalleryError, match="c.png: not enrolled: no identity surface"):
        g.enrol("bob", [("c.png", "h3", _result())], SETTINGS)
    old = FitResult.from_dict({**_result([1, 2, 3, 6]).to_dict(), "identity_surface_version": None})
    assert old.identity_surface_version == 1  # JSON written before versions were recorded
    with pytest.raises(GalleryError, match="d.png: not enrolled: an identity surface of version 1"):
        g.enrol("bob", [("d.png", "h4", old)], SETTINGS)
    with pytest.raises(GalleryError, match="identity surface, not coefficients"):
        g.enrol("bob", [("c.png", "h3", _result([1, 2, 3, 6]))], {**SETTINGS, "identity": "coefficients"})


def _schema_2_gallery(path):
    """A gallery as pointface wrote it before the identity surface (schema 2)."""
    from pointface.recognition.gallery import APPLICATION_ID, SCHEMA

    db = sqlite3.connect(path)
    db.executescript(SCHEMA.replace("    surface TEXT NOT NULL DEFAULT '[]',\n", ""))
    db.executescript(f"""
        PRAGMA application_id = {APPLICATION_ID}; PRAGMA user_version = 2;
        INSERT INTO meta VALUES ('schema_version', '2'), ('generation', '1'), ('settings',
            '{{"model_path": "default", "model_fingerprint": "abc", "components": 3}}');
        INSERT INTO people VALUES (1, 'alice', 'then');
        INSERT INTO scans(person_id, path, sha256, coefficients, pose, metrics, method,
            model_fingerprint, fitted_at) VALUES
            (1, 'a.png', 'h1', '[1, 2, 3]', '{{}}', '{{}}', 'gauss-newton', 'abc', 'then');
    """)
    db.close()


def _columns(path):
    db = sqlite3.connect(path)
    try:
        return {r[1] for r in db.execute("PRAGMA table_info(scans)")}
    finally:
        db.close()


def test_an_older_gallery_keeps_comparing_coefficients_and_gains_the_column_when_changed(tmp_path):
    path = tmp_path / "old.sqlite"
    _schema_2_gallery(path)
    assert "surface" not in _columns(path)
    readonly = Gallery(path, readonly=True)
    assert readonly.identity() == "coefficients" and readonly.samples()[0].tolist() == [[1, 2, 3]]
    readonly.close()
    g = Gallery(path)  # opened for writing, only read: still the old schema
    assert g.samples()[0].tolist() == [[1, 2, 3]]
    assert int(g.db.execute("PRAGMA user_version").fetchone()[0]) == 2
    with pytest.raises(GalleryError, match="compares identity coefficients, not surface"):
        g.enrol("bob", [("b.png", "h2", _result([1, 2, 3, 4]))], SETTINGS)
    g.enrol("bob", [("b.png", "h2", _result([1, 2, 3, 4]))], {**SETTINGS, "identity": "coefficients"})
    assert int(g.db.execute("PRAGMA user_version").fetchone()[0]) == 3 and "surface" in _columns(path)
    assert g.identity() == "coefficients" and g.samples()[0].tolist() == [[1, 2, 3], [1, 2, 3]]


def test_a_cached_identifier_that_is_not_one_pointface_wrote_is_retrained(tmp_path):
    """A gallery is data from a file: a cached SVM with an unknown kernel or non-finite values
    is refused when read (and retrained), never computed with."""
    import json

    from pointface.recognition.classifiers import SVMClassifier, classifier_from_state, get_state

    rng = np.random.default_rng(0)
    X = np.concatenate([rng.normal(c, 0.1, (5, 3)) for c in (0, 1, 2)])
    y = np.repeat(["a", "b", "c"], 5)
    params, arrays = get_state(SVMClassifier(kernel="linear").fit(X, y))
    for bad_params, bad_arrays in (
            ({**params, "params": {**params["params"], "kernel": "bogus"}}, arrays),
            (params, {**arrays, "dual_coef_": np.full_like(arrays["dual_coef_"], np.nan)}),
            (params, {**arrays, "support_": np.array(3)})):
        with pytest.raises(ValueError, match="not a stored classifier"):
            classifier_from_state(json.loads(json.dumps(bad_params)), bad_arrays)


def test_a_surface_gallery_compares_in_the_surfaces_space_also_from_its_cache(tmp_path, default_model):
    """The gallery's identifier compares surfaces without their rigid directions (98 of the
    default model's 104), when trained and when read back from the cache; a cached identifier
    without that space (as pointface cached them before) is retrained, not used."""
    import io
    import json
    from dataclasses import replace

    rng = np.random.default_rng(3)
    n = surface_layout(default_model).n_cells
    settings = {**SETTINGS, "model_fingerprint": default_model.fingerprint, "components": 3}
    g = Gallery(tmp_path / "g.sqlite")
    for person in ("alice", "bob"):
        centre = rng.normal(0, 2, n)
        fits = [replace(_result(centre + rng.normal(0, 0.3, n)), model_fingerprint=default_model.fingerprint)
                for _ in range(4)]
        g.enrol(person, [(f"{person}{i}.png", f"{person}{i}", fit) for i, fit in enumerate(fits)], settings)
    assert g.identifier("whitened", 0.05, default_model).space_.shape == (n, n - 6)
    assert g.identifier("whitened", 0.05, default_model).space_.shape == (n, n - 6)  # cached
    params, arrays = g.identifier("whitened", 0.05, default_model).get_state()
    arrays.pop("space")  # a state written before surfaces had their space
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    g.db.execute("UPDATE identifiers SET params = ?, arrays = ? WHERE name = 'whitened'",
                 (json.dumps(params), buffer.getvalue()))
    g.db.commit()
    assert g.identifier("whitened", 0.05, default_model).space_.shape == (n, n - 6)


def test_a_gallery_of_older_identity_surfaces_is_refused_with_one_line(tmp_path):
    """Surfaces of another definition do not compare: the gallery says so instead of answering."""
    from pointface.fitting.identity_surface import SURFACE_VERSION

    import json
    from dataclasses import replace

    g = Gallery(tmp_path / "g.sqlite")  # as an older pointface wrote it
    older = replace(_result([1, 2, 3, 4]), identity_surface_version=SURFACE_VERSION - 1)
    g.enrol("alice", [("a.png", "h1", older)], {**SETTINGS, "surface_version": SURFACE_VERSION - 1})
    message = f"identity surfaces of version {SURFACE_VERSION - 1}, this pointface measures version"
    with pytest.raises(GalleryError, match=message):
        g.check_settings({**SETTINGS, "surface_version": SURFACE_VERSION})
    with pytest.raises(GalleryError, match=message):  # from Python, without the CLI's checks
        g.identifier("whitened", 0.05)
    unversioned = Gallery(tmp_path / "u.sqlite")  # surfaces enrolled before versions: version 1
    unversioned.enrol("alice", [("a.png", "h1", older)], {**SETTINGS, "surface_version": SURFACE_VERSION - 1})
    stored = {k: v for k, v in unversioned.settings().items() if k != "surface_version"}
    unversioned.db.execute("UPDATE meta SET value = ? WHERE key = 'settings'", (json.dumps(stored),))
    unversioned.db.commit()
    with pytest.raises(GalleryError, match="identity surfaces of version 1,"):
        unversioned.check_settings({**SETTINGS, "surface_version": SURFACE_VERSION})


def test_a_fit_table_of_older_identity_surfaces_is_refused():
    """A table written before the surface's version was recorded holds version 1 surfaces: the
    protocol refuses to compare them with this version's population (one line)."""
    import pandas as pd

    from pointface.errors import InputError
    from pointface.evaluation import open_set_protocol
    from pointface.fitting.identity_surface import SURFACE_VERSION

    table = pd.DataFrame({"scan": ["a.png", "b.png"], "person": ["alice", "bob"], "status": "ok",
                          "quality": 1.0, "s1": [1.0, 2.0], "s2": [0.5, 0.1]})
    with pytest.raises(InputError, match=f"version 1, this pointface measures version {SURFACE_VERSION}"):
        open_set_protocol(table)
    mixed = table.assign(surface_version=[SURFACE_VERSION, np.nan])
    with pytest.raises(InputError, match=f"version 1 and {SURFACE_VERSION}"):
        open_set_protocol(mixed)
