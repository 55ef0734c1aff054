"""Fit the real Kinect v2 frames of ../shared/data/kinect2-faces and the PCL Kinect v1 frame;
compare with the hand-labelled landmarks; write the tables to BENCHMARKS.md.

Usage: python benchmarks/real_frames.py [--step 1] [--models ict,default]

Per frame: `pointface fit`'s defaults (localisation on the whole crop, gauss-newton, 20
components, the sidecar intrinsics). Landmark error: the fitted model's landmark vertex (camera
frame) against the labelled pixel back-projected with the median depth of its 3x3 neighbourhood,
in mm (3-D). Nose-tip detection error: the localiser's candidate pixel against the label, in px
and in mm at the frame's depth. Consistency: distances between fitted coefficient vectors (shape
only, first 10 components, in sigmas) of one person's frames against those between people.
"""
from __future__ import annotations

from pointface.threads import single_threaded_defaults

single_threaded_defaults()  # as `pointface fit` runs, before numpy loads

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from common import ROOT, SHARED, machine, markdown_table, rotation_angle_deg, write_section  # noqa: E402

from pointface.camera import backproject, load_intrinsics_json  # noqa: E402
from pointface.depth import load_depth  # noqa: E402
from pointface.fitting import FitOptions, fit_scan  # noqa: E402
from pointface.models import load_model  # noqa: E402

FACES = SHARED / "data" / "kinect2-faces"
PCL = SHARED / "data" / "pcl-person-kinect1" / "person_depth_mm.png"
MODELS = {"ict": SHARED / "models" / "ict-facekit" / "FaceXModel", "default": "default",
          "procedural": "procedural"}
NAMES = ("nose_tip", "eye_outer_right", "eye_inner_right", "eye_inner_left", "eye_outer_left",
         "mouth_right", "mouth_left")
# Labelled points that expressions move least (points15.json): the head's rotation between two
# frames of one person is measured on them.
RIGID_POINTS = ("eye_outer_right", "eye_inner_right", "eye_inner_left", "eye_outer_left",
                "nose_tip", "nostril_right", "nostril_left")


def labelled_point(depth, uv):
    """The labelled pixel back-projected (camera frame, mm) with its neighbourhood's median depth."""
    u, v = int(round(uv[0])), int(round(uv[1]))
    window = depth.depth_mm[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2]
    window = window[window > 0]
    if window.size == 0:
        return None
    return backproject(depth.intrinsics, np.array([uv[0]]), np.array([uv[1]]),
                       np.array([np.median(window)]))[0]


def fit_frames(model, frames):
    rows = []
    options = FitOptions(components=20)
    for path in frames:
        k = load_intrinsics_json(path.with_name(path.stem + ".intrinsics.json"))
        depth = load_depth(path, k)
        labels = json.loads(path.with_name(path.stem + ".landmarks.json").read_text())
        points15 = json.loads(path.with_name(path.stem + ".points15.json").read_text())
        start = time.perf_counter()
        result, _ = fit_scan(depth, model, options)
        seconds = time.perf_counter() - start
        row = {"person": path.parent.name, "frame": path.stem, "status": result.status,
               "fit_s": seconds, "reasons": "; ".join(result.reasons),
               **{k: result.checks.get(k) for k in ("inlier_share", "robust_residual_mm",
                                                     "face_to_smooth", "icp_fitness")}}
        best = result.localisation.get("best")
        if best:
            cu, cv = best["nose_px"]
            tu, tv = labels["nose_tip"]
            z = depth.depth_mm[int(tv), int(tu)] or np.median(depth.depth_mm[depth.valid])
            row["candidate_px"] = float(np.hypot(cu - tu, cv - tv))
            row["candidate_mm"] = row["candidate_px"] * z / k.fx
        if result.shape_coefficients:
            vertices = result.pose.apply(model.instance(result.shape_coefficients,
                                                        result.expression_coefficients or None))
            for name in NAMES:
                target = labelled_point(depth, labels[name])
                if target is not None and name in model.landmarks:
                    row[f"{name}_mm"] = float(np.linalg.norm(vertices[model.landmarks[name]] - target))
            row["coefficients"] = list(result.shape_coefficients[:10])
            row["yaw_deg"] = result.pose.rotation_deg[1]
            row["rotation"] = result.pose.rotation.ravel().tolist()
        rigid = {name: labelled_point(depth, points15[name]) for name in RIGID_POINTS}
        row["rigid_points"] = {name: p.tolist() for name, p in rigid.items() if p is not None}
        rows.append(row)
        print(f"{path.parent.name}/{path.name}: {result.status:11s} nose {row.get('nose_tip_mm', np.nan):6.1f} mm  "
              f"{seconds:.2f} s  {row['reasons'][:80]}", flush=True)
    return pd.DataFrame(rows)


def consistency(table):
    """Median distance (sigmas) between coefficient vectors of one person and of different people."""
    ok = table[table.status == "ok"].dropna(subset=["coefficients"])
    vectors = np.array(ok.coefficients.tolist())
    people = ok.person.to_numpy()
    d = np.linalg.norm(vectors[:, None] - vectors[None], axis=2)
    same = people[:, None] == people[None]
    upper = np.triu(np.ones_like(d, bool), 1)
    return float(np.median(d[same & upper])), float(np.median(d[~same & upper]))


