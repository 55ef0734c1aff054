import json
import sqlite3
import threading
from pathlib import Path

import numpy as np
from PIL import Image
import pytest
from click.testing import CliRunner
from sklearn.utils.estimator_checks import check_estimator

from pointface.cli import cli
from pointface.errors import GalleryError
from pointface.evaluation import open_set_protocol
from pointface.fitting import FitResult
from pointface.pose import Pose
from pointface.recognition import (CLASSIFIERS, Gallery, Identifier, MinimumDistanceClassifier,
                                   SVMClassifier, WeightedDistanceClassifier,
                                   WhitenedDistanceClassifier, make_classifier)
from pointface.recognition.classifiers import classifier_from_state, get_state


def _people(n_people=4, n_scans=6, noise=0.15, seed=0, k=10):
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, 1, (n_people, k))
    X = np.concatenate([c + rng.normal(0, noise, (n_scans, k)) for c in centres])
    y = np.repeat([f"p{i}" for i in range(n_people)], n_scans)
    return X, y


@pytest.mark.parametrize("estimator", [MinimumDistanceClassifier(), WeightedDistanceClassifier(),
                                       WhitenedDistanceClassifier(), SVMClassifier(kernel="linear")])
def test_sklearn_estimator_checks(estimator):
    # The fits' quality weights are reliabilities, not repeat counts: a scan weighted 2 is not two
    # scans (the effective number of scans and the covariance's degrees of freedom differ).
    check_estimator(estimator, expected_failed_checks={
        "check_sample_weight_equivalence_on_dense_data": "reliability weights, not repeat counts"})


@pytest.mark.parametrize("name", list(CLASSIFIERS))
def test_classifiers_separate_people_and_survive_their_state(name):
    X, y = _people()
    clf = make_classifier(name).fit(X[::2], y[::2])
    assert (clf.predict(X[1::2]) == y[1::2]).mean() == 1.0
    assert clf.class_scores(X[:3]).shape == (3, 4)
    params, arrays = get_state(clf)
    json.dumps(params)  # plain data
    again = classifier_from_state(json.loads(json.dumps(params)), arrays)
    assert np.allclose(again.class_scores(X), clf.class_scores(X))


@pytest.mark.parametrize("kernel", ["linear", "quadratic", "polynomial"])
def test_svm_decision_values_are_scikit_learns(kernel):
    """The SVMs' scores are computed from stored support vectors, not by scikit-learn: they must
    be what scikit-learn's own SVC says."""
    from sklearn.svm import SVC

    from pointface.recognition.classifiers import KERNELS

    X, y = _people(noise=0.6)
    clf = SVMClassifier(kernel=kernel).fit(X, y)
    reference = SVC(C=clf.C, gamma=clf.gamma_, **KERNELS[kernel]).fit(X, y == "p2")
    assert np.allclose(clf.class_scores(X)[:, 2], reference.decision_function(X), atol=1e-6)


@pytest.mark.parametrize("name", list(CLASSIFIERS))
def test_stranger_rejected_by_every_classifier_even_with_one_person_enrolled(name):
    X, y = _people(n_people=5, n_scans=8, noise=0.15)
    for enrolled in (["p0"], ["p0", "p1", "p2", "p3"]):
        known = np.isin(y, enrolled)
        identifier = Identifier(name).fit(X[known], y[known])
        strangers = identifier.identify(X[y == "p4"])
        assert all(m.person is None for m in strangers), (enrolled, strangers[0])
        genuine = identifier.identify(X[known])
        assert np.mean([m.person == t for m, t in zip(genuine, y[known])]) >= 0.85


def test_gate_threshold_is_calibrated_to_the_target_false_rejection():
    X, y = _people(n_people=6, n_scans=40, noise=0.3, seed=3)
    train = np.tile(np.arange(40) < 20, 6)
    identifier = Identifier("whitened", target_frr=0.1).fit(X[train], y[train])
    rejected = np.mean([m.person is None for m in identifier.identify(X[~train])])
    assert 0.02 <= rejected <= 0.25


def test_directions_no_identity_has_add_no_evidence():
    """Identity surfaces have 6 directions (the rigid part) in which every one of them is 0.
    Given the space they live in, the gate judges them as if those directions did not exist;
    without it "anyone" would be widened there and every evidence gain a constant."""
    X, y = _people(n_people=5, n_scans=8, noise=0.3, seed=7)
    train = np.tile(np.arange(8) < 5, 5)
    rng = np.random.default_rng(1)
    H = rng.normal(0, 1, (X.shape[1], 4))
    population = H @ H.T  # of a lower rank than the space, like a model's
    padded = np.concatenate([X, np.zeros((len(X), 6))], axis=1)
    padded_population = np.zeros((16, 16))
    padded_population[:10, :10] = population
    space = np.eye(16)[:, :10]
    plain = Identifier("whitened", population_covariance=population).fit(X[train], y[train])
    given = Identifier("whitened", population_covariance=padded_population, space=space).fit(
        padded[train], y[train])
    np.testing.assert_allclose(given.evidence(padded[~train]), plain.evidence(X[~train]), atol=1e-6)
    assert given.threshold_ == pytest.approx(plain.threshold_, abs=1e-6)
    assert given.n_features_in_ == 16
    restored = Identifier.from_state(*given.get_state())
    np.testing.assert_allclose(restored.evidence(padded[~train]), given.evidence(padded[~train]))
    with pytest.raises(ValueError, match="orthonormal"):
        Identifier("whitened", space=2 * space).fit(padded[train], y[train])


