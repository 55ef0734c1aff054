"""Fit hard simulated frames (torso, walls, chairs, flying pixels, fringes, beards, glasses,
hands; Kinect v1 and v2; 0.5-1.5 m; yaw to +-60 deg) and frames without a face; write the
tables to BENCHMARKS.md.

Usage: python benchmarks/hard_sim.py [--scans 100] [--quick]

In-span: faces drawn from the fitted model itself (the best case), shape RMSE over the inner
face after rigid alignment (evaluation.shape_rmse). Out of span: ICT faces drawn from all 20
identity modes fitted with the first 10 (the fitted model leaves 10 out), against ICT faces
drawn from the first 10 only, fitted the same way (in span); both measured by surface distance:
the RMS distance (mm) from the true inner face's vertices (camera frame) to the fitted mesh.
Also the procedural model's heads fitted with ICT (another head geometry altogether), and ICT
faces with expressions (jawOpen and blinks, which the fit has, and a smile, which no model here
has) beside the same frames without. Non-faces: walls, balls, torsos without a head, empty
rooms; every one must be refused.
"""
from __future__ import annotations

from pointface.threads import single_threaded_defaults

single_threaded_defaults()  # as `pointface fit` runs, before numpy loads

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from common import ROOT, SHARED, machine, markdown_table, rotation_angle_deg, write_section  # noqa: E402

from pointface.camera import KINECT_V1, KINECT_V2  # noqa: E402
from pointface.depth import DepthMap, check_depth_map  # noqa: E402
from pointface.evaluation import shape_rmse  # noqa: E402
from pointface.fitting import FitOptions, fit  # noqa: E402
from pointface.models import load_model  # noqa: E402
from pointface.pose import Pose  # noqa: E402
from pointface.synth import random_pose, random_scene, synthesize, synthesize_non_face  # noqa: E402

ICT = SHARED / "models" / "ict-facekit" / "FaceXModel"
CAMERAS = {"kinect-v1": KINECT_V1, "kinect-v2": KINECT_V2}


def surface_rms(truth_model, truth, fitted_model, result) -> float:
    """RMS distance (mm) from the true inner face (camera frame) to the fitted mesh."""
    idx = np.flatnonzero(truth_model.regions["inner_face"])
    true_pts = Pose.from_dict(truth["pose"]).apply(
        truth_model.instance(truth["shape_coefficients"], vertices=idx))
    fitted = result.pose.apply(fitted_model.instance(result.shape_coefficients))
    return _rms_to_mesh(true_pts, fitted, fitted_model)


def rotation_error_deg(truth, result) -> float:
    """The angle (deg) of the rotation between the true and the fitted head rotation (the same
    model's frame on both sides)."""
    relative = Pose.from_dict(truth["pose"]).rotation.T @ result.pose.rotation
    return rotation_angle_deg(relative)


def nose_error_mm(fitted_model, result, truth) -> float:
    """3-D distance (mm, camera frame) between the fitted and the true nose tip."""
    tip = fitted_model.instance(result.shape_coefficients, result.expression_coefficients,
                                vertices=[fitted_model.nose_tip])
    return float(np.linalg.norm(result.pose.apply(tip)[0] - np.asarray(truth["nose_tip_mm"], float)))


def span_floor_rms(model, truth, components) -> float:
    """The best a fit with the first `components` modes can do for a face of `model`: RMS
    distance (mm) from the true inner face to the least-squares approximation of its vertices
    by those modes (noise-free, pose known)."""
    idx = np.flatnonzero(model.regions["inner_face"])
    shape = model.instance(truth["shape_coefficients"], vertices=idx)
    block = (model.component_block(components, idx) * model.sigma[:components]).reshape(-1, components)
    alpha, *_ = np.linalg.lstsq(block, (shape - model.mean[idx]).ravel(), rcond=None)
    return _rms_to_mesh(shape, model.instance(alpha), model)


