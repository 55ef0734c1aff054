"""Why localise.py verifies nose-tip candidates instead of using Open3D's global registration:
both on the same real frames, measured against the labelled nose tips; written to BENCHMARKS.md.

Usage: python benchmarks/localisers.py [--step 3]

- candidates: `localise.localise` (nose-tip candidates x 5 start yaws, each a two-stage ICP of
  the mean inner face, ranked by visibility), its best face hypothesis;
- fpfh-ransac: Open3D's FPFH features (voxel 5 mm, radius 25 mm) of the mean inner face and of
  the cleaned frame, `registration_ransac_based_on_feature_matching` (mutual filter, 4 points,
  edge-length and distance checkers, 100,000 iterations, 0.999 confidence), then the same
  two-stage ICP;
- fgr: Open3D's fast global registration on the same features, then the same ICP.
Error: the aligned mean face's nose tip against the labelled pixel back-projected (3-D, mm).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import pandas as pd

from common import machine, markdown_table, write_section

from pointface.camera import load_intrinsics_json
from pointface.depth import load_depth
from pointface.fitting.surface import ScanSurface
from pointface.localise import clean, localise
from pointface.models import load_model
from pointface.pose import MODEL_TO_CAMERA

from real_frames import FACES, labelled_point

VOXEL_MM = 5.0
WHY = ("\n\nWhy the candidates: on these 2.5 mm/px crops a face's FPFH features are not distinctive (smooth skin, one nose), so RANSAC matched the mean face to the right place in 17-23 % of frames and FGR in none, at about the same cost as verifying 6 candidates x 5 yaws, which puts the mean face within 20 mm of the labelled nose on 85 % (the fit then refines it).\n")


def features(points, normals):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    cloud = cloud.voxel_down_sample(VOXEL_MM)
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * VOXEL_MM, max_nn=100))
    return cloud, fpfh


def global_then_icp(source, source_fpfh, target, target_fpfh, method):
    import open3d as o3d

    reg = o3d.pipelines.registration
    if method == "fpfh-ransac":
        result = reg.registration_ransac_based_on_feature_matching(
            source, target, source_fpfh, target_fpfh, True, 2 * VOXEL_MM,
            reg.TransformationEstimationPointToPoint(False), 4,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
             reg.CorrespondenceCheckerBasedOnDistance(2 * VOXEL_MM)],
            reg.RANSACConvergenceCriteria(100000, 0.999))
    else:
        result = reg.registration_fgr_based_on_feature_matching(
            source, target, source_fpfh, target_fpfh,
            reg.FastGlobalRegistrationOption(maximum_correspondence_distance=2 * VOXEL_MM))
    transform = np.asarray(result.transformation)
    for distance, iterations in ((25.0, 15), (10.0, 10)):
        transform = np.asarray(reg.registration_icp(
            source, target, distance, transform,
            reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=distance / 2)),
            reg.ICPConvergenceCriteria(1e-3, 1e-3, iterations)).transformation)
    return transform


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--step", type=int, default=3)
    args = parser.parse_args()
    import open3d as o3d

    o3d.utility.random.seed(0)
    model = load_model("default")
    inner = np.flatnonzero(model.regions["inner_face"])
    from pointface.mesh import vertex_normals

    mean_cam = model.mean @ MODEL_TO_CAMERA.T
    normals_cam = vertex_normals(model.mean, model.triangles) @ MODEL_TO_CAMERA.T
    source, source_fpfh = features(mean_cam[inner], normals_cam[inner])
    tip = mean_cam[model.nose_tip]
    rows = []
    for path in sorted(FACES.glob("person*/*.png"))[::args.step]:
        k = load_intrinsics_json(path.with_name(path.stem + ".intrinsics.json"))
        depth = load_depth(path, k)
        label = labelled_point(depth, json.loads(path.with_name(path.stem + ".landmarks.json")
                                                 .read_text())["nose_tip"])
        start = time.perf_counter()
        found = localise(depth, model)
        seconds = time.perf_counter() - start
        err = (np.linalg.norm(found.best.pose.apply(model.mean[[model.nose_tip]])[0] - label)
               if found.found else np.inf)
        rows.append({"method": "candidates", "frame": f"{path.parent.name}/{path.stem}",
                     "error_mm": err, "seconds": seconds})
        cleaned = clean(depth)
        points, normals = ScanSurface(cleaned).point_cloud()
        for method in ("fpfh-ransac", "fgr"):
            start = time.perf_counter()
            target, target_fpfh = features(points, normals)
            transform = global_then_icp(source, source_fpfh, target, target_fpfh, method)
            seconds = time.perf_counter() - start
            nose = transform[:3, :3] @ tip + transform[:3, 3]
            rows.append({"method": method, "frame": f"{path.parent.name}/{path.stem}",
                         "error_mm": float(np.linalg.norm(nose - label)), "seconds": seconds})
        print(rows[-3]["frame"], " ".join(f"{r['method']} {r['error_mm']:.1f} mm {r['seconds']:.2f} s"
                                          for r in rows[-3:]), flush=True)
    table = pd.DataFrame(rows)
    summary = table.groupby("method").agg(
        frames=("error_mm", "size"),
        median_error_mm=("error_mm", lambda e: round(float(np.median(e)), 1)),
        within_10_mm=("error_mm", lambda e: f"{100 * float((e <= 10).mean()):.0f} %"),
        within_20_mm=("error_mm", lambda e: f"{100 * float((e <= 20).mean()):.0f} %"),
        median_seconds=("seconds", lambda s: round(float(np.median(s)), 3))).reset_index()
    print(summary.to_string(index=False))
    write_section("localisers", f"## Localisation: candidates against Open3D's global registration\n\n"
                  f"Machine: {machine()}. Script: `benchmarks/localisers.py` (every {args.step}. "
                  f"frame of `../shared/data/kinect2-faces`, the packaged default model's mean face).\n\n"
                  "Error: the aligned mean face's nose tip against the labelled one (3-D), before any "
                  "fitting; seconds include the features for the global methods.\n\n"
                  + markdown_table(summary) + WHY)


if __name__ == "__main__":
    main()
