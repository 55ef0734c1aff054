"""The embedded default model: a procedural population of heads turned into a PCA model.

Like BFM (200 registered scans -> mean, orthonormal basis, standard deviations), but the "scans"
are drawn from a parametric head: an ellipsoidal skull on a neck, with nose, brows, eye sockets,
cheeks, lips, chin, jaw, forehead and ears added as smooth radial bumps whose sizes and places
vary across the population. All heads share one (theta, y) grid, so they are in correspondence.
It is a synthetic model for demos and tests; real use loads BFM or ICT-FaceKit.
"""
from __future__ import annotations

import numpy as np

from .base import MorphableModel

GENERATOR_VERSION = 1
POPULATION = 200
COMPONENTS = 60
SEED = 2009
THETA = np.radians(np.linspace(-120.0, 120.0, 97))  # angle about the vertical axis, 0 = face
Y_MM = np.linspace(-160.0, 125.0, 115)             # height; the nose sits near y = -10

# name: (mean, relative or absolute spread, kind); kind "rel" multiplies, "abs" adds.
TRAITS = {
    "head_width": (76.0, 0.06, "rel"), "head_depth": (98.0, 0.05, "rel"),
    "head_height": (128.0, 0.05, "rel"), "jaw_width": (0.88, 0.06, "rel"),
    "face_length": (1.0, 0.05, "rel"),
    "nose_height": (24.0, 0.15, "rel"), "nose_width": (0.11, 0.15, "rel"),
    "nose_length": (50.0, 0.10, "rel"), "nose_bridge": (7.0, 0.25, "rel"),
    "brow_height": (5.0, 0.3, "rel"), "brow_y": (38.0, 3.0, "abs"),
    "eye_depth": (11.0, 0.2, "rel"), "eye_y": (22.0, 2.5, "abs"), "eye_spread": (0.34, 0.07, "rel"),
    "cheek_height": (7.0, 0.3, "rel"), "cheek_y": (-12.0, 4.0, "abs"),
    "lip_height": (7.0, 0.25, "rel"), "mouth_y": (-55.0, 3.0, "abs"),
    "chin_height": (7.0, 0.3, "rel"), "chin_y": (-92.0, 4.0, "abs"),
    "forehead_slope": (0.0, 6.0, "abs"),
    "ear_size": (28.0, 0.12, "rel"), "ear_out": (16.0, 0.25, "rel"), "ear_y": (0.0, 5.0, "abs"),
    "neck_radius": (56.0, 0.08, "rel"),
}


def _bump(t, y, t0, y0, st, sy, height):
    return height * np.exp(-0.5 * (((t - t0) / st) ** 2 + ((y - y0) / sy) ** 2))


def _smooth_max(a, b, k=8.0):
    return k * np.logaddexp(a / k, b / k)


