import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pointface.cli import cli

from conftest import write_png


@pytest.fixture()
def runner():
    return CliRunner()


def test_help_reads_like_a_manual(runner):
    result = runner.invoke(cli, ["--help"])
    assert result.exit_code == 0
    for command in ("fit", "synth", "model", "enrol", "identify", "gallery", "evaluate"):
        assert command in result.output
    fit_help = runner.invoke(cli, ["fit", "--help"]).output
    assert "Examples:" in fit_help and "--method" in fit_help


def test_every_gallery_command_has_examples(runner):
    for command in ("list", "show", "remove", "export"):
        assert "Example" in runner.invoke(cli, ["gallery", command, "--help"]).output, command


def test_enrol_and_identify_take_folders_and_patterns_as_fit_does(runner, tmp_path):
    (tmp_path / "alice").mkdir()
    for seed in (1, 2):
        runner.invoke(cli, ["synth", str(tmp_path / "alice" / f"{seed}.png"), "--seed", str(seed),
                            "--coefficients", "2,1"])
    db = str(tmp_path / "g.sqlite")
    out = runner.invoke(cli, ["enrol", "alice", str(tmp_path / "alice"), "--db", db, "-q"])
    assert out.exit_code == 0 and "enrolled 2 scan(s) of alice" in out.output, out.output
    out = runner.invoke(cli, ["identify", str(tmp_path / "alice" / "*.png"), "--db", db, "-q"])
    assert out.exit_code == 0 and out.output.count(": alice (evidence") == 2, out.output
    out = runner.invoke(cli, ["identify", str(tmp_path / "none.png"), "--db", db, "-q"])
    assert out.exit_code == 2 and out.output.count("none.png") == 1, out.output  # named once
    (tmp_path / "empty").mkdir()
    for command in (["enrol", "bob"], ["identify"]):
        out = runner.invoke(cli, [*command, str(tmp_path / "empty"), "--db", db])
        assert out.exit_code == 2 and "no scans matched" in out.output, out.output
    out = runner.invoke(cli, ["fit", str(tmp_path / "alice" / "1.png"), "--resume"])
    assert out.exit_code == 2 and "for a --table" in out.output
    out = runner.invoke(cli, ["fit", str(tmp_path / "alice" / "1.png"), "--components", "50"])
    assert out.exit_code == 0 and "has 20 shape components: fitted all of them, not 50" in out.output


def test_synth_then_fit_writes_everything(runner, tmp_path):
    scan = tmp_path / "scan.png"
    assert runner.invoke(cli, ["synth", str(scan), "--seed", "7"]).exit_code == 0
    truth = json.loads((tmp_path / "scan.truth.json").read_text())
    out = runner.invoke(cli, ["fit", str(scan), "--json", str(tmp_path / "fit.json"),
                              "--mesh", str(tmp_path / "fit.ply"), "--plot", str(tmp_path / "fit.png")])
    assert out.exit_code == 0, out.output
    assert "delta_r" in out.output
    data = json.loads((tmp_path / "fit.json").read_text())
    assert set(data["pose"]) == {"rotation_deg", "translation_mm", "scale"}
    assert {"abs_error", "relative_error_percent", "rmse_mm"} <= set(data["metrics"])
    assert {"path", "fingerprint"} <= set(data["model"]) and data["model"]["fingerprint"] == truth["model"]["fingerprint"]
    assert {"fit_s", "total_s"} <= set(data["timings"])
    assert np.allclose(data["pose"]["rotation_deg"], truth["pose"]["rotation_deg"], atol=3)
    assert (tmp_path / "fit.ply").read_bytes().startswith(b"ply")
    assert (tmp_path / "fit.png").read_bytes()[:4] == b"\x89PNG"


def test_fit_reports_hair_left_out(runner, tmp_path):
    scan = tmp_path / "scan.png"
    assert runner.invoke(cli, ["synth", str(scan), "--seed", "3", "--hair-mm", "12"]).exit_code == 0
    out = runner.invoke(cli, ["fit", str(scan), "--json", str(tmp_path / "fit.json")])
    assert out.exit_code == 0, out.output
    assert "occluders" in out.output
    assert json.loads((tmp_path / "fit.json").read_text())["convergence"]["occluded_pixels"] > 500