def test_fused_frames_answer_once():
    X, y = _people(noise=0.4)
    identifier = Identifier("whitened").fit(X[::2], y[::2])
    match = identifier.identify_fused(X[1::2][y[1::2] == "p1"])
    assert match.person == "p1"


def test_fused_frames_of_a_stranger_are_rejected_as_often_as_single_frames():
    """Six frames of a stranger near an enrolled person: fused, they must not look closer to
    that person than one frame does (their mean identity, judged like one frame, did: its noise
    averages out, so 27 % of such sequences were rejected against 51 % of single frames)."""
    single, fused, genuine = [], [], []
    for seed in range(30):
        X, y = _people(n_people=6, n_scans=12, noise=0.3, seed=seed)
        train = np.tile(np.arange(12) < 6, 6)
        identifier = Identifier("whitened").fit(X[train], y[train])
        rng = np.random.default_rng(100 + seed)
        near = X[(y == "p1") & train].mean(0) + 1.2 * rng.normal(0, 1, X.shape[1]) / np.sqrt(X.shape[1])
        stranger = near + rng.normal(0, 0.3, (6, X.shape[1]))
        single.append(np.mean([m.person is None for m in identifier.identify(stranger)]))
        fused.append(identifier.identify_fused(stranger).person is None)
        genuine.append(identifier.identify_fused(X[(y == "p1") & ~train]).person == "p1")
    assert np.mean(fused) >= np.mean(single) - 0.1, (np.mean(fused), np.mean(single))
    assert np.mean(genuine) >= 0.9


def _result(coefficients, fingerprint="abc", status="ok", residual_mm=1.0, noise_factor=1.0):
    return FitResult(tuple(map(float, coefficients)), (), Pose(), {"relative_error_percent": 1.0}, {},
                     "gauss-newton", "m", "default", fingerprint, {"fit_s": 0.1}, status=status,
                     checks={"inlier_share": 0.9, "robust_residual_mm": residual_mm,
                             "noise_factor": noise_factor})


SETTINGS = {"model_path": "default", "model_fingerprint": "abc", "method": "gauss-newton",
            "components": 3, "band": "auto", "intrinsics": "auto"}


def test_gallery_transactions_duplicates_and_settings_checks(tmp_path):
    g = Gallery(tmp_path / "g.sqlite")
    added, dup = g.enrol("alice", [("a.png", "h1", _result([1, 2, 3])), ("b.png", "h2", _result([1, 2, 4]))], SETTINGS)
    assert added == 2 and not dup
    added, dup = g.enrol("alice", [("a.png", "h1", _result([1, 2, 3]))], SETTINGS)
    assert added == 0 and dup == ["a.png"]
    with pytest.raises(GalleryError, match="fitted with model"):
        g.enrol("bob", [("c.png", "h3", _result([0, 0, 0]))], {**SETTINGS, "model_fingerprint": "zzz"})
    with pytest.raises(GalleryError, match="c.png: not enrolled: fitted with another model"):
        g.enrol("bob", [("c.png", "h3", _result([0, 0, 0], fingerprint="zzz"))], SETTINGS)
    with pytest.raises(GalleryError, match="2 coefficients, the gallery has 3"):
        g.enrol("bob", [("c.png", "h3", _result([0, 0]))], SETTINGS)
    with pytest.raises(GalleryError, match="not ok"):
        g.enrol("bob", [("c.png", "h3", _result([0, 0, 0], status="no-face"))], SETTINGS)
    with pytest.raises(GalleryError, match="a2.png: not enrolled: the same file is enrolled for alice"):
        g.enrol("bob", [("c.png", "h3", _result([0, 0, 0])), ("a2.png", "h1", _result([1, 2, 3]))], SETTINGS)
    with pytest.raises(GalleryError, match="components 3, not 10"):
        g.check_settings({**SETTINGS, "components": 10})
    with pytest.raises(GalleryError, match="band auto"):
        g.check_settings({**SETTINGS, "band": [700, 800]})
    with pytest.raises(GalleryError, match="intrinsics auto, not kinect-v2; leave --intrinsics out"):
        g.check_settings({**SETTINGS, "intrinsics": "kinect-v2"})
    assert [p for p, _ in g.people()] == ["alice"]  # the refused enrolments left nothing behind
    X, y, w = g.samples()
    assert X.shape == (2, 3) and list(y) == ["alice", "alice"] and np.all((w > 0) & (w <= 1))
    assert g.remove("alice") == 2
    with pytest.raises(GalleryError, match="no person 'alice'"):
        g.remove("alice")


def test_a_file_held_by_two_people_in_an_older_gallery_is_still_a_duplicate_for_either(tmp_path):
    """Galleries from before the same-file refusal may hold one file under two people:
    enrolling it again for either is a duplicate, not an error; for a third person, refused."""
    g = Gallery(tmp_path / "g.sqlite")
    g.enrol("alice", [("a.png", "h1", _result([1, 2, 3]))], SETTINGS)
    g.enrol("bob", [("b.png", "h2", _result([3, 2, 1]))], SETTINGS)
    g.db.execute("UPDATE scans SET sha256 = 'h1' WHERE path = 'b.png'")  # as an older one could
    assert g.enrol("bob", [("b.png", "h1", _result([3, 2, 1]))], SETTINGS) == (0, ["b.png"])
    assert g.enrol("alice", [("a.png", "h1", _result([1, 2, 3]))], SETTINGS) == (0, ["a.png"])
    with pytest.raises(GalleryError, match="the same file is enrolled for alice, bob"):
        g.enrol("carol", [("c.png", "h1", _result([0, 1, 0]))], SETTINGS)


