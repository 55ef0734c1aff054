"""Small mesh helpers shared by the simulator, the fitters and the writers."""
from __future__ import annotations

from pathlib import Path

import numpy as np


class VertexNormals:
    """Area-weighted unit vertex normals of a fixed triangle list: the sum over each vertex's
    triangles is one sparse product, built once, so a fitter can afford it every iteration."""

    def __init__(self, triangles: np.ndarray, n_vertices: int):
        from scipy.sparse import csr_matrix

        triangles = np.asarray(triangles)
        rows = triangles.T.ravel()
        cols = np.tile(np.arange(len(triangles)), 3)
        self.triangles = triangles
        self._corners = [np.ascontiguousarray(triangles[:, i]) for i in range(3)]
        self._sum = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, len(triangles)))

    def __call__(self, vertices: np.ndarray) -> np.ndarray:
        """(n, 3) unit normals; unreferenced vertices get (0, 0, 0)."""
        i0, i1, i2 = self._corners
        a = vertices[i0]
        e1, e2 = vertices[i1] - a, vertices[i2] - a
        # The cross product written out: the same numbers as np.cross at 60 % of its time (a
        # Gauss-Newton fit takes the normals every iteration).
        n = np.empty_like(e1)
        n[:, 0] = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
        n[:, 1] = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
        n[:, 2] = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        n = self._sum @ n
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (n, 3); unreferenced vertices get (0, 0, 0)."""
    return VertexNormals(triangles, len(vertices))(vertices)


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