def test_a_smiling_synthetic_face_is_still_fitted(runner, tmp_path):
    """synth --smile-mm draws a mouth the model cannot make: the scan differs from the same seed's
    neutral one at the mouth, the truth says so, and fit still finds and fits the face."""
    from PIL import Image

    neutral, smiling = tmp_path / "neutral.png", tmp_path / "smiling.png"
    for path, extra in ((neutral, []), (smiling, ["--smile-mm", "8"])):
        assert runner.invoke(cli, ["synth", str(path), "--seed", "3", "--clean", *extra]).exit_code == 0
    diff = np.abs(np.asarray(Image.open(smiling), float) - np.asarray(Image.open(neutral), float))
    truth = json.loads((tmp_path / "smiling.truth.json").read_text())
    assert truth["smile_mm"] == 8.0
    rows = np.nonzero(diff > 1.5)[0]  # whole mm: a rounding flips by 1
    eyes_v = min(v for name, (u, v) in truth["landmarks_px"].items() if name.startswith("eye"))
    assert len(rows) > 100 and rows.min() > eyes_v - 10  # the same head, nothing above the eyes moved
    for path, extra in ((smiling, ["--smile-mm", "8"]),):  # and with the sensor's noise
        assert runner.invoke(cli, ["synth", str(path), "--seed", "3", *extra]).exit_code == 0
    out = runner.invoke(cli, ["fit", str(smiling)])
    assert out.exit_code == 0, out.output


@pytest.mark.parametrize("make, message", [
    (lambda p: None, "file not found"),
    (lambda p: write_png(p, np.zeros((480, 640), np.uint8)), "8-bit"),
    (lambda p: write_png(p, np.full((200, 100), 750, np.uint16)), "does not match"),
])
def test_bad_scan_one_line_exit_2_no_outputs(runner, tmp_path, make, message):
    scan = tmp_path / "scan.png"
    make(scan)
    out = runner.invoke(cli, ["fit", str(scan), "--json", str(tmp_path / "fit.json"),
                              "--plot", str(tmp_path / "fit.png")])
    assert out.exit_code == 2
    assert message in out.output and "Traceback" not in out.output
    assert len(out.output.strip().splitlines()) == 1 and "scan.png" in out.output
    assert not (tmp_path / "fit.json").exists() and not (tmp_path / "fit.png").exists()


def test_fixed_band_with_nothing_inside_is_bad_input(runner, tmp_path):
    scan = write_png(tmp_path / "scan.png", np.full((480, 640), 1500, np.uint16))
    out = runner.invoke(cli, ["fit", str(scan), "--band", "fixed"])
    assert out.exit_code == 2 and "nothing inside the depth band 700-800 mm" in out.output


@pytest.mark.parametrize("kind", ["wall", "ball"])
def test_a_scan_without_a_face_is_refused_with_exit_3(runner, tmp_path, kind):
    """A flat wall once "fitted" with exit 0 and wrote a JSON of NaN; a head-sized ball too."""
    from pointface.synth import synthesize_non_face

    scan = write_png(tmp_path / "scan.png", synthesize_non_face(kind, rng=np.random.default_rng(2)))
    out = runner.invoke(cli, ["fit", str(scan), "--json", str(tmp_path / "fit.json")])
    assert out.exit_code == 3, out.output
    assert "no face found" in out.output or "no plausible fit" in out.output
    assert "Traceback" not in out.output and not (tmp_path / "fit.json").exists()
    kept = runner.invoke(cli, ["fit", str(scan), "--json", str(tmp_path / "fit.json"), "--keep-failed"])
    assert kept.exit_code == 3
    assert json.loads((tmp_path / "fit.json").read_text())["status"] in ("no-face", "implausible")