def test_an_ok_fit_too_noisy_to_enrol_is_refused_and_the_limit_grows_with_range(tmp_path):
    """A first choice may pass at up to 3.0 mm (quality.py) and be identified; enrolment takes
    2.5 mm, times the noise factor of the fit's range."""
    g = Gallery(tmp_path / "g.sqlite")
    noisy = _result([1, 2, 3], residual_mm=2.8)
    with pytest.raises(GalleryError, match=r"b.png: not enrolled: the fit is ok but too noisy to enrol "
                                           r"\(robust residual 2.80 mm, enrolment takes at most 2.50 mm"):
        g.enrol("alice", [("a.png", "h1", _result([1, 2, 3])), ("b.png", "h2", noisy)], SETTINGS)
    assert not g.people()  # all or nothing
    far = _result([1, 2, 3], residual_mm=2.8, noise_factor=1.2)  # limit 3.0 mm there
    assert g.enrol("alice", [("a.png", "h1", far)], SETTINGS) == (1, [])


def test_interrupted_enrolment_leaves_gallery_unchanged(tmp_path):
    g = Gallery(tmp_path / "g.sqlite")
    g.enrol("alice", [("a.png", "h1", _result([1, 2, 3]))], SETTINGS)

    class Broken:
        ok = True
        status = "ok"
        model_fingerprint = "abc"
        shape_coefficients = (1.0, 2.0, 3.0)
        checks = {"robust_residual_mm": 1.0}
        pose = property(lambda self: (_ for _ in ()).throw(RuntimeError("interrupted")))

    with pytest.raises(RuntimeError):
        g.enrol("bob", [("b.png", "h2", _result([0, 1, 2])), ("c.png", "h3", Broken())], SETTINGS)
    assert [p for p, _ in g.people()] == ["alice"] and len(g.samples()[0]) == 1


def _enrol_people(g, names, seed=0, scans=4):
    rng = np.random.default_rng(seed)
    centres = {}
    for n, name in enumerate(names):
        centres[name] = rng.normal(0, 1.5, 3)
        g.enrol(name, [(f"{name}{s}.png", f"{name}-{seed}-{s}", _result(centres[name] + rng.normal(0, 0.1, 3)))
                       for s in range(scans)], SETTINGS)
    return centres


def test_removed_person_and_new_enrolment_retrain_the_cached_identifier(tmp_path):
    """The issue's case: enrol alice and bob, remove bob, enrol carol: carol is carol (rowids
    are reused by SQLite; the cache key must not be built from them)."""
    g = Gallery(tmp_path / "g.sqlite")
    centres = _enrol_people(g, ["alice", "bob"])
    assert g.identifier("whitened", 0.05).identify(centres["bob"])[0].person == "bob"
    g.remove("bob")
    carol = _enrol_people(g, ["carol"], seed=5)["carol"]
    assert g.identifier("whitened", 0.05).identify(carol)[0].person == "carol"
    again = Gallery(tmp_path / "g.sqlite", create=False, readonly=True)
    assert sorted(again.identifier("whitened", 0.05).classes_) == ["alice", "carol"]


def test_a_pickle_planted_in_the_gallery_is_never_loaded(tmp_path):
    import pickle

    marker = tmp_path / "marker"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    path = tmp_path / "g.sqlite"
    g = Gallery(path)
    centres = _enrol_people(g, ["alice", "bob"])
    g.identifier("whitened", 0.05)
    g.db.execute("UPDATE identifiers SET arrays = ?", (pickle.dumps(Payload()),))
    g.close()
    match = Gallery(path, readonly=True).identifier("whitened", 0.05).identify(centres["alice"])[0]
    assert match.person == "alice" and not marker.exists()


def test_a_foreign_database_is_refused_untouched(tmp_path):
    other = tmp_path / "other-app.sqlite"
    db = sqlite3.connect(other)
    db.execute("CREATE TABLE invoices (id INTEGER PRIMARY KEY, total REAL)")
    db.commit()
    db.close()
    before = other.read_bytes()
    out = CliRunner().invoke(cli, ["gallery", "list", "--db", str(other)])
    assert out.exit_code == 2 and "not a pointface gallery" in out.output
    assert "Traceback" not in out.output and out.output.count("\n") == 1
    with pytest.raises(GalleryError, match="not a pointface gallery"):
        Gallery(other)  # not even when enrolling
    assert other.read_bytes() == before
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(GalleryError, match="not a pointface gallery"):
        Gallery(bad)


def test_a_gallery_this_user_cannot_write_is_called_read_only_and_still_read(tmp_path, monkeypatch):
    g = Gallery(tmp_path / "g.sqlite")
    g.enrol("alice", [("a.png", "h1", _result([1, 2, 3]))], SETTINGS)
    g.close()
    import pointface.recognition.gallery as gallery_module

    real_access = gallery_module.os.access
    # as root every file is writable: pretend to be a user the file's mode keeps out
    monkeypatch.setattr(gallery_module.os, "access",
                        lambda path, mode: False if mode & gallery_module.os.W_OK else real_access(path, mode))
    out = CliRunner().invoke(cli, ["gallery", "remove", "alice", "--db", str(tmp_path / "g.sqlite")])
    assert out.exit_code == 2 and out.output.count("\n") == 1
    assert "g.sqlite: the gallery is read-only here" in out.output
    assert [p for p, _ in Gallery(tmp_path / "g.sqlite", readonly=True).people()] == ["alice"]


