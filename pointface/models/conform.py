"""Load-time checks and documented corrections for every model layout (after the loader, before
use): the files in circulation differ in units, winding, basis scaling and landmark source, and a
loader that trusts its documentation fails silently on them.

- Units: a face is 100-450 mm across whatever the file's unit; a mean whose extent says
  micrometres, cm, dm or m is scaled to mm (with its sigmas); one that fits no unit is noted.
- Winding: the triangles around the nose tip must face out of the head (their normals away from
  the mesh's centre); reversed triangles are flipped.
- Basis: orthonormal columns; a scaled or non-orthogonal basis is re-expressed as an orthonormal
  basis times standard deviations (the same space of faces).
- Landmarks: the nose tip must be the face's most prominent point (within NOSE_TOLERANCE_MM of
  it); landmarks from a table that fails that check are dropped, and a mesh without landmarks
  gets them geometrically: the packaged ICT-FaceKit face, whose landmarks are labelled, aligned
  to its mean face by ICP (else the nose tip alone, as the most prominent point). A `landmarks`
  override (name -> vertex index) wins over all.
Every correction is one line in `model.notes`, which `pointface model info` prints.
"""
from __future__ import annotations

import numpy as np

from ..errors import ModelError
from ..open3d_module import open3d
from ..threads import one_open3d_thread

FACE_EXTENT_MM = (100.0, 450.0)
UNITS = ((1.0, "mm"), (10.0, "cm"), (1000.0, "m"), (100.0, "dm"), (1e-3, "micrometres"))
NOSE_TOLERANCE_MM = 15.0
ORTHONORMAL_TOLERANCE = 1e-3
MIN_COMPONENT_MM = 0.01  # below this at one sigma a component does not change a face


def conform(model, source: str, landmarks: dict | None = None):
    """The model with units, winding, basis and landmarks checked and corrected (see above)."""
    from dataclasses import replace

    notes = list(model.notes)
    mean, sigma, e_sigma = model.mean, model.sigma, model.expression_sigma
    extent = float(np.ptp(mean, axis=0).max())
    for factor, unit in UNITS:
        if FACE_EXTENT_MM[0] <= extent * factor <= FACE_EXTENT_MM[1]:
            break
    else:
        factor = 1.0
        notes.append(f"units: the mean is {extent:.4g} across, a face's size in no unit (um, mm, "
                     "cm, dm, m: 100-450 mm); left as read (`fit` refuses the model)")
    if factor != 1.0:
        mean, sigma = mean * factor, sigma * factor
        e_sigma = None if e_sigma is None else e_sigma * factor
        notes.append(f"units: the mean face is {extent:.4g} across as read (after the layout's own "
                     f"conversion), as if in {unit}: scaled to mm (x{factor:g})")
    basis = model.basis
    gram = basis.T @ basis
    if np.abs(gram - np.eye(len(gram))).max() > ORTHONORMAL_TOLERANCE:
        u, s, _ = np.linalg.svd(basis * sigma, full_matrices=False)
        keep = s > s.max() * 1e-9
        basis, sigma = u[:, keep], s[keep]
        notes.append(f"basis: its columns were not orthonormal; re-expressed as an orthonormal "
                     f"basis x standard deviations ({int(keep.sum())} components; coefficients "
                     "refer to the new components)")
    triangles = model.triangles
    if _winding_inward(mean, triangles):
        triangles = triangles[:, [0, 2, 1]]
        notes.append("winding: the triangles at the nose tip faced into the head; flipped")
    marks = dict(model.landmarks)
    if landmarks is not None:
        bad = {k: v for k, v in landmarks.items()
               if isinstance(v, bool) or not (isinstance(v, int) and 0 <= v < len(mean))}
        if bad:
            name, value = next(iter(bad.items()))
            raise ModelError(f"{source}: landmark override {name!r} = {value!r} is not a vertex "
                             f"index (0..{len(mean) - 1})")
        marks = dict(landmarks)
        notes.append(f"landmarks: {len(marks)} from the override file")
    else:
        geometric = geometric_nose_tip(mean)
        why = None
        if "nose_tip" in marks:
            off = float(np.linalg.norm(mean[marks["nose_tip"]] - mean[geometric]))
            if off > NOSE_TOLERANCE_MM:
                why = (f"the file's or table's nose tip (vertex {marks['nose_tip']}) is {off:.0f} mm "
                       "from the face's most prominent point; its landmarks were dropped")
        else:
            why = "no nose tip in the file"
        if why:
            transferred = transfer_landmarks(mean, geometric)
            if transferred:
                marks = transferred
                notes.append(f"landmarks: {why}; all {len(marks)} found geometrically, carried over "
                             "from the packaged ICT-FaceKit face aligned to this mean face by ICP "
                             f"(nose tip vertex {marks['nose_tip']})")
            else:
                marks = {"nose_tip": geometric}
                notes.append(f"landmarks: {why}; the nose tip found geometrically (vertex {geometric}), "
                             "no other landmark (the reference face did not align)")
    return replace(model, mean=mean, basis=basis, sigma=sigma, expression_sigma=e_sigma,
                   triangles=np.ascontiguousarray(triangles, dtype=np.int32), landmarks=marks,
                   notes=tuple(notes))


