"""Coarse alignment of the cropped mean face to the face region: multi-scale Open3D ICP."""
from __future__ import annotations

import numpy as np

from ..open3d_module import open3d
from ..pose import MODEL_TO_CAMERA, Pose
from ..threads import one_open3d_thread
from .problem import FitProblem

# Point-to-plane ICP from coarse to fine correspondence distances (mm).
ICP_DISTANCES_MM = (30.0, 15.0, 8.0)
ICP_ITERATIONS = 20
# Stop a stage once fitness and inlier RMSE change by less than this (relative): micrometres at
# the ~2 mm inlier RMSE of a face, and Gauss-Newton or the search refine the pose anyway.
ICP_RELATIVE_CHANGE = 1e-3
# Every fourth vertex of the crop is plenty for a rigid alignment, at a fraction of the time.
ICP_VERTEX_STRIDE = 4


def coarse_align(problem: FitProblem, start: Pose) -> tuple[Pose, dict]:
    """Rigid point-to-plane ICP of the mean face's crop onto the scan's point cloud, from the
    localiser's hypothesis `start` (see localise.py)."""
    o3d = open3d()

    # The scan's normals come from its pixel grid (no k-NN search), facing the camera already.
    points, normals = problem.surface.point_cloud()
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    target.normals = o3d.utility.Vector3dVector(normals)
    # Source points in the camera's axes (B applied), so ICP's rigid transform is R and t.
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        problem.mean[::ICP_VERTEX_STRIDE] @ MODEL_TO_CAMERA.T))
    transform = np.eye(4)
    transform[:3, :3] = start.rotation
    transform[:3, 3] = start.translation_mm
    result = None
    registration = o3d.pipelines.registration
    for distance in ICP_DISTANCES_MM:
        # A Tukey kernel: plain point-to-plane ICP can leap off a turned face in one step
        # (seen at 20 deg of yaw: fitness 0.9 -> 0) when a few far pairs dominate the system.
        estimation = registration.TransformationEstimationPointToPlane(
            registration.TukeyLoss(k=distance / 2))
        with one_open3d_thread():  # repeatable to the bit: see threads.py
            result = registration.registration_icp(
                source, target, distance, transform, estimation,
                registration.ICPConvergenceCriteria(ICP_RELATIVE_CHANGE, ICP_RELATIVE_CHANGE,
                                                    ICP_ITERATIONS))
        transform = np.asarray(result.transformation)
    pose = Pose.from_rotation(transform[:3, :3], transform[:3, 3], 1.0)
    return pose, {"icp_fitness": float(result.fitness), "icp_inlier_rmse_mm": float(result.inlier_rmse)}