def test_enrolling_no_one_creates_no_gallery_and_an_empty_export_has_a_header(tmp_path):
    out = CliRunner().invoke(cli, ["enrol", " ", "x.png", "--db", str(tmp_path / "g.sqlite")])
    assert out.exit_code == 2 and "non-empty name" in out.output
    assert not list(tmp_path.iterdir())
    g = Gallery(tmp_path / "g.sqlite")
    g.enrol("alice", [("a.png", "h1", _result([1, 2, 3]))], SETTINGS)
    g.remove("alice")
    out = CliRunner().invoke(cli, ["gallery", "export", str(tmp_path / "fits.csv"), "--db", str(tmp_path / "g.sqlite")])
    assert out.exit_code == 0
    import pandas as pd

    table = pd.read_csv(tmp_path / "fits.csv")
    assert len(table) == 0 and list(table.columns[:3]) == ["person", "path", "sha256"]


def test_a_pointface_01_gallery_keeps_its_fits_and_loses_its_pickles(tmp_path):
    path = tmp_path / "old.sqlite"
    db = sqlite3.connect(path)
    db.executescript("""
        CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
        CREATE TABLE people (id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, created TEXT NOT NULL);
        CREATE TABLE scans (id INTEGER PRIMARY KEY, person_id INTEGER NOT NULL, path TEXT NOT NULL,
            sha256 TEXT NOT NULL, coefficients TEXT NOT NULL, pose TEXT NOT NULL, metrics TEXT NOT NULL,
            method TEXT NOT NULL, model_fingerprint TEXT NOT NULL, fitted_at TEXT NOT NULL,
            UNIQUE (person_id, sha256));
        CREATE TABLE classifiers (name TEXT PRIMARY KEY, content TEXT NOT NULL, threshold REAL NOT NULL,
            blob BLOB NOT NULL);
        INSERT INTO meta VALUES ('schema_version', '1');
        INSERT INTO people VALUES (1, 'alice', 'then');
        INSERT INTO scans VALUES (1, 1, 'a.png', 'h', '[1, 2, 3]', '{}', '{}', 'gauss-newton', 'abc', 'then');
        INSERT INTO classifiers VALUES ('svm', 'x', 0, x'80');
    """)
    db.close()
    assert Gallery(path, readonly=True).samples()[0].tolist() == [[1, 2, 3]]
    g = Gallery(path)
    assert g.samples()[0].tolist() == [[1, 2, 3]]
    assert "classifiers" not in {r[0] for r in g.db.execute("SELECT name FROM sqlite_master")}
    # it compares coefficients, as it always did, and cannot be switched to identity surfaces
    # (its scans have none)
    with pytest.raises(GalleryError, match="compares identity coefficients, not surface"):
        g.enrol("bob", [("b.png", "h2", _result([1, 2, 4]))], {**SETTINGS, "identity": "surface"})
    assert g.identity() == "coefficients" and g.samples()[0].tolist() == [[1, 2, 3]]


def test_corrupt_cells_are_one_line_errors(tmp_path):
    g = Gallery(tmp_path / "g.sqlite")
    _enrol_people(g, ["alice"])
    g.db.execute("UPDATE scans SET coefficients = 'nonsense' WHERE id = 1")
    with pytest.raises(GalleryError, match="coefficients.*not a list of numbers"):
        g.samples()
    g.db.execute("UPDATE meta SET value = '{bad' WHERE key = 'settings'")
    with pytest.raises(GalleryError, match="settings are not readable"):
        g.settings()


def test_two_processes_create_and_enrol_at_once(tmp_path):
    path = tmp_path / "new" / "g.sqlite"
    errors = []
    start = threading.Barrier(4)

    def worker(i):
        try:
            start.wait()
            g = Gallery(path)
            for j in range(5):
                g.enrol(f"p{i}", [(f"{i}-{j}.png", f"h{i}-{j}", _result([i, j, 0]))], SETTINGS)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert not errors and len(Gallery(path).samples()[0]) == 20
    assert sorted(p.name for p in path.parent.iterdir()) == ["g.sqlite", "g.sqlite-shm", "g.sqlite-wal"] or \
        [p.name for p in path.parent.iterdir() if p.name.endswith(".new")] == []


def test_names_are_stored_as_given_and_printed_escaped(tmp_path):
    db = tmp_path / "g.sqlite"
    g = Gallery(db)
    g.enrol("eve\nmallory\t3 scan(s)", [("e.png", "h", _result([1, 2, 3]))], SETTINGS)
    assert g.people()[0][0] == "eve\nmallory\t3 scan(s)"
    out = CliRunner().invoke(cli, ["gallery", "list", "--db", str(db)])
    people_lines = out.output.splitlines()[1:]
    assert people_lines == ["eve\\nmallory\\t3 scan(s)\t1 scan(s)"]


def test_protocol_on_separable_people():
    import pandas as pd

    X, y = _people(n_people=5, n_scans=10)
    fits = pd.DataFrame({"person": y, "scan": [f"{p}/{i}" for p, i in zip(y, np.tile(np.arange(10), 5))],
                         "status": "ok", "quality": 1.0,
                         **{f"a{i + 1}": X[:, i] for i in range(X.shape[1])}})
    fits.loc[3, "status"] = "no-face"
    summary, scores = open_set_protocol(fits, classifiers=["min-distance", "whitened", "svm-linear"],
                                        identity="coefficients")
    summary = summary.set_index("classifier")
    assert (summary.rank1 == 1.0).all() and (summary.folds == 5).all()
    assert (summary.strangers_rejected == 1.0).all()
    assert not scores.scan.eq("p0/3").any()  # a failed fit is neither enrolled nor a probe
    # every well-fitted frame of the stranger is probed, the enrolled ones of the others are not
    assert summary.stranger_probes["whitened"] == 49
    assert summary.known_probes["whitened"] == (40 - 20) + 4 * (39 - 20)
    # a fit ok but too noisy to enrol is probed and the next clean frame enrolled in its place
    fits["enrollable"] = 1.0
    fits.loc[0, "enrollable"] = 0.0
    fits.loc[1, "enrollable"] = np.nan  # a row resumed from a table without the column
    _, scores = open_set_protocol(fits, classifiers=["whitened"], identity="coefficients")
    known = scores[scores.enrolled]
    assert known.scan.eq("p0/0").sum() == 4 and not known.scan.eq("p0/6").any()
    assert not known.scan.eq("p0/1").any()  # enrolled: unmarked rows count as enrollable


