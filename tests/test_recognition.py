import json
import threading

import numpy as np
import pytest
from click.testing import CliRunner
from sklearn.utils.estimator_checks import check_estimator

from pointface.cli import cli
from pointface.errors import GalleryError
from pointface.evaluation import thesis_protocol
from pointface.fitting import FitResult
from pointface.pose import Pose
from pointface.recognition import (Gallery, MinimumDistanceClassifier, SVMClassifier,
                                   WeightedDistanceClassifier, calibrate_threshold, identify,
                                   make_classifier)


def _people(n_people=4, n_scans=6, noise=0.15, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(0, 1, (n_people, 10))
    X = np.concatenate([c + rng.normal(0, noise, (n_scans, 10)) for c in centres])
    y = np.repeat([f"p{i}" for i in range(n_people)], n_scans)
    return X, y


@pytest.mark.parametrize("estimator", [MinimumDistanceClassifier(), WeightedDistanceClassifier(),
                                       SVMClassifier(kernel="linear")])
def test_sklearn_estimator_checks(estimator):
    check_estimator(estimator)


@pytest.mark.parametrize("name", ["min-distance", "weighted", "svm-linear", "svm-quadratic", "svm"])
def test_classifiers_separate_people(name):
    X, y = _people()
    clf = make_classifier(name).fit(X[::2], y[::2])
    assert (clf.predict(X[1::2]) == y[1::2]).mean() == 1.0
    assert clf.class_scores(X[:3]).shape == (3, 4)


def test_unknown_is_rejected_at_calibrated_threshold():
    X, y = _people(n_people=5)
    known, stranger = y != "p4", y == "p4"
    threshold = calibrate_threshold("min-distance", X[known], y[known], 0.05)
    clf = make_classifier("min-distance").fit(X[known], y[known])
    matches = identify(clf, X[stranger], threshold)
    assert all(m.person is None for m in matches)
    assert all(m.person is not None for m in identify(clf, X[known], threshold))


def _result(coefficients, fingerprint="abc"):
    return FitResult(tuple(coefficients), (), Pose(), {"relative_error_percent": 1.0}, {}, "gauss-newton",
                     "m", "default", fingerprint, {"fit_s": 0.1})


SETTINGS = {"model_path": "default", "model_fingerprint": "abc", "method": "gauss-newton", "components": 3}


def test_gallery_transactions_duplicates_and_model_check(tmp_path):
    g = Gallery(tmp_path / "g.sqlite")
    added, dup = g.enrol("alice", [("a.png", "h1", _result([1, 2, 3])), ("b.png", "h2", _result([1, 2, 4]))], SETTINGS)
    assert added == 2 and not dup
    added, dup = g.enrol("alice", [("a.png", "h1", _result([1, 2, 3]))], SETTINGS)
    assert added == 0 and dup == ["a.png"]
    with pytest.raises(GalleryError, match="fitted with model"):
        g.enrol("bob", [("c.png", "h3", _result([0, 0, 0]))], {**SETTINGS, "model_fingerprint": "zzz"})
    assert [p for p, _ in g.people()] == ["alice"]  # the refused enrolment left nothing behind
    with pytest.raises(GalleryError, match="fitted with model"):
        g.check_model("zzz")
    X, y = g.samples()
    assert X.shape == (2, 3) and list(y) == ["alice", "alice"]
    assert g.remove("alice") == 2
    with pytest.raises(GalleryError, match="no person 'alice'"):
        g.remove("alice")


def test_interrupted_enrolment_leaves_gallery_unchanged(tmp_path):
    g = Gallery(tmp_path / "g.sqlite")
    g.enrol("alice", [("a.png", "h1", _result([1, 2, 3]))], SETTINGS)

    class Broken:
        shape_coefficients = (1.0,)
        pose = property(lambda self: (_ for _ in ()).throw(RuntimeError("interrupted")))

    with pytest.raises(RuntimeError):
        g.enrol("bob", [("b.png", "h2", _result([0, 1, 2])), ("c.png", "h3", Broken())], SETTINGS)
    assert [p for p, _ in g.people()] == ["alice"] and len(g.samples()[0]) == 1


def test_two_processes_enrol_at_once(tmp_path):
    path = tmp_path / "g.sqlite"
    Gallery(path)
    errors = []

    def worker(i):
        try:
            g = Gallery(path)
            for j in range(10):
                g.enrol(f"p{i}", [(f"{i}-{j}.png", f"h{i}-{j}", _result([i, j, 0]))], SETTINGS)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(2)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert not errors and len(Gallery(path).samples()[0]) == 20


def test_corrupt_database_is_refused(tmp_path):
    bad = tmp_path / "bad.sqlite"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(GalleryError, match="not a pointface gallery"):
        Gallery(bad)
    out = CliRunner().invoke(cli, ["gallery", "list", "--db", str(bad)])
    assert out.exit_code == 2 and "Traceback" not in out.output


def test_protocol_on_separable_people():
    import pandas as pd

    X, y = _people(n_people=5, n_scans=10)
    fits = pd.DataFrame({"person": [f"person{int(p[1:]) + 1}" for p in y],
                         "scan": np.tile(np.arange(10), 5), "coefficients": list(X)})
    summary, scores = thesis_protocol(fits, classifiers=["min-distance", "svm-linear"])
    assert (summary.test_accuracy == 1.0).all()
    # A distance rejects a stranger far from everyone; a linear SVM's score need not drop there.
    assert summary.set_index("classifier").unknown_rejected["min-distance"] == 10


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
    runner.invoke(cli, ["enrol", "bob", str(tmp_path / "bob0.png"), str(tmp_path / "bob1.png"), "--db", db])
    out = runner.invoke(cli, ["identify", str(tmp_path / "alice2.png"), str(tmp_path / "bob2.png"),
                              "--db", db, "--json", str(tmp_path / "out.json")])
    assert out.exit_code == 0, out.output
    data = json.loads((tmp_path / "out.json").read_text())
    assert [d["best_match"] for d in data] == ["alice", "bob"]
    assert {"scan", "person", "score"} <= set(data[0])
    out = runner.invoke(cli, ["gallery", "export", str(tmp_path / "fits.csv"), "--db", db])
    assert out.exit_code == 0 and (tmp_path / "fits.csv").read_text().startswith("person,")