def test_roi_outside_and_bad_model(runner, tmp_path):
    scan = tmp_path / "scan.png"
    runner.invoke(cli, ["synth", str(scan), "--seed", "1"])
    out = runner.invoke(cli, ["fit", str(scan), "--roi", "600,400,100,100"])
    assert out.exit_code == 2 and "outside the 640x480 image" in out.output
    (tmp_path / "broken.mat").write_bytes(b"MATLAB junk")
    out = runner.invoke(cli, ["fit", str(scan), "--model", str(tmp_path / "broken.mat")])
    assert out.exit_code == 2 and "broken.mat" in out.output and "Traceback" not in out.output


def test_model_info(runner):
    out = runner.invoke(cli, ["model", "info", "--json"])
    assert out.exit_code == 0
    info = json.loads(out.output)
    assert info["shape_components"] > 10 and "nose_tip" in info["landmarks"]
    assert 1.0 < info["vertex_rms_mm_at_1_sigma_first"][0] < 20.0  # mm a face varies by, per vertex


def test_enrol_refuses_and_identify_says_no_face_for_a_faceless_scan(runner, tmp_path):
    from pointface.synth import synthesize_non_face

    db = str(tmp_path / "g.sqlite")
    wall = write_png(tmp_path / "wall.png", synthesize_non_face("wall", rng=np.random.default_rng(4)))
    out = runner.invoke(cli, ["enrol", "alice", str(wall), "--db", db])
    assert out.exit_code == 3 and "refused" in out.output and "wall.png" in out.output
    assert not (tmp_path / "g.sqlite").exists() or "alice" not in runner.invoke(
        cli, ["gallery", "list", "--db", db]).output
    for seed in (1, 2):
        runner.invoke(cli, ["synth", str(tmp_path / f"a{seed}.png"), "--seed", str(seed),
                            "--coefficients", "2,1,-1"])
    assert runner.invoke(cli, ["enrol", "alice", str(tmp_path / "a1.png"), str(tmp_path / "a2.png"),
                               "--db", db]).exit_code == 0
    out = runner.invoke(cli, ["identify", str(wall), "--db", db, "--json", str(tmp_path / "o.json")])
    assert out.exit_code == 3 and "no face" in out.output
    answer = json.loads((tmp_path / "o.json").read_text())[0]
    assert answer["person"] is None and answer["status"] != "ok"


REAL_CROP = Path(__file__).resolve().parents[1] / "data" / "kinect2-faces" / "person01_07.png"


def test_a_face_mostly_behind_the_scan_is_not_an_ok_fit(runner, tmp_path):
    """A real crop back-projected 1.46x too large (wrong focal length) once fitted "ok": the
    model lay behind half the scan and the rest fitted well."""
    out = runner.invoke(cli, ["fit", str(REAL_CROP), "--intrinsics", "250,250,54.5,55.5",
                              "--json", str(tmp_path / "f.json")])
    assert out.exit_code == 3 and "behind the scan" in out.output, out.output
    assert not (tmp_path / "f.json").exists()


def test_fit_table_never_replaces_a_file_that_is_not_a_fit_table(runner, tmp_path):
    mine = tmp_path / "mine.csv"
    mine.write_text("a,b\n1,2\n")
    out = runner.invoke(cli, ["fit", str(REAL_CROP), str(REAL_CROP), "--table", str(mine), "-q"])
    assert out.exit_code == 2 and "not a pointface fit table" in out.output
    assert mine.read_text() == "a,b\n1,2\n"


def test_reference_points_that_miss_the_scan_name_their_file(runner, tmp_path):
    points = tmp_path / "points.json"
    points.write_text(json.dumps({"nose_tip": [900, 900]}))
    out = runner.invoke(cli, ["fit", str(REAL_CROP), "--landmarks", str(points)])
    assert out.exit_code == 2 and out.output.startswith(f"pointface: error: {points}: reference point")