def test_enrol_identify_cli_end_to_end(tmp_path):
    runner = CliRunner()
    db = str(tmp_path / "g.sqlite")
    out = runner.invoke(cli, ["identify", str(tmp_path / "x.png"), "--db", db])
    assert out.exit_code == 2 and "no gallery" in out.output
    for person, coefficients in (("alice", "2,1,-1,0.5"), ("bob", "-1,2,1,-1")):
        for seed in range(3):
            runner.invoke(cli, ["synth", str(tmp_path / f"{person}{seed}.png"), "--seed", str(seed + (10 if person == "bob" else 0)),
                                "--coefficients", coefficients])
    (tmp_path / "junk.png").write_bytes(b"junk")
    out = runner.invoke(cli, ["enrol", "alice", str(tmp_path / "alice0.png"), str(tmp_path / "alice1.png"),
                              str(tmp_path / "junk.png"), "--db", db])
    assert out.exit_code == 0 and "enrolled 2 scan(s) of alice" in out.output and "skipped" in out.output
    out = runner.invoke(cli, ["enrol", "alice", str(tmp_path / "alice0.png"), "--db", db])
    assert "already enrolled" in out.output
    out = runner.invoke(cli, ["enrol", "bob", str(tmp_path / "alice0.png"), "--db", db])
    assert out.exit_code == 3 and "the same file is enrolled for alice" in out.output, out.output
    out = runner.invoke(cli, ["enrol", "bob", str(tmp_path / "bob0.png"), "--db", db, "--components", "10"])
    assert out.exit_code == 2 and "components 20, not 10" in out.output
    runner.invoke(cli, ["enrol", "bob", str(tmp_path / "bob0.png"), str(tmp_path / "bob1.png"), "--db", db])
    out = runner.invoke(cli, ["identify", str(tmp_path / "alice2.png"), "--db", db, "--components", "10"])
    assert out.exit_code == 2 and out.output.count("\n") == 1 and "Traceback" not in out.output
    out = runner.invoke(cli, ["identify", str(tmp_path / "alice2.png"), str(tmp_path / "bob2.png"),
                              "--db", db, "--json", str(tmp_path / "out.json")])
    assert out.exit_code == 0, out.output
    data = json.loads((tmp_path / "out.json").read_text())
    assert [d["best_match"] for d in data] == ["alice", "bob"]
    assert {"scan", "person", "distance", "threshold", "fits"} <= set(data[0])
    out = runner.invoke(cli, ["identify", "--fuse", str(tmp_path / "bob1.png"), str(tmp_path / "bob2.png"),
                              "--db", db, "--json", "-"])
    fused = json.loads(out.output)
    assert out.exit_code == 0 and len(fused) == 1 and fused[0]["best_match"] == "bob"
    flat = tmp_path / "flat.png"  # a wall: no face, left out of the fused answer and named in it
    Image.fromarray(np.full((480, 640), 900, np.uint16)).save(flat)
    out = runner.invoke(cli, ["identify", "--fuse", str(tmp_path / "bob1.png"), str(flat), "--db", db,
                              "--json", "-"])
    fused = json.loads(out.output)
    assert out.exit_code == 0 and len(fused) == 1 and fused[0]["best_match"] == "bob"
    assert any("left out, no plausible face" in n and "flat.png" in n for n in fused[0]["notes"])
    out = runner.invoke(cli, ["gallery", "export", str(tmp_path / "fits.csv"), "--db", db])
    assert out.exit_code == 0 and (tmp_path / "fits.csv").read_text().startswith("person,")


