"""ICT-FaceKit `FaceXModel/` folders: a neutral mesh plus one OBJ per identity mode (cm)."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..errors import ModelError
from .base import NOSE_ANCHOR, MorphableModel

MM_PER_CM = 10.0
# Vertex ranges from ICT-FaceKit's README: the face area (with ears and the front of the neck),
# the narrow inner face, and head and neck. The identity modes are orthogonal only over the whole
# mesh, so every vertex is kept; triangles are kept for the skin (face, head, neck) only, because
# eyeballs, teeth and sockets are not what a depth camera sees.
FACE_END, INNER_FACE_END, HEAD_END = 9409, 6706, 11248
# iBUG 68-point positions in `idx_to_landmark_verts`.
IBUG = {"nose_tip": 30, "eye_outer_right": 36, "eye_inner_right": 39, "eye_inner_left": 42,
        "eye_outer_left": 45, "mouth_right": 48, "mouth_left": 54}
EXPRESSIONS = ("jawOpen", "eyeBlink_L", "eyeBlink_R")
PRONASALE_SEARCH_MM = 10.0


def pronasale(mean_mm: np.ndarray, skin: np.ndarray, near: int) -> int:
    """The nose tip as people label it on depth: the most anterior skin vertex (face toward +z)
    within PRONASALE_SEARCH_MM of iBUG point 30, which sits 3 mm above it on the ICT mean
    (kinect2-faces: the fitted tip's median error 4.1 mm at iBUG 30, 2.6 mm here)."""
    close = skin[np.linalg.norm(mean_mm[skin] - mean_mm[near], axis=1) <= PRONASALE_SEARCH_MM]
    return int(close[np.argmax(mean_mm[close, 2])])


def _obj_text(path: Path) -> str:
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise ModelError(f"{path}: not an OBJ file (not UTF-8 text)") from None
    except OSError as exc:
        raise ModelError(f"{path}: cannot read ({exc.strerror})") from None


def read_obj_vertices(path: Path, count: int | None = None) -> np.ndarray:
    """The `v x y z` lines of an OBJ file as (n, 3) float64 (the first `count` only, if given)."""
    text = _obj_text(path)
    rows = re.findall(r"^v\s+(\S+)\s+(\S+)\s+(\S+)", text, flags=re.M)
    if not rows:
        raise ModelError(f"{path}: no vertices in this OBJ file")
    try:
        v = np.array(rows[:count] if count else rows, dtype=np.float64)
    except ValueError:
        raise ModelError(f"{path}: malformed vertex line") from None
    return v


def read_obj_triangles(path: Path, keep: int) -> np.ndarray:
    """Faces (triangles and quads, split) whose vertices all lie below index `keep`; 0-based."""
    tris = []
    for number, line in enumerate(_obj_text(path).splitlines(), 1):
        if not line.startswith("f ") and line.strip() != "f":
            continue
        try:
            idx = [int(p.split("/")[0]) - 1 for p in line.split()[1:]]
        except ValueError:
            idx = []
        if len(idx) < 3 or min(idx) < 0:
            raise ModelError(f"{path}: line {number}: a face needs three or more vertex numbers, "
                             f"got {line.strip()[:40]!r}")
        if max(idx) >= keep:
            continue
        for i in range(1, len(idx) - 1):
            tris.append((idx[0], idx[i], idx[i + 1]))
    return np.asarray(tris, dtype=np.int32)


def load(folder: Path) -> MorphableModel:
    folder = Path(folder)
    neutral_path = folder / "generic_neutral_mesh.obj"
    if not neutral_path.exists():
        raise ModelError(f"{folder}: not an ICT-FaceKit folder (no generic_neutral_mesh.obj)")
    neutral = read_obj_vertices(neutral_path)
    if len(neutral) < HEAD_END:
        raise ModelError(f"{neutral_path}: {len(neutral)} vertices, expected at least {HEAD_END}")
    identities = sorted(folder.glob("identity[0-9][0-9][0-9].obj"))
    if not identities:
        raise ModelError(f"{folder}: no identityNNN.obj files")
    modes = np.stack([_offset(p, neutral) for p in identities], axis=1)  # (3n, k)
    sigma = np.linalg.norm(modes, axis=0)
    basis = modes / sigma
    expressions = [(name, folder / f"{name}.obj") for name in EXPRESSIONS
                   if (folder / f"{name}.obj").exists()]
    e_basis = e_sigma = None
    if expressions:
        e_modes = np.stack([_offset(p, neutral) for _, p in expressions], axis=1)
        e_sigma = np.linalg.norm(e_modes, axis=0)  # coefficient 1 = the full blendshape
        e_basis = e_modes / e_sigma
    landmarks = {}
    index_file = folder / "vertex_indices.json"
    if index_file.exists():
        try:
            ibug = json.loads(index_file.read_text())["idx_to_landmark_verts"]
            landmarks = {k: int(ibug[i]) for k, i in IBUG.items()}
        except (ValueError, KeyError, IndexError):
            raise ModelError(f"{index_file}: no usable idx_to_landmark_verts") from None
    n = len(neutral)
    triangles = read_obj_triangles(neutral_path, HEAD_END)
    if "nose_tip" in landmarks:
        # iBUG 30 stays the anchor of localisation and fitting (MorphableModel.nose_anchor);
        # the nose tip a user labels is the pronasale.
        landmarks[NOSE_ANCHOR] = landmarks["nose_tip"]
        landmarks["nose_tip"] = pronasale(neutral * MM_PER_CM, np.unique(triangles), landmarks["nose_tip"])
    # The skin (face, head, neck): the crop by depth behind the nose tip then drops ears, neck and
    # the back of the head. (The face area alone leaves out pieces in front of the eyes.)
    face = np.arange(n) < HEAD_END
    return MorphableModel(
        name=f"ICT-FaceKit ({len(identities)} identities)", mean=neutral * MM_PER_CM,
        basis=basis, sigma=sigma * MM_PER_CM, triangles=triangles,
        landmarks=landmarks,
        regions={"face": face, "ict_face_area": np.arange(n) < FACE_END,
                 "ict_inner_face": np.arange(n) < INNER_FACE_END},
        expression_basis=e_basis, expression_sigma=None if e_sigma is None else e_sigma * MM_PER_CM,
        expression_names=tuple(name for name, _ in expressions), expression_kind="blendshape",
        source=str(folder))


def _offset(path: Path, neutral: np.ndarray) -> np.ndarray:
    v = read_obj_vertices(path, len(neutral))
    if len(v) < len(neutral):
        raise ModelError(f"{path}: {len(v)} vertices, the neutral mesh has {len(neutral)}")
    return (v - neutral).ravel()