def head_surface(traits: dict) -> np.ndarray:
    """Vertices (len(Y_MM) * len(THETA), 3) in mm, model frame (y up, face toward +z)."""
    t, y = np.meshgrid(THETA, Y_MM)  # rows: y, columns: theta
    a, b = traits["head_width"], traits["head_depth"]
    ys = y / traits["face_length"]
    below = ys < 0
    # The lower face narrows toward the jaw; the skull is a dome above.
    c = np.where(below, traits["head_height"] * 0.95, traits["head_height"])
    k = np.sqrt(np.clip(1.0 - (ys / c) ** 2, 0.02, 1.0))
    width = a * k * np.where(below, traits["jaw_width"] + (1 - traits["jaw_width"]) * k, 1.0)
    depth = b * k
    r_head = width * depth / np.sqrt((width * np.cos(t)) ** 2 + (depth * np.sin(t)) ** 2)
    # Neck: a cylinder set back from the face; the head blends into it below the jaw.
    rn = traits["neck_radius"]
    r_neck = np.where(y < -40.0, rn * (1.0 + 0.25 * np.cos(t)) - 12.0 * np.cos(t), 0.0)
    r = _smooth_max(r_head, r_neck)

    front = np.cos(t).clip(0, None) ** 2  # features fade out toward the sides
    nose_top = traits["nose_length"] / 2 + 10.0
    nose_tip_y = -traits["nose_length"] / 2 + 5.0
    along = np.clip((nose_top - ys) / (nose_top - nose_tip_y), 0.0, 1.0)  # 0 at bridge, 1 at tip
    nose_w = traits["nose_width"] * (0.6 + 0.6 * along)
    under = np.exp(-0.5 * (np.clip(nose_tip_y - ys, 0, None) / 5.0) ** 2)  # sharp fall under the tip
    above = (ys <= nose_top + 5.0) * np.exp(-0.5 * (np.clip(ys - nose_top, 0, None) / 4.0) ** 2)
    nose = (traits["nose_bridge"] + (traits["nose_height"] - traits["nose_bridge"]) * along ** 1.5)
    r += nose * np.exp(-0.5 * (t / nose_w) ** 2) * under * above
    es = traits["eye_spread"]
    for side in (-1.0, 1.0):
        r -= _bump(t, ys, side * es, traits["eye_y"], 0.14, 10.0, traits["eye_depth"])
        r += _bump(t, ys, side * (es + 0.05), traits["brow_y"], 0.25, 6.0, traits["brow_height"])
        r += _bump(t, ys, side * 0.55, traits["cheek_y"], 0.22, 14.0, traits["cheek_height"])
        # Ears stand out from the side of the head.
        r += _bump(t, y, side * 1.45, traits["ear_y"], 0.11, traits["ear_size"], traits["ear_out"])
    r += front * _bump(t, ys, 0.0, traits["mouth_y"] + 7.0, 0.22, 5.0, traits["lip_height"])
    r += front * _bump(t, ys, 0.0, traits["mouth_y"] - 7.0, 0.20, 5.0, traits["lip_height"] * 0.9)
    r -= front * _bump(t, ys, 0.0, traits["mouth_y"], 0.22, 2.0, 2.5)
    r += front * _bump(t, ys, 0.0, traits["chin_y"], 0.25, 11.0, traits["chin_height"])
    r += front * np.clip((ys - 55.0) / 50.0, 0, 1) * traits["forehead_slope"] * np.exp(-(t / 0.6) ** 2)
    return np.stack([r * np.sin(t), y, r * np.cos(t)], axis=-1).reshape(-1, 3)


def grid_triangles() -> np.ndarray:
    """Two triangles per grid cell, wound so that normals point out of the head."""
    nt, ny = len(THETA), len(Y_MM)
    idx = np.arange(nt * ny).reshape(ny, nt)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                           np.stack([b, d, c], -1).reshape(-1, 3)])
    return tris.astype(np.int32)


def sample_traits(rng: np.random.Generator) -> dict:
    out = {}
    for name, (mean, spread, kind) in TRAITS.items():
        z = float(np.clip(rng.standard_normal(), -3, 3))
        out[name] = mean * (1.0 + spread * z) if kind == "rel" else mean + spread * z
    return out


def build(population: int = POPULATION, components: int = COMPONENTS, seed: int = SEED
          ) -> MorphableModel:
    """PCA of `population` procedural heads, exactly as BFM was built from its scans."""
    rng = np.random.default_rng(seed)
    heads = np.stack([head_surface(sample_traits(rng)).ravel() for _ in range(population)])
    mean = heads.mean(axis=0)
    u, s, vt = np.linalg.svd(heads - mean, full_matrices=False)
    k = min(components, population - 1)
    basis = vt[:k].T                          # (3n, k), orthonormal columns
    sigma = s[:k] / np.sqrt(population - 1)   # standard deviations, mm
    # Fix each component's sign so that the model does not depend on the SVD's whims.
    signs = np.sign(basis[np.argmax(np.abs(basis), axis=0), np.arange(k)])
    basis = basis * signs
    mean = mean.reshape(-1, 3)
    t, y = np.meshgrid(THETA, Y_MM)
    t, y = t.ravel(), y.ravel()
    regions = {
        "ears": (np.abs(t) > np.radians(65)) & (np.abs(y) < 55),
        "neck": y < -105,
        "face": (np.abs(t) < np.radians(62)) & (y > -115),
    }
    landmarks = {"nose_tip": int(np.argmax(np.where(regions["face"], mean[:, 2], -np.inf)))}
    for name, (t0, y0) in {"eye_outer_right": (-0.52, 22), "eye_inner_right": (-0.17, 22),
                           "eye_inner_left": (0.17, 22), "eye_outer_left": (0.52, 22),
                           "mouth_right": (-0.3, -55), "mouth_left": (0.3, -55)}.items():
        landmarks[name] = int(np.argmin((t - t0) ** 2 * 2500 + (y - y0) ** 2))
    # The subject's right is the camera's left, at negative model x.
    return MorphableModel(name="pointface procedural default", mean=mean, basis=basis,
                          sigma=sigma, triangles=grid_triangles(), landmarks=landmarks,
                          regions=regions, source="embedded")