def test_evaluate_names_an_unreadable_scan_and_goes_on(tmp_path):
    """A broken file among a folder's frames (the real frames shipped in data/people) is named
    on stderr as skipped and counted as unreadable, not as a frame without a face; the others
    are evaluated."""
    import shutil

    data = Path(__file__).resolve().parents[1] / "data" / "people"
    for person in ("person01", "person03"):
        shutil.copytree(data / person, tmp_path / "people" / person)
    (tmp_path / "people" / "person03" / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not an image")
    runner = CliRunner()
    out = runner.invoke(cli, ["evaluate", str(tmp_path / "people"), "--enrolled", "2"])
    assert out.exit_code == 0, out.output
    assert "pointface: skipped" in out.stderr and "broken.png" in out.stderr
    assert "1 unreadable" in out.stdout and "9 scans" in out.stdout


def test_evaluate_a_folder_of_real_people(tmp_path, monkeypatch):
    """`pointface evaluate FOLDER` on real Kinect v2 frames: two people, six frames each."""
    import shutil

    from conftest import SHARED

    faces = SHARED / "data" / "kinect2-faces"
    if not faces.exists():
        pytest.skip("../shared/data/kinect2-faces is absent")
    for person in ("person01", "person04"):
        (tmp_path / "people" / person).mkdir(parents=True)
        for frame in range(6):
            for suffix in (".png", ".intrinsics.json"):
                shutil.copy(faces / person / f"{frame:02d}{suffix}", tmp_path / "people" / person)
    runner = CliRunner()
    args = ["evaluate", str(tmp_path / "people"), "--enrolled", "3", "--fits", str(tmp_path / "fits.csv"),
            "--json", "--workers", "2"]
    out = runner.invoke(cli, args)
    assert out.exit_code == 0, out.output
    summary = {row["classifier"]: row for row in json.loads(out.output)}
    assert set(summary) == set(CLASSIFIERS) and summary["whitened"]["folds"] == 2
    assert summary["whitened"]["rank1"] == 1.0  # with one other person enrolled, rank-1 is trivial
    assert summary["whitened"]["strangers_rejected"] >= 0.5
    table = (tmp_path / "fits.csv").read_text()
    assert table.startswith("scan,person,status") and table.count("\n") == 13
    again = runner.invoke(cli, args + ["--plot", str(tmp_path / "det.png")])  # reads the table
    assert again.exit_code == 0 and (tmp_path / "det.png").stat().st_size > 1000
    # the kept table is refused where it cannot answer what was asked, in one line each
    shutil.copytree(tmp_path / "people" / "person01", tmp_path / "one" / "person01")
    table = ["--fits", str(tmp_path / "fits.csv")]
    for asked, said in (([str(tmp_path / "people"), "--enrolled", "6"], "nothing is left to probe"),
                        ([str(tmp_path / "people"), "--components", "10"],
                         "components 20, this run asks for components 10"),
                        ([str(tmp_path / "one")], "other scans than")):
        out = runner.invoke(cli, ["evaluate", *asked, *table])
        assert out.exit_code == 2 and said in out.output and len(out.output.splitlines()) == 1, out.output
    # a table written from another directory (relative scan paths) is the same folder's
    import pandas as pd

    relative = pd.read_csv(tmp_path / "fits.csv")
    relative["scan"] = [str(Path(s).relative_to(tmp_path)) for s in relative.scan]
    relative.to_csv(tmp_path / "relative.csv", index=False)
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    out = runner.invoke(cli, ["evaluate", "../people", "--enrolled", "3", "--fits", "../relative.csv", "--json"])
    assert out.exit_code == 0, out.output
    # no output over an input; a table of other files under the same names; what it cannot honour
    scan = tmp_path / "people" / "person01" / "00.png"
    before = scan.read_bytes()
    out = runner.invoke(cli, ["evaluate", str(tmp_path / "people"), *table, "--plot", str(scan)])
    assert out.exit_code == 2 and "is one of this command's inputs" in out.output and scan.read_bytes() == before
    shutil.copytree(tmp_path / "people", tmp_path / "swapped")
    shutil.copy(faces / "person04" / "00.png", tmp_path / "swapped" / "person01" / "00.png")
    out = runner.invoke(cli, ["evaluate", str(tmp_path / "swapped"), *table])
    assert out.exit_code == 2 and "1 of its rows were fitted to other files" in out.output, out.output
    out = runner.invoke(cli, ["evaluate", *table, "--seed", "5"])
    assert out.exit_code == 2 and "--seed would not apply" in out.output
    from pointface.errors import InputError

    fits = pd.read_csv(tmp_path / "fits.csv")
    with pytest.raises(InputError, match="at least two people"):
        open_set_protocol(fits[fits.person == "person01"], enrolled=3)
    with pytest.raises(InputError, match="no person column"):
        open_set_protocol(fits.drop(columns="person"), enrolled=3)


def test_crafted_gallery_contents_are_one_line_errors_or_retrained(tmp_path):
    path = tmp_path / "g.sqlite"
    g = Gallery(path)
    centres = _enrol_people(g, ["alice", "bob"])
    g.identifier("whitened", 0.05)
    g.db.execute("UPDATE identifiers SET arrays = ?", (b"PK\x03\x04garbage",))  # a damaged cache
    assert g.identifier("whitened", 0.05).identify(centres["bob"])[0].person == "bob"
    g.db.execute("UPDATE people SET name = ? WHERE name = 'alice'", (b"\xffblob",))  # not text
    assert any("blob" in printable_name for printable_name, _ in g.people())
    g.db.execute("UPDATE scans SET pose = '{\"rotation_deg\": 5}' WHERE id = 1")
    with pytest.raises(GalleryError, match="rotation of three numbers"):
        g.to_frame()
    g.close()
    hollow = tmp_path / "hollow.sqlite"  # pointface's mark, but none of its tables
    db = sqlite3.connect(hollow)
    db.execute("PRAGMA application_id = 1349797475")
    db.execute("CREATE TABLE other (x)")
    db.commit()
    db.close()
    with pytest.raises(GalleryError, match="corrupt gallery"):
        Gallery(hollow, create=False, readonly=True).people()


def test_calibration_holds_with_few_scans_in_many_coefficients():
    """5 scans per person in 20 coefficients: an in-sample covariance would make the enrolled
    scans look closer than new ones (17 % of genuine probes rejected at a nominal 5 %)."""
    rng = np.random.default_rng(1)
    centres = rng.normal(0, 3, (6, 20))
    X = np.concatenate([c + rng.normal(0, 1, (5, 20)) for c in centres])
    y = np.repeat([f"p{i}" for i in range(6)], 5)
    probes = np.concatenate([c + rng.normal(0, 1, (50, 20)) for c in centres])
    # the people's spread (3 per coefficient) as the gate's population
    identifier = Identifier("whitened", 0.05, population_covariance=9 * np.eye(20)).fit(X, y)
    assert np.mean([m.person is None for m in identifier.identify(probes)]) <= 0.10


def test_a_probe_far_from_everyone_outside_the_populations_span_is_rejected():
    """Identity surfaces have more values than the model has components: the population
    covariance leaves directions out. A probe far off in them (a hand, a fringe) must lose
    evidence, not gain it."""
    rng = np.random.default_rng(4)
    basis = np.linalg.qr(rng.normal(size=(12, 3)))[0]  # the population varies in 3 of 12
    population = 4.0 * basis @ basis.T
    centres = rng.normal(0, 2, (5, 3)) @ basis.T + rng.normal(0, 0.5, (5, 12))
    X = np.concatenate([c + rng.normal(0, 0.3, (6, 12)) for c in centres])
    y = np.repeat([f"p{i}" for i in range(5)], 6)
    identifier = Identifier("whitened", 0.05, population).fit(X, y)
    outside = np.linalg.svd(np.eye(12) - basis @ basis.T)[0][:, 0]
    evidence = [identifier.identify(centres[0] + d * outside)[0].evidence for d in (0, 3, 10, 30)]
    assert evidence == sorted(evidence, reverse=True), evidence
    assert all(identifier.identify(centres[0] + d * outside)[0].person is None for d in (10, 30))
    assert identifier.identify(centres[0])[0].person == "p0"


def test_pitch_beyond_enrolled_is_the_distance_outside_their_range():
    from pointface.recognition.workflow import pitch_beyond_enrolled

    assert pitch_beyond_enrolled([3.0, 7.5, 5.0], 5.0) == 0.0
    assert pitch_beyond_enrolled([3.0, 7.5, 5.0], 20.0) == 12.5
    assert pitch_beyond_enrolled([3.0, 7.5, 5.0], -1.0) == 4.0
    assert pitch_beyond_enrolled([3.0, float("nan"), 7.5], 20.0) == 12.5  # unknown pitches ignored
    assert np.isnan(pitch_beyond_enrolled([float("nan")], 20.0))
    assert np.isnan(pitch_beyond_enrolled([3.0], float("nan")))


def test_pose_note_names_the_best_match_of_a_rejected_probe_and_survives_poses_without_rotation(tmp_path):
    from pointface.recognition.openset import Match
    from pointface.recognition.workflow import ProbeAnswer, _with_pose_note

    def posed(coefficients, pitch):
        return FitResult(tuple(map(float, coefficients)), (), Pose((pitch, 0.0, 0.0), (0.0, 0.0, 700.0), 1.0),
                         {"relative_error_percent": 1.0}, {}, "gauss-newton", "m", "default", "abc",
                         {"fit_s": 0.1}, status="ok", checks={"inlier_share": 0.9, "robust_residual_mm": 1.0})

    g = Gallery(tmp_path / "g.sqlite")
    g.enrol("alice", [(f"a{i}.png", f"h{i}", posed([1, 2, 3], pitch)) for i, pitch in enumerate((2.0, 6.0))], SETTINGS)
    match = Match(person=None, best="alice", score=0.0, distance=3.0, evidence=-5.0, threshold=0.0,
                  runner_up=None, runner_up_score=None)
    far = _with_pose_note(ProbeAnswer("p.png", match, "ok", (), (posed([1, 2, 3], 25.0),)), g, {})
    assert far.pitch_beyond_enrolled_deg == pytest.approx(19.0)
    assert len(far.notes) == 1 and "the best match, alice (+2 to +6 deg)" in far.notes[0]
    fused = _with_pose_note(ProbeAnswer("p.png, q.png", match, "ok", (),
                                        (posed([1, 2, 3], 5.0), posed([1, 2, 3], 7.0))), g, {})
    assert fused.pitch_beyond_enrolled_deg == pytest.approx(0.0) and fused.notes == ()
    assert far.to_dict()["notes"] == list(far.notes)
    with sqlite3.connect(g.path) as db:  # a hand-edited gallery: poses without a rotation
        db.execute("UPDATE scans SET pose = '{\"translation_mm\": [0, 0, 700]}'")
    unknown = _with_pose_note(ProbeAnswer("p.png", match, "ok", (), (posed([1, 2, 3], 25.0),)), g, {})
    assert unknown.pitch_beyond_enrolled_deg is None and unknown.notes == ()


def test_identify_notes_a_real_probe_pitched_far_beyond_the_enrolled_frames(tmp_path):
    """Real Kinect v2 frames: person01 enrolled at 3-7 deg of pitch; the same person's frame at
    about 31 deg (where most genuine probes are rejected) carries a note, a frame at 8 deg none."""
    import shutil

    from conftest import SHARED

    faces = SHARED / "data" / "kinect2-faces"
    if not faces.exists():
        pytest.skip("../shared/data/kinect2-faces is absent")
    for person, frames in (("person01", (0, 1, 2, 3, 37)), ("person04", (0, 1, 2))):
        for frame in frames:
            for suffix in (".png", ".intrinsics.json"):
                shutil.copy(faces / person / f"{frame:02d}{suffix}", tmp_path / f"{person}_{frame:02d}{suffix}")
    runner = CliRunner()
    db = str(tmp_path / "g.sqlite")
    for person in ("person01", "person04"):
        out = runner.invoke(cli, ["enrol", person, *(str(tmp_path / f"{person}_{f:02d}.png") for f in (0, 1, 2)),
                                  "--db", db, "-q"])
        assert out.exit_code == 0, out.output
    from pointface.recognition.gallery import Gallery

    # enrol says which pitches the person's frames cover (those identify's note is about)
    pitches = [s["pose"]["rotation_deg"][0] for s in Gallery(db, readonly=True).scans("person04")]
    assert f"frames are pitched {min(pitches):+.0f} to {max(pitches):+.0f} deg" in out.output
    near, far = str(tmp_path / "person01_03.png"), str(tmp_path / "person01_37.png")
    out = runner.invoke(cli, ["identify", near, far, "--db", db, "-q", "--json", str(tmp_path / "a.json")])
    assert out.exit_code == 0, out.output
    answers = {a["scan"]: a for a in json.loads((tmp_path / "a.json").read_text())}
    assert answers[near]["pitch_beyond_enrolled_deg"] < 5 and answers[near]["notes"] == []
    assert answers[far]["pitch_beyond_enrolled_deg"] > 15
    assert len(answers[far]["notes"]) == 1 and "enrol frames at this pose" in answers[far]["notes"][0]
    lines = out.output.splitlines()
    assert lines[lines.index(next(x for x in lines if x.startswith(far))) + 1].startswith("  note: the head is pitched")


def test_a_noisy_real_frame_is_refused_for_enrolment_but_identified(tmp_path):
    """person05/00 (Kinect v2, mouth wide open) fits ok at a robust residual of 2.75 mm (the
    localiser's first choice is allowed 3.0 mm); `enrol` refuses it, naming why (enrolled, it
    cost real recognition 3.5 points of rank-1 in session 13), and `identify` answers it."""
    from conftest import SHARED

    from pointface.recognition.workflow import enrol_files, identify_files

    faces = SHARED / "data" / "kinect2-faces"
    if not faces.exists():
        pytest.skip("../shared/data/kinect2-faces is absent")
    g = Gallery(tmp_path / "g.sqlite")
    report = enrol_files(g, "person05", [faces / "person05" / f"{f:02d}.png" for f in (0, 1, 2)])
    noisy = str(faces / "person05" / "00.png")
    assert report.added == 2 and [p for p, _ in report.refused] == [noisy]
    assert "too noisy to enrol" in report.refused[0][1]
    enrol_files(g, "person04", [faces / "person04" / f"{f:02d}.png" for f in (0, 1, 2)])
    answer, = identify_files(g, [noisy])
    assert answer.status == "ok" and answer.match.best == "person05"
    assert answer.fits[0].to_dict()["enrollable"] is False  # `fit --json` says so too
    out = CliRunner().invoke(cli, ["enrol", "someone", noisy, "--db", str(tmp_path / "h.sqlite"), "-q"])
    assert out.exit_code == 3 and "too noisy to enrol" in out.output and "could be enrolled" in out.output
    clean = str(faces / "person05" / "01.png")
    out = CliRunner().invoke(cli, ["fit", noisy, clean, "-q"])  # one line per scan
    lines = {line.split(": ")[0]: line for line in out.output.splitlines()}
    assert out.exit_code == 0 and lines[noisy].endswith("too noisy to enrol")
    assert "too noisy" not in lines[clean]


def test_a_gallery_finds_its_model_from_any_directory_and_checks_its_expressions(tmp_path, monkeypatch):
    """The model is recorded by its absolute path (typed relative, it was lost from any other
    directory), and a model with the same shape but other expressions is refused."""
    from dataclasses import replace

    from pointface.models import load_model
    from pointface.models.export import write_layout

    runner = CliRunner()
    made, elsewhere = tmp_path / "made", tmp_path / "elsewhere"
    made.mkdir()
    elsewhere.mkdir()
    face = load_model("default")
    write_layout(face, made / "face.npz", "npz")
    write_layout(replace(face, expression_basis=None, expression_sigma=None, expression_names=()),
                 made / "neutral.npz", "npz")
    for seed in range(3):
        runner.invoke(cli, ["synth", str(made / f"a{seed}.png"), "--seed", str(seed)])
    monkeypatch.chdir(made)
    out = runner.invoke(cli, ["enrol", "alice", "a0.png", "a1.png", "--db", "g.sqlite", "--model", "face.npz"])
    assert out.exit_code == 0, out.output
    monkeypatch.chdir(elsewhere)
    out = runner.invoke(cli, ["identify", str(made / "a2.png"), "--db", str(made / "g.sqlite")])
    assert out.exit_code == 0 and "alice" in out.output, out.output
    out = runner.invoke(cli, ["identify", str(made / "a2.png"), "--db", str(made / "g.sqlite"),
                              "--model", str(made / "neutral.npz")])
    assert out.exit_code == 2 and "expressions differ" in out.output, out.output


def test_option_names_stay_names_when_a_folder_is_called_like_them(tmp_path, monkeypatch):
    from pointface.recognition.workflow import Acquisition, _GalleryNotCreated

    for name in ("kinect-v2", "default"):
        (tmp_path / name).mkdir()
    monkeypatch.chdir(tmp_path)
    model_path, _, _, settings, intrinsics = Acquisition(
        model_path="default", intrinsics="kinect-v2").resolved(_GalleryNotCreated())
    assert (model_path, settings["model_path"], intrinsics) == ("default", "default", "kinect-v2")


def test_detection_identification_rate_at_a_false_positive_rate():
    """DIR at FPIR: the known probes named right with a score above the threshold that at most
    that share of strangers pass; without strangers there is no threshold to set (NaN), not a
    rate of 1."""
    from pointface.evaluation import detection_identification_rate

    known, correct = [5.0, 4.0, 3.0, 2.0], [True, True, False, True]
    strangers = [3.5, 2.5, 1.0, 0.5]  # at FPIR 0.25 one may pass: the threshold is 2.5
    assert detection_identification_rate(known, correct, strangers, 0.25) == 0.5  # 5 and 4
    assert detection_identification_rate(known, correct, strangers, 0.0) == 0.5   # above 3.5
    assert detection_identification_rate(known, correct, strangers, 1.0) == 0.75  # all pass
    assert np.isnan(detection_identification_rate(known, correct, [], 0.05))
    assert np.isnan(detection_identification_rate([], [], strangers, 0.05))
