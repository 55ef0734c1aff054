"""Hostile input at the edge: each case is one line naming the file, exit 2, no traceback, no
hang (regressions of the issue's probe classes)."""
import os
import struct
import zlib

import numpy as np
import pytest
from click.testing import CliRunner

from pointface.cli import cli


def _png_header_only(path, width, height):
    """A PNG whose header claims width x height (16-bit grey) with almost no data."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))
    return path


def _npy_header_only(path, shape):
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<u2", "fortran_order": False, "shape": shape})
    return path


def _refused(args, *needles):
    out = CliRunner().invoke(cli, args)
    assert out.exit_code == 2, out.output
    assert "Traceback" not in out.output and out.output.count("\n") == 1, out.output
    for needle in needles:
        assert needle in out.output, out.output
    return out


def test_a_fifo_is_refused_not_waited_on(tmp_path):
    fifo = tmp_path / "scan.png"
    os.mkfifo(fifo)
    _refused(["fit", str(fifo)], "not a regular file")
    good = tmp_path / "ok.png"
    CliRunner().invoke(cli, ["synth", str(good), "--seed", "1"])
    os.mkfifo(tmp_path / "k.json")
    _refused(["fit", str(good), "--intrinsics", str(tmp_path / "k.json")], "not a regular file")


def test_crafted_images_and_arrays_are_refused_before_they_are_decoded(tmp_path):
    _refused(["fit", str(_png_header_only(tmp_path / "bomb.png", 20000, 20000))], "pixels")
    _refused(["fit", str(_png_header_only(tmp_path / "big.png", 5000, 5000))], "5000x5000")
    _refused(["fit", str(_npy_header_only(tmp_path / "huge.npy", (400000, 400000)))], "huge.npy")


def test_a_very_long_file_name_is_one_line(tmp_path):
    _refused(["fit", str(tmp_path / ("x" * 300 + ".png"))])


@pytest.mark.parametrize("content, needle", [
    ('{"fx": 500, "fy": 500, "cx": 320, "cy": 240, "width": "abc"}', "width"),
    ('{"fx": 500, "fy": 500, "cx": 320, "cy": 240, "height": [480]}', "height"),
    ("[" * 100000 + "]" * 100000, "nested too deeply"),
    ('{"fx": NaN, "fy": 500, "cx": 320, "cy": 240}', "NaN"),
    (b"\xff\xfe{}", "UTF-8"),
])
def test_bad_intrinsics_json(tmp_path, content, needle):
    scan = tmp_path / "scan.png"
    CliRunner().invoke(cli, ["synth", str(scan), "--seed", "1"])
    k = tmp_path / "k.json"
    k.write_bytes(content if isinstance(content, bytes) else content.encode())
    _refused(["fit", str(scan), "--intrinsics", str(k)], "k.json", needle)


@pytest.mark.parametrize("content", ['{"nose_tip": [1e400, 3]}', '{"nose_tip": ["a", 3]}',
                                     '{"nose_tip": [NaN, 3]}'])
def test_bad_landmarks_json(tmp_path, content):
    scan = tmp_path / "scan.png"
    CliRunner().invoke(cli, ["synth", str(scan), "--seed", "1"])
    points = tmp_path / "points.json"
    points.write_text(content)
    _refused(["fit", str(scan), "--landmarks", str(points)], "points.json")


def test_outputs_are_planned_first_and_written_all_or_none(tmp_path):
    from pointface.outputs import FIGURE, JSON, OutputPlan

    scan = tmp_path / "scan.png"
    CliRunner().invoke(cli, ["synth", str(scan), "--seed", "1"])
    before = sorted(p.name for p in tmp_path.iterdir())
    _refused(["fit", str(scan), "--json", str(tmp_path / "out.json"), "--plot", str(tmp_path / "plot")],
             "unknown file type for --plot")
    _refused(["fit", str(scan), "--json", str(tmp_path / "nodir" / "out.json")], "does not exist")
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    with pytest.raises(RuntimeError):
        with OutputPlan(json=(tmp_path / "a.json", JSON), plot=(tmp_path / "a.png", FIGURE)) as plan:
            plan["json"].write_text("{}")
            assert plan["plot"].suffix == ".png"  # format detection by name still works
            raise RuntimeError("the plot failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_failed_write_names_the_output_it_was_for(tmp_path):
    from pointface.errors import InputError
    from pointface.outputs import FIGURE, JSON, OutputPlan

    with pytest.raises(InputError, match=r"^\S*b\.png: could not write the output \(Permission denied\)$"):
        with OutputPlan(json=(tmp_path / "a.json", JSON), plot=(tmp_path / "b.png", FIGURE)) as plan:
            plan["json"].write_text("{}")
            # as plots.save_figure fails: its own temporary name beside the planned one
            raise PermissionError(13, "Permission denied", str(plan["plot"]).replace(".png", ".part.png"))
    assert not list(tmp_path.iterdir())


def test_zero_components_are_refused_where_they_cannot_work_and_leave_no_gallery(tmp_path):
    """A search has no shape to search with 0 components, a coefficient gallery nothing to
    compare: one line, exit 2, refused before a gallery file is created. With the identity
    surface 0 components (the pose alone) is a gallery like any other."""
    scan = tmp_path / "scan.png"
    CliRunner().invoke(cli, ["synth", str(scan), "--seed", "2", "--coefficients", "0"])  # the mean face
    _refused(["fit", str(scan), "--method", "crs2", "--components", "0"], "must be >= 1")
    _refused(["fit", str(scan), str(scan), "--method", "crs2", "--components", "0", "--table",
              str(tmp_path / "t.csv")], "must be >= 1")  # before any scan is fitted
    assert not (tmp_path / "t.csv").exists()
    db = tmp_path / "g.sqlite"
    _refused(["enrol", "alice", str(scan), "--db", str(db), "--components", "0",
              "--identity", "coefficients"], "at least 1")
    _refused(["enrol", "alice", str(scan), "--db", str(db), "--model", str(tmp_path / "none.npz")],
             "none.npz")
    assert not db.exists()
    wall = tmp_path / "wall.npy"
    np.save(wall, np.full((480, 640), 800.0))
    runner = CliRunner()
    out = runner.invoke(cli, ["enrol", "alice", str(wall), "--db", str(db)])
    assert out.exit_code == 3 and "the new gallery holds no one" in out.output, out.output
    out = runner.invoke(cli, ["enrol", "alice", str(scan), "--db", str(db), "--components", "0"])
    assert out.exit_code == 0, out.output
    out = runner.invoke(cli, ["identify", str(scan), "--db", str(db)])
    assert out.exit_code == 0 and "alice" in out.output, out.output  # the gallery's 0 is kept


@pytest.mark.parametrize("coefficients, said", [("nan,1", "finite"), ("1e308", "finite"),
                                                ("inf", "finite"), (",".join(["1"] * 21), "21 values")])
def test_synth_refuses_coefficients_that_make_no_face(tmp_path, coefficients, said):
    out = CliRunner().invoke(cli, ["synth", str(tmp_path / "s.png"), "--coefficients", coefficients])
    assert out.exit_code == 2 and said in out.output and not list(tmp_path.iterdir())


def test_synth_refuses_a_camera_that_puts_the_face_outside_the_image(tmp_path):
    """A principal point far outside the 640x480 image: the face would be rendered off it and
    the PNG all holes; one line naming the option, exit 2, nothing written."""
    out = CliRunner().invoke(cli, ["synth", str(tmp_path / "s.png"), "--intrinsics", "525,525,2000,2000"])
    assert out.exit_code == 2, out.output
    assert "--intrinsics" in out.output and "outside the 640x480 image" in out.output
    assert len(out.output.strip().splitlines()) == 1 and not list(tmp_path.iterdir())


def _npz_model(path, **override):
    rng = np.random.default_rng(0)
    n = 50
    arrays = {"mean": rng.normal(0, 50, (n, 3)), "basis": np.linalg.qr(rng.normal(size=(3 * n, 4)))[0],
              "sigma": np.ones(4), "triangles": np.array([[0, 1, 2], [2, 3, 4]], np.int32),
              "landmark_names": np.array(["nose_tip"]), "landmark_index": np.array([7])}
    arrays.update(override)
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("override, needle", [
    ({"mean": np.array(["a", "b", "c"])}, "could not convert string"),
    ({"mean": np.full((50, 3), np.nan)}, "NaN"),
    ({"triangles": np.zeros((0, 3), np.int32)}, "non-empty"),
    ({"triangles": np.array([[0, 1, 99]], np.int32)}, "vertex 99"),
    ({"landmark_index": np.array([5000])}, "landmark 'nose_tip' is vertex 5000"),
    ({"sigma": np.ones(3)}, "3 standard deviations for 4 components"),
])
def test_malformed_model_arrays_are_one_line(tmp_path, override, needle):
    path = _npz_model(tmp_path / "m.npz", **override)
    _refused(["model", "info", str(path)], "m.npz", needle)


def test_malformed_ict_obj_files_are_one_line(tmp_path):
    import shutil

    from conftest import ICT

    if not ICT.exists():
        pytest.skip("../shared/models/ict-facekit is absent")
    folder = tmp_path / "FaceXModel"
    folder.mkdir()
    for name in ("generic_neutral_mesh.obj", "identity000.obj"):
        shutil.copy(ICT / name, folder)
    neutral = folder / "generic_neutral_mesh.obj"
    text = neutral.read_text()
    for bad, needle in (("f a b c\n", "line"), ("f \n", "line")):
        neutral.write_text(text + bad)
        _refused(["model", "info", str(folder)], "generic_neutral_mesh.obj", needle)
    neutral.write_bytes(text.encode() + b"\n# \xff\xfe\n")
    _refused(["model", "info", str(folder)], "not UTF-8")


def test_enrol_of_nothing_readable_creates_no_gallery(tmp_path):
    os.symlink("/dev/zero", tmp_path / "zero.png")
    out = CliRunner().invoke(cli, ["enrol", "alice", str(tmp_path / "missing.png"), str(tmp_path / "zero.png"),
                                   "--db", str(tmp_path / "g.sqlite")])
    assert out.exit_code == 2 and "not a regular file" in out.output and "file not found" in out.output
    assert not (tmp_path / "g.sqlite").exists()


def test_empty_triangle_lists_are_named(tmp_path):
    import h5py
    import scipy.io

    scipy.io.savemat(tmp_path / "m.mat", {"shapeMU": np.zeros((9, 1)), "shapePC": np.eye(9)[:, :2],
                                          "shapeEV": np.ones((2, 1)), "tl": np.zeros((0, 3))})
    _refused(["model", "info", str(tmp_path / "m.mat")], "no triangles")
    with h5py.File(tmp_path / "m.h5", "w") as f:
        f["shape/model/mean"] = np.zeros(9, np.float32)
        f["shape/model/pcaBasis"] = np.eye(9, 2, dtype=np.float32)
        f["shape/model/pcaVariance"] = np.ones(2, np.float32)
        f["shape/representer/cells"] = np.zeros((3, 0), np.int32)
        f["shape/representer/points"] = np.zeros((3, 3), np.float32)
    _refused(["model", "info", str(tmp_path / "m.h5")], "no triangles")