def test_an_unorganised_cloud_sparser_than_the_camera_is_bad_input_unless_its_camera_is_estimated(runner, tmp_path):
    from pointface.camera import backproject, load_intrinsics_json, sidecar_path
    from pointface.depth import load_depth

    k = load_intrinsics_json(sidecar_path(REAL_CROP))
    z = load_depth(REAL_CROP, k).depth_mm
    v, u = np.nonzero(z > 0)
    points = backproject(k, u.astype(float), v.astype(float), z[v, u])
    header = (f"ply\nformat ascii 1.0\nelement vertex {len(points)}\nproperty float x\n"
              "property float y\nproperty float z\nend_header\n")
    cloud = tmp_path / "crop.ply"
    cloud.write_text(header + "\n".join(f"{x:.2f} {y:.2f} {w:.2f}" for x, y, w in points) + "\n")
    out = runner.invoke(cli, ["fit", str(cloud), "--intrinsics", "kinect-v1"])  # a sieve
    assert out.exit_code == 2 and str(cloud) in out.output and "sparser than the camera" in out.output
    out = runner.invoke(cli, ["fit", str(cloud), "--intrinsics", "kinect-v2", "--json", "-"])
    assert out.exit_code == 0 and json.loads(out.output)["status"] == "ok"
    # with no camera given, one is estimated from the points' spacing (not the preset's sieve)
    out = runner.invoke(cli, ["fit", str(cloud), "--json", "-"])
    assert out.exit_code == 0, out.output
    fitted = json.loads(out.output)
    assert fitted["status"] == "ok" and "spacing" in fitted["camera"]["source"]
    assert 0.85 * k.fx < fitted["camera"]["fx"] <= k.fx


def test_no_output_is_written_over_an_input(runner, tmp_path):
    import shutil

    scan = tmp_path / "scan.png"
    shutil.copy(REAL_CROP, scan)
    shutil.copy(REAL_CROP.with_name("person01_07.intrinsics.json"), tmp_path / "scan.intrinsics.json")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    for option, target in (("--plot", scan), ("--json", tmp_path / "scan.intrinsics.json")):
        out = runner.invoke(cli, ["fit", str(scan), option, str(target)])
        assert out.exit_code == 2 and "one of this command's inputs" in out.output, out.output
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_enrol_without_a_name_and_identify_bad_input_write_nothing(runner, tmp_path):
    db = tmp_path / "g.sqlite"
    out = runner.invoke(cli, ["enrol", str(REAL_CROP), str(REAL_CROP), "--db", str(db)])
    assert out.exit_code == 2 and "not a person's name" in out.output and not db.exists()
    runner.invoke(cli, ["enrol", "alice", str(REAL_CROP), "--db", str(db), "-q"])
    out = runner.invoke(cli, ["identify", str(tmp_path / "missing.png"), "--db", str(db),
                              "--json", str(tmp_path / "j.json")])
    assert out.exit_code == 2 and not (tmp_path / "j.json").exists()
    out = runner.invoke(cli, ["identify", str(REAL_CROP), "--db", str(db), "--threshold", "nan"])
    assert out.exit_code == 2 and "finite" in out.output


def test_usage_errors_are_one_line_with_exit_2(runner, tmp_path):
    for args, said in ((["synth", str(tmp_path / "x.png"), "--seed", "-5"], "'--seed': -5 is not in the range"),
                       (["gallery", "list", "--db", str(tmp_path)], "is a directory"),
                       (["fit"], "Missing argument 'SCANS...'")):
        out = runner.invoke(cli, args)
        assert out.exit_code == 2 and out.output.count("\n") == 1 and said in out.output, out.output
        assert out.output.startswith("pointface: error: ") and "--help)" in out.output
    assert not list(tmp_path.iterdir())


def test_gallery_export_to_standard_output(runner, tmp_path):
    from pointface.recognition import Gallery

    Gallery(tmp_path / "g.sqlite").close()
    out = runner.invoke(cli, ["gallery", "export", "-", "--db", str(tmp_path / "g.sqlite")])
    assert out.exit_code == 0 and out.output.startswith("person,path,sha256,")
