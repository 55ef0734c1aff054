"""Small mesh helpers shared by the simulator, the fitters and the writers."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (n, 3); unreferenced vertices get (0, 0, 0)."""
    tri = vertices[triangles]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(vertices, dtype=np.float64)
    for i in range(3):
        np.add.at(n, triangles[:, i], face_n)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def write_ply(path, vertices_mm: np.ndarray, triangles: np.ndarray) -> None:
    """Write a binary PLY mesh (camera frame, mm) atomically: no half-written file on failure."""
    path = Path(path)
    v = np.ascontiguousarray(vertices_mm, dtype="<f4")
    t = np.asarray(triangles, dtype="<i4")
    faces = np.empty(len(t), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"] = 3
    faces["idx"] = t
    header = (f"ply\nformat binary_little_endian 1.0\ncomment pointface fit, camera frame, mm\n"
              f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(t)}\nproperty list uchar int vertex_indices\nend_header\n")
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(v.tobytes())
        f.write(faces.tobytes())
    tmp.replace(path)