def _rms_to_mesh(points, vertices, model) -> float:
    """RMS distance (mm) from points to the model's crop triangles on `vertices`."""
    import open3d as o3d

    tri = model.triangles[np.isin(model.triangles, np.flatnonzero(model.regions["crop"])).all(axis=1)]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                        o3d.core.Tensor(tri.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    return float(np.sqrt(np.mean(d ** 2)))


def expression_draws(model, seed):
    """What a face of `seed` expresses, from a stream of its own (the frame's other draws stay
    the same): the model's jawOpen (0.2-0.8) and blinks (0.5-1) where it has them, each with
    probability 0.4 and 0.2, and a smile no model here can make (3-9 mm, `synth.smile_offsets`)
    with probability 0.5. Returns (expression coefficients or None, smile mm, label)."""
    rng = np.random.default_rng([seed, 7])
    jaw, blink, smile = rng.random(3) < (0.4, 0.2, 0.5)
    amounts = rng.uniform((0.2, 0.5, 3.0), (0.8, 1.0, 9.0))
    names = list(model.expression_names)
    expression = np.zeros(len(names)) if names else None
    for name, on, value in (("jawOpen", jaw, amounts[0]), ("eyeBlink_L", blink, amounts[1]),
                            ("eyeBlink_R", blink, amounts[1])):
        if on and name in names:
            expression[names.index(name)] = value
    label = "+".join(w for w, on in (("jaw open", jaw and "jawOpen" in names), ("blink", blink and
                                     "eyeBlink_L" in names), ("smile", smile)) if on) or "neutral"
    return expression, float(amounts[2]) if smile else 0.0, label


def frame(truth_model, seed, yaw_limit=60.0, modes=None, nose_depth_mm=(500.0, 1500.0),
          expressions=False, pitch_limit=20.0, roll_limit=15.0):
    """A hard frame of a random face of truth_model (only its first `modes` components when
    given), its nose tip at a depth drawn from `nose_depth_mm`; with `expressions` the face
    also expresses what `expression_draws` gives."""
    rng = np.random.default_rng(seed)
    camera = "kinect-v2" if seed % 2 else "kinect-v1"
    k = CAMERAS[camera]
    alpha = np.clip(rng.standard_normal(truth_model.n_components), -3, 3)
    if modes is not None:
        alpha[modes:] = 0.0
    shape = truth_model.instance(alpha)
    pose = random_pose(truth_model, shape, k, rng, nose_depth_mm=nose_depth_mm,
                       yaw_deg=(-yaw_limit, yaw_limit), pitch_deg=(-pitch_limit, pitch_limit),
                       roll_deg=(-roll_limit, roll_limit))
    scene = random_scene(rng, camera)
    expression, smile_mm, label = expression_draws(truth_model, seed) if expressions else (None, 0.0, "neutral")
    scan, truth = synthesize(truth_model, rng=rng, coefficients=alpha, pose=pose, intrinsics=k,
                             scene=scene, expression=expression, smile_mm=smile_mm)
    truth["expression_label"] = label
    return DepthMap(check_depth_map(scan), k, f"sim{seed}"), truth, camera, scene


def run_faces(truth_name, truth_model, fit_name, fit_model, n, seed0, components=20, modes=None,
              **frame_options):
    rows = []
    for i in range(n):
        depth, truth, camera, scene = frame(truth_model, seed0 + i, modes=modes, **frame_options)
        start = time.perf_counter()
        result = fit(depth, fit_model, FitOptions(components=components))
        seconds = time.perf_counter() - start
        row = {"faces": truth_name, "fitted": fit_name, "scan": i, "camera": camera,
               "yaw_abs_deg": abs(truth["pose"]["rotation_deg"][1]),
               "tilt_abs_deg": max(abs(truth["pose"]["rotation_deg"][0]), abs(truth["pose"]["rotation_deg"][2])),
               "nose_depth_mm": truth.get("nose_tip_mm", [0, 0, np.nan])[2],
               "status": result.status, "fit_s": seconds, "reasons": "; ".join(result.reasons),
               "expression": truth["expression_label"],
               "occluders": "+".join(n for n, on in (("fringe", scene.fringe_mm), ("beard", scene.beard_mm),
                                                      ("glasses", scene.glasses), ("hand", scene.hand)) if on)}
        row["nose_hidden"] = nose_hidden(depth, truth)
        if result.shape_coefficients:
            row["nose_error_mm"] = nose_error_mm(fit_model, result, truth)
            if truth_model is fit_model:
                row["shape_rmse_mm"] = shape_rmse(fit_model, result.shape_coefficients,
                                                  truth["shape_coefficients"])
                row["rotation_error_deg"] = rotation_error_deg(truth, result)
            row["surface_rms_mm"] = surface_rms(truth_model, truth, fit_model, result)
        if truth_model is fit_model and components < truth_model.n_components:
            row["span_floor_rms_mm"] = span_floor_rms(truth_model, truth, components)
        rows.append(row)
        print(f"{truth_name}->{fit_name} {i:3d} {camera} yaw {row['yaw_abs_deg']:4.0f} "
              f"z {row['nose_depth_mm']:5.0f} {result.status:11s} rmse {row.get('shape_rmse_mm', np.nan):5.2f} "
              f"surf {row.get('surface_rms_mm', np.nan):5.2f} {seconds:.2f} s {row['occluders']} {row['reasons'][:90]}", flush=True)
    return pd.DataFrame(rows)


def nose_hidden(depth, truth, margin_mm=10.0) -> bool:
    """Whether the camera does not see the true nose tip: outside the frame, no depth around
    its pixel, or the median depth of the 3 x 3 pixels there more than margin_mm in front of it
    (a hand, mostly; the median keeps a noisy or quantised pixel from counting)."""
    nose = np.asarray(truth["nose_tip_mm"], float)
    k = depth.intrinsics
    u, v = int(round(k.fx * nose[0] / nose[2] + k.cx)), int(round(k.fy * nose[1] / nose[2] + k.cy))
    h, w = depth.shape
    if not (0 <= u < w and 0 <= v < h):
        return True
    window = depth.depth_mm[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2]
    window = window[window > 0]
    return bool(window.size == 0 or np.median(window) < nose[2] - margin_mm)


def occluder_table(table, yaw_limit=45.0):
    """Scans within yaw_limit by what covers the face: a hand over the nose tip, a hand beside
    it, only a fringe, beard or glasses, nothing."""
    t = table[table.yaw_abs_deg <= yaw_limit]
    hand = t.occluders.str.contains("hand")
    groups = {"a hand, the nose tip hidden": hand & t.nose_hidden,
              "a hand, the nose tip seen": hand & ~t.nose_hidden,
              "fringe, beard or glasses only": ~hand & (t.occluders != ""),
              "nothing over the face": t.occluders == ""}
    rows = []
    for name, m in groups.items():
        ok = t[m & (t.status == "ok")]
        rows.append({f"|yaw| <= {yaw_limit:g} deg": name, "scans": int(m.sum()), "ok": len(ok),
                     "median shape RMSE mm (ok)": round(float(ok.shape_rmse_mm.median()), 2) if len(ok) else ""})
    return pd.DataFrame(rows)


def expression_table(expressive, neutral):
    """expressive and neutral: run_faces tables of the same frames with and without expressions."""
    rows = []
    for label, group in [("all", expressive)] + list(expressive.groupby("expression")):
        twin = neutral.loc[group.index]
        ok, twin_ok = group[group.status == "ok"], twin[twin.status == "ok"]
        rows.append({"expression": label, "scans": len(group), "ok": len(ok),
                     "median shape RMSE mm (ok)": round(float(ok.shape_rmse_mm.median()), 2) if len(ok) else "",
                     "ok with RMSE > 3 mm": int((ok.shape_rmse_mm > 3).sum()),
                     "without the expression: ok": len(twin_ok),
                     "median shape RMSE mm": round(float(twin_ok.shape_rmse_mm.median()), 2) if len(twin_ok) else ""})
    return pd.DataFrame(rows)


def tilt_table(table):
    """By the larger of |pitch| and |roll|."""
    table = table.reindex(columns=table.columns.union(["shape_rmse_mm", "rotation_error_deg"]))
    rows = []
    for low, high in ((0, 10), (10, 20), (20, 30)):
        t = table[(table.tilt_abs_deg > low) & (table.tilt_abs_deg <= high)] if low else table[table.tilt_abs_deg <= high]
        ok = t[t.status == "ok"]
        label = f"({low}, {high}] deg" if low else f"[0, {high}] deg"
        rows.append({"max(|pitch|, |roll|)": label, "scans": len(t), "ok": len(ok),
                     "median shape RMSE mm (ok)": round(float(ok.shape_rmse_mm.median()), 2) if len(ok) else "",
                     "ok with RMSE > 3 mm": int((ok.shape_rmse_mm > 3).sum()),
                     "median rotation error deg (ok)": round(float(ok.rotation_error_deg.median()), 1) if len(ok) else "",
                     "ok rotated > 5 deg off": int((ok.rotation_error_deg > 5).sum())})
    return pd.DataFrame(rows)


def run_non_faces(model, n):
    rows = []
    for kind in ("wall", "ball", "torso", "room"):
        for i in range(n):
            camera = "kinect-v2" if i % 2 else "kinect-v1"
            scan = synthesize_non_face(kind, rng=np.random.default_rng(700 + i),
                                       intrinsics=CAMERAS[camera], camera=camera)
            result = fit(DepthMap(check_depth_map(scan), CAMERAS[camera]), model, FitOptions(components=20))
            rows.append({"kind": kind, "camera": camera, "status": result.status,
                         "reason": result.reasons[0] if result.reasons else ""})
    return pd.DataFrame(rows)


def yaw_table(table):
    ok = table[table.status == "ok"]
    bins = pd.cut(table.yaw_abs_deg, [0, 15, 30, 45, 60], include_lowest=True)
    okbins = pd.cut(ok.yaw_abs_deg, [0, 15, 30, 45, 60], include_lowest=True)
    out = pd.DataFrame({"scans": table.groupby(bins, observed=False).size(),
                        "refused": table[table.status != "ok"].groupby(bins[table.status != "ok"], observed=False).size(),
                        "median shape RMSE mm (ok)": ok.groupby(okbins, observed=False).shape_rmse_mm.median().round(2),
                        "ok with RMSE > 3 mm": ok[ok.shape_rmse_mm > 3].groupby(okbins[ok.shape_rmse_mm > 3], observed=False).size(),
                        "median rotation error deg (ok)": ok.groupby(okbins, observed=False).rotation_error_deg.median().round(1),
                        "ok rotated > 5 deg off": ok[ok.rotation_error_deg > 5].groupby(okbins[ok.rotation_error_deg > 5], observed=False).size(),
                        "median nose tip error mm (ok)": ok.groupby(okbins, observed=False).nose_error_mm.median().round(1)})
    out.index = [f"|yaw| {b}" for b in out.index.astype(str)]
    counts = ["scans", "refused", "ok with RMSE > 3 mm", "ok rotated > 5 deg off"]
    out[counts] = out[counts].fillna(0).astype(int)
    return out.fillna("").reset_index(names="yaw")  # a median of no fits is blank, not 0


def depth_table(table):
    ok = table[table.status == "ok"]
    bins = pd.cut(ok.nose_depth_mm, [400, 750, 1000, 1250, 1600])
    allbins = pd.cut(table.nose_depth_mm, [400, 750, 1000, 1250, 1600])
    out = pd.DataFrame({"scans": table.groupby(allbins, observed=False).size(),
                        "ok": ok.groupby(bins, observed=False).size(),
                        "median shape RMSE mm (ok)": ok.groupby(bins, observed=False).shape_rmse_mm.median().round(2)})
    out.index = [f"nose at {b} mm" for b in out.index.astype(str)]
    return out.fillna(0).reset_index(names="distance")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=100)
    parser.add_argument("--quick", action="store_true", help="10 scans, 2 non-faces per kind")
    args = parser.parse_args()
    n = 10 if args.quick else args.scans
    out = ROOT / "benchmarks" / "out"
    out.mkdir(exist_ok=True)
    default, ict = load_model("procedural"), load_model(ICT)
    sections = []
    tables = {}
    for name, model in (("ICT", ict), ("procedural", default)):
        t = run_faces(name, model, name, model, n, 5000)
        t.to_csv(out / f"hard_sim_{name}.csv", index=False)
        tables[name] = t
        sections.append(f"### {name} faces fitted with {name} (in span: the best case)\n\n"
                        + markdown_table(yaw_table(t)) + "\n\n" + markdown_table(depth_table(t))
                        + "\n\n" + markdown_table(occluder_table(t)))
    span_rows = []
    half = max(n // 2, 5)
    inside = run_faces("ICT, first 10 modes", ict, "ICT, 10 components", ict, half, 8000,
                       components=10, modes=10)
    cases = (("ICT, all 20 modes", ict, "ICT, 10 components", ict, 10, None, inside),
             ("procedural", default, "ICT, 20 components", ict, 20, None, tables["ICT"]))
    for truth_name, truth_model, fit_name, fit_model, components, modes, inspan in cases:
        t = run_faces(truth_name, truth_model, fit_name, fit_model, half, 8000,
                      components=components, modes=modes)
        t.to_csv(out / f"hard_sim_span_{len(span_rows)}.csv", index=False)
        ok, ok_in = t[t.status == "ok"], inspan[inspan.status == "ok"]
        span_rows.append({"faces": truth_name, "fitted with": fit_name, "scans": len(t),
                          "ok": len(ok), "median surface RMS mm": round(float(ok.surface_rms_mm.median()), 2),
                          "in-span": f"{inspan.faces.iloc[0]} ({len(ok_in)} ok)",
                          "in-span median surface RMS mm": round(float(ok_in.surface_rms_mm.median()), 2),
                          "ratio": round(float(ok.surface_rms_mm.median() / ok_in.surface_rms_mm.median()), 2),
                          "best approximation by the fitted modes, median mm": (
                              round(float(ok.span_floor_rms_mm.median()), 2)
                              if "span_floor_rms_mm" in ok else "")})
    # Beyond the main range: the issue asks for faces at 0.4-2 m (yaw to 30 deg here).
    ranges = []
    for low, high in ((400.0, 500.0), (1500.0, 1750.0), (1750.0, 2000.0)):
        t = run_faces("ICT", ict, "ICT", ict, half, 9000, yaw_limit=30.0, nose_depth_mm=(low, high))
        ok = t[t.status == "ok"]
        ranges.append({"nose at": f"{low / 1000:.2f}-{high / 1000:.2f} m", "scans": len(t), "ok": len(ok),
                       "median shape RMSE mm (ok)": round(float(ok.shape_rmse_mm.median()), 2) if len(ok) else "",
                       "ok with RMSE > 3 mm": int((ok.shape_rmse_mm > 3).sum())})
    # Real faces change expression every few frames; the same frames with and without one.
    expressive = run_faces("ICT", ict, "ICT", ict, n, 10000, yaw_limit=45.0, expressions=True)
    neutral = run_faces("ICT", ict, "ICT", ict, n, 10000, yaw_limit=45.0)
    expressive.to_csv(out / "hard_sim_expressions.csv", index=False)
    neutral.to_csv(out / "hard_sim_expressions_neutral.csv", index=False)
    # The range of head pitch and roll is +-30 deg; the frames above draw +-20 and +-15.
    tilted = run_faces("ICT", ict, "ICT", ict, n, 11000, yaw_limit=45.0, pitch_limit=30.0, roll_limit=30.0)
    tilted.to_csv(out / "hard_sim_tilted.csv", index=False)
    nonface = run_non_faces(load_model("default"), 2 if args.quick else 10)
    nonface.to_csv(out / "hard_sim_non_faces.csv", index=False)
    nf = nonface.groupby("kind").agg(frames=("status", "size"),
                                     refused=("status", lambda s: int((s != "ok").sum()))).reset_index()
    ict_ok = tables["ICT"][tables["ICT"].status == "ok"]
    summary = [
        f"- ICT in span, |yaw| <= 45: {int(((ict_ok.yaw_abs_deg <= 45) & (ict_ok.shape_rmse_mm > 3)).sum())} "
        f"successful fits with shape RMSE > 3 mm; median {ict_ok[ict_ok.yaw_abs_deg <= 45].shape_rmse_mm.median():.2f} mm "
        f"(45-60 deg: {ict_ok[ict_ok.yaw_abs_deg > 45].shape_rmse_mm.median():.2f} mm); "
        f"{int((tables['ICT'].status != 'ok').sum())} of {len(tables['ICT'])} refused",
        f"- median fit_s (localisation and fit, 640x480 or 512x424 frames): ICT "
        f"{tables['ICT'].fit_s.median():.2f} s, procedural {tables['procedural'].fit_s.median():.2f} s",
    ]
    text = (f"## Hard simulated frames\n\nMachine: {machine()}. Script: `benchmarks/hard_sim.py` "
            f"({n} frames per model).\n\n"
            "Frames from `synth.random_scene`: torso and neck, a wall or a chair and wall behind (or "
            "nothing), 30-60 % flying pixels along depth edges, and each with probability 0.3 a hair "
            "fringe to the brows, a beard, glasses, a hand over the face; Kinect v1 (640x480) and v2 "
            "(512x424) alternately, the nose at 0.5-1.5 m, yaw +-60, pitch +-20, roll +-15 deg, "
            "20 components, `pointface fit`'s defaults.\n\n" + "\n".join(summary) + "\n\n"
            + "\n\n".join(sections)
            + "\n\n### Faces outside the fitted model's span (surface distance)\n\n"
            + markdown_table(pd.DataFrame(span_rows))
            + "\n\nThe last column is a floor: the true face's inner vertices approximated by least "
            "squares with the fitted modes alone (no noise, the pose known), as RMS distance to that "
            "surface; no fit with those modes can be expected below it."
            + "\n\n### ICT faces nearer and farther than that (yaw to +-30 deg)\n\n"
            + markdown_table(pd.DataFrame(ranges))
            + "\n\n### ICT faces with expressions (yaw to +-45 deg), and the same frames without\n\n"
            "The fitted model has jawOpen and the blinks; the smile (3-9 mm at the mouth corners, "
            "`synth.smile_offsets`) is beyond it, as real smiles are. Shape RMSE of the fitted "
            "identity (the expression fitted and left out). \"Without\": the same draws (face, "
            "pose, scene, noise) with no expression; the torso, beard and hand are placed from the "
            "expressed face, so a wide-open jaw moves them by up to about 18 mm; the medians are "
            "over each run's own ok fits:\n\n"
            + markdown_table(expression_table(expressive, neutral))
            + "\n\n### ICT faces pitched and rolled to +-30 deg (yaw to +-45 deg)\n\n"
            "The issue's range of pitch and roll; the frames above draw pitch to +-20 and roll to "
            "+-15 deg. Rotation error: the angle between the true and the fitted head rotation.\n\n"
            + markdown_table(tilt_table(tilted))
            + "\n\n### Frames without a face (the packaged default model)\n\n" + markdown_table(nf) + "\n")
    print(text)
    write_section("hard-sim", text)


if __name__ == "__main__":
    main()