def unfit_for_faces(model) -> str | None:
    """Why `model` cannot be fitted to a real face, or None: a mean face whose size is a face's in
    no unit (FACE_EXTENT_MM after the unit correction), or components that do not change its
    shape (a basis or standard deviations read wrong: every fit would be the mean face)."""
    extent = float(np.ptp(model.mean, axis=0).max())
    if not FACE_EXTENT_MM[0] <= extent <= FACE_EXTENT_MM[1]:
        return (f"the mean face is {extent:.4g} mm across, a face's size in no unit "
                f"({FACE_EXTENT_MM[0]:g}-{FACE_EXTENT_MM[1]:g} mm): not a face model this can fit")
    if model.n_components:
        moves = model.largest_component_mm
        if moves < MIN_COMPONENT_MM:
            return (f"no component moves a vertex by {MIN_COMPONENT_MM:g} mm at one standard "
                    f"deviation (at most {moves:.2g} mm): check its basis and standard deviations")
    return None


def check_fittable(model) -> None:
    """Raise a ModelError naming the model's file when `unfit_for_faces` finds a reason: every
    scan would otherwise be refused as faceless, blaming the scans for the model."""
    unfit = unfit_for_faces(model)
    if unfit:
        raise ModelError(f"{model.source}: {unfit}")


TRANSFER_MIN_FITNESS = 0.6    # share of the reference face within TRANSFER_MAX_MM after ICP
TRANSFER_MAX_MM = 5.0


def transfer_landmarks(mean: np.ndarray, nose_tip: int) -> dict:
    """Landmarks of a mesh that has none: the packaged ICT-FaceKit face (a real face with
    labelled landmarks) is put nose tip on nose tip, aligned to this mean face by Open3D ICP with
    scale (inner face only), and each of its landmarks goes to the nearest vertex here. {} when
    the alignment is poor (not a face like it)."""
    o3d = open3d()

    from . import load_model

    reference = load_model("default")
    inner = np.flatnonzero(reference.regions["inner_face"])
    source = reference.mean[inner] - reference.mean[reference.nose_tip] + mean[nose_tip]
    near = np.linalg.norm(mean - mean[nose_tip], axis=1) < 110.0
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(mean[near]))
    with one_open3d_thread():  # repeatable to the bit: see threads.py
        result = o3d.pipelines.registration.registration_icp(
            o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source)), target, 10.0, np.eye(4),
            o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=True),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60))
    check = o3d.pipelines.registration.evaluate_registration(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source)), target, TRANSFER_MAX_MM,
        result.transformation)
    if check.fitness < TRANSFER_MIN_FITNESS:
        return {}
    from scipy.spatial import cKDTree

    moved = (np.c_[reference.mean - reference.mean[reference.nose_tip] + mean[nose_tip],
                   np.ones(reference.n_vertices)] @ result.transformation.T)[:, :3]
    tree = cKDTree(mean)
    return {name: int(tree.query(moved[index])[1]) for name, index in reference.landmarks.items()}


def geometric_nose_tip(mean: np.ndarray) -> int:
    """The most prominent vertex toward +z (the face's direction in every supported layout)
    among those near the head's left-right middle."""
    middle = np.abs(mean[:, 0] - np.median(mean[:, 0])) < 0.15 * np.ptp(mean[:, 0])
    candidates = np.flatnonzero(middle) if middle.any() else np.arange(len(mean))
    return int(candidates[np.argmax(mean[candidates, 2])])


def _winding_inward(mean: np.ndarray, triangles: np.ndarray) -> bool:
    """Whether the triangles within 30 mm of the nose tip face into the head on the whole."""
    tip = mean[geometric_nose_tip(mean)]
    a, b, c = (mean[triangles[:, i]] for i in range(3))
    centres = (a + b + c) / 3
    near = np.linalg.norm(centres - tip, axis=1) < 30.0
    if not near.any():
        return False
    normals = np.cross(b[near] - a[near], c[near] - a[near])  # area-weighted
    outward = centres[near] - mean.mean(axis=0)
    return float(np.sum(normals * outward)) < 0