def kabsch_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation R that best maps points a onto points b (least squares, after centring)."""
    u, _, vt = np.linalg.svd((a - a.mean(axis=0)).T @ (b - b.mean(axis=0)))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


def rotation_agreement(table, min_points=6):
    """For every pair of one person's ok fits: the head's rotation from one frame to the other
    as the fits have it (R_j R_i^T) against the rotation of the labelled rigid points (Kabsch,
    on at least min_points seen in both). Returns (disagreement, labelled rotation, fitted
    rotation), in deg per pair; the labels' own noise (a pixel is 2.5 mm at 0.9 m) is part of
    the disagreement."""
    ok = table[(table.status == "ok")].dropna(subset=["rotation"])
    disagreement, turned, fitted = [], [], []
    for _, group in ok.groupby("person"):
        rows = group.to_dict("records")
        for i in range(len(rows)):
            for j in range(i + 1, len(rows)):
                a, b = rows[i]["rigid_points"], rows[j]["rigid_points"]
                common = [n for n in RIGID_POINTS if n in a and n in b]
                if len(common) < min_points:
                    continue
                labelled = kabsch_rotation(np.array([a[n] for n in common]), np.array([b[n] for n in common]))
                ri = np.reshape(rows[i]["rotation"], (3, 3))
                rj = np.reshape(rows[j]["rotation"], (3, 3))
                disagreement.append(rotation_angle_deg(labelled.T @ (rj @ ri.T)))
                turned.append(rotation_angle_deg(labelled))
                fitted.append(rotation_angle_deg(rj @ ri.T))
    return np.asarray(disagreement), np.asarray(turned), np.asarray(fitted)


def summary(name, table):
    ok = table.status == "ok"
    nose = table.nose_tip_mm
    corners = table[[f"{n}_mm" for n in NAMES[1:]]].to_numpy().ravel()
    corners = corners[np.isfinite(corners)]
    within, between = consistency(table)
    failed_far = int(((table.nose_tip_mm > 20) & ok).sum())
    disagreement, turned, fitted = rotation_agreement(table)
    # Turned by both accounts: label noise alone can make a still head look turned.
    far = (turned > 15) & (fitted > 15)
    return {"model": name, "frames": len(table), "ok": int(ok.sum()),
            "nose candidate median mm": round(float(table.candidate_mm.median()), 1),
            "fitted nose median mm": round(float(nose.median()), 1),
            "fitted nose within 10 mm": f"{100 * float((nose <= 10).mean()):.1f} %",
            "ok fits > 20 mm off": failed_far,
            "eye/mouth corners median mm": round(float(np.median(corners)), 1) if corners.size else None,
            "same person / between people (sigma)": f"{within:.2f} / {between:.2f}",
            "head rotation between frames: fitted vs labelled, median / 90 % deg (pairs)":
                f"{np.median(disagreement):.1f} / {np.quantile(disagreement, 0.9):.1f} ({len(disagreement)}; "
                f"labelled median {np.median(turned):.1f}; turned > 15 deg by both: "
                f"{np.median(disagreement[far]) if far.any() else np.nan:.1f}, {int(far.sum())} pairs)"
                if len(disagreement) else "",
            "median fit s": round(float(table.fit_s.median()), 2)}


def pcl_frame(model):
    k = load_intrinsics_json(PCL.with_name(PCL.stem + ".intrinsics.json"))
    result, _ = fit_scan(load_depth(PCL, k), model, FitOptions(components=20))
    nose = None
    if result.shape_coefficients:
        from pointface.camera import project

        nose = project(k, result.pose.apply(model.mean[[model.nose_tip]]))[0].round(0).tolist()
    return result, nose


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--step", type=int, default=1, help="fit every STEP-th frame")
    parser.add_argument("--models", default="default,ict,procedural")
    args = parser.parse_args()
    if not FACES.exists():
        sys.exit(f"{FACES} is absent")
    frames = sorted(FACES.glob("person*/*.png"))[::args.step]
    out = ROOT / "benchmarks" / "out"
    out.mkdir(exist_ok=True)
    rows, pcl = [], []
    for name in args.models.split(","):
        model = load_model(MODELS[name])
        table = fit_frames(model, frames)
        table.to_csv(out / f"real_frames_{name}.csv", index=False)
        rows.append(summary(name, table))
        result, nose = pcl_frame(model)
        pcl.append(f"- {name}: status **{result.status}**"
                   + (f", fitted nose tip at pixel {nose}" if nose else "")
                   + (f" ({'; '.join(result.reasons)})" if result.reasons else ""))
    frame = pd.DataFrame(rows)
    print(frame.to_string(index=False))
    text = (f"## Real Kinect frames\n\nMachine: {machine()}. Script: `benchmarks/real_frames.py`"
            f" (every {args.step}. frame).\n\n"
            f"`../shared/data/kinect2-faces`: {len(frames)} real Kinect v2 face crops of 6 people "
            "(0.7-1.0 m, expressions changing every frame, hand-labelled landmarks), fitted with "
            "`pointface fit`'s defaults. Errors are 3-D distances between the fitted model's "
            "landmark vertices and the labelled pixels back-projected. Head rotation between "
            "frames: for every pair of one person's ok fits, the rotation from one frame to the "
            "other as the fits have it against the rotation of the labelled eye corners, nose tip "
            "and nostrils back-projected (Kabsch, at least 6 of the 7 seen in both frames); the "
            "labels' own noise (a pixel is 2.5 mm at 0.9 m) is part of it.\n\n"
            + markdown_table(frame)
            + "\n\n`../shared/data/pcl-person-kinect1` (real Kinect v1 frame, person with torso, "
              "head in profile, facing image-right):\n" + "\n".join(pcl) + "\n")
    write_section("real-frames", text)


if __name__ == "__main__":
    main()
