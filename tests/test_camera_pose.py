import json

import numpy as np
import pytest

from pointface.camera import (KINECT_V1, Intrinsics, backproject, parse_intrinsics, project,
                              resolve_intrinsics, sidecar_path)
from pointface.errors import InputError
from pointface.pose import Pose, euler_from_matrix, rotation_matrix


def test_kinect_v1_preset_pinned():
    assert (KINECT_V1.fx, KINECT_V1.fy, KINECT_V1.cx, KINECT_V1.cy) == (575.816, 575.816, 319.5, 239.5)


def test_backproject_project_round_trip():
    rng = np.random.default_rng(0)
    u, v, z = rng.uniform(0, 640, 50), rng.uniform(0, 480, 50), rng.uniform(500, 900, 50)
    uv = project(KINECT_V1, backproject(KINECT_V1, u, v, z))
    np.testing.assert_allclose(uv, np.c_[u, v], atol=1e-9)


def test_parse_intrinsics_forms(tmp_path):
    assert parse_intrinsics("kinect-v2").fx == pytest.approx(365.456)
    assert parse_intrinsics("525,525,319.5,239.5") == Intrinsics(525, 525, 319.5, 239.5)
    f = tmp_path / "k.json"
    f.write_text(json.dumps({"fx": 500, "fy": 501, "cx": 300, "cy": 200, "width": 600, "height": 400}))
    assert parse_intrinsics(str(f)) == Intrinsics(500, 501, 300, 200, 600, 400)


def test_sidecar_is_used_automatically(tmp_path):
    scan = tmp_path / "scan.png"
    sidecar_path(scan).write_text(json.dumps({"fx": 400, "fy": 400, "cx": 10, "cy": 20}))
    k, source = resolve_intrinsics(None, scan)
    assert k.fx == 400 and source.startswith("sidecar")
    assert resolve_intrinsics(None, tmp_path / "other.png")[0] == KINECT_V1


@pytest.mark.parametrize("text", ["1,2,3", "a,b,c,d", "-1,1,1,1", "nope"])
def test_bad_intrinsics_refused(text):
    with pytest.raises(InputError):
        parse_intrinsics(text)


def test_euler_round_trip():
    for angles in [(10, -20, 5), (-3, 40, 170), (0, 0, 0)]:
        np.testing.assert_allclose(euler_from_matrix(rotation_matrix(*angles)), angles, atol=1e-9)


def test_pose_faces_model_toward_camera():
    # The model's nose (+z in the model) must come nearer the camera (smaller z) than its back.
    pose = Pose((0, 0, 0), (0, 0, 800), 1.0)
    front, back = pose.apply(np.array([[0, 0, 100.0], [0, 0, -100.0]]))
    assert front[2] < back[2]
    top = pose.apply(np.array([[0, 100.0, 0]]))[0]
    assert top[1] < 0  # model y up -> image up (camera y down)
