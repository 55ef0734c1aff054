"""Fit synthetic Kinect v1 scans with every method; write the table and plot to BENCHMARKS.md.

Usage: python benchmarks/fit_methods.py [--scans 10] [--quick]

Scans: faces drawn from the model (every component ~ N(0, 1)) in random poses with the nose at
0.715-0.74 m, Kinect v1 noise, quantisation and holes; every second scan has 10 mm of hair.
Metrics: median delta_r (% of the 100 mm band), median inner-face shape RMSE against the truth
after rigid alignment (mm), median fit seconds (`timings.fit_s`).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np
import pandas as pd

from common import ROOT, SHARED, machine, write_section

from pointface.camera import KINECT_V1
from pointface.depth import DepthMap, check_depth_map, preprocess
from pointface.evaluation import shape_rmse
from pointface.fitting import FitOptions, fit
from pointface.models import load_model
from pointface.synth import synthesize

RUNS = [("gauss-newton", 20), ("gauss-newton", 10), ("crs2", 10), ("isres", 10), ("mlsl", 10),
        ("anneal", 10)]
HAIR_MM = 10.0


def scans(model, n):
    out = []
    for i in range(n):
        scan, truth = synthesize(model, rng=np.random.default_rng(1000 + i),
                                 hair_mm=HAIR_MM if i % 2 else 0.0)
        out.append((preprocess(DepthMap(check_depth_map(scan), KINECT_V1)), truth, i % 2 == 1))
    return out


def run(model_name, model, n, runs):
    rows = []
    data = scans(model, n)
    for method, components in runs:
        for i, (face, truth, hair) in enumerate(data):
            r = fit(face, model, FitOptions(method=method, components=components, seed=i))
            rows.append({"model": model_name, "method": method, "components": components,
                         "scan": i, "hair": hair,
                         "delta_r_percent": r.metrics["relative_error_percent"],
                         "mean_face_delta_r_percent": r.initial_metrics["relative_error_percent"],
                         "shape_rmse_mm": shape_rmse(model, r.shape_coefficients, truth["shape_coefficients"]),
                         "mean_face_rmse_mm": shape_rmse(model, np.zeros(1), truth["shape_coefficients"]),
                         "fit_s": r.timings["fit_s"]})
            print(f"{model_name:8s} {method:12s} k={components:2d} scan {i}: "
                  f"dr {rows[-1]['delta_r_percent']:.2f} %  rmse {rows[-1]['shape_rmse_mm']:.2f} mm  "
                  f"{rows[-1]['fit_s']:.2f} s", flush=True)
    return pd.DataFrame(rows)


def command_seconds(repeats=3):
    """Wall time of `pointface fit scan.png` start to finish, as a user runs it."""
    import tempfile
    from pathlib import Path

    exe = Path(sys.executable).with_name("pointface")
    with tempfile.TemporaryDirectory() as tmp:
        scan = Path(tmp) / "scan.png"
        subprocess.run([str(exe), "synth", str(scan), "--seed", "3"], check=True, capture_output=True)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            subprocess.run([str(exe), "fit", str(scan), "--quiet"], check=True, capture_output=True)
            times.append(time.perf_counter() - start)
    return float(np.median(times))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=10)
    parser.add_argument("--quick", action="store_true", help="gauss-newton only")
    parser.add_argument("--plot-only", action="store_true",
                        help="redraw the plot from benchmarks/out/fit_methods.csv, fit nothing")
    args = parser.parse_args()
    if args.plot_only:
        _plot(_summary(pd.read_csv(ROOT / "benchmarks" / "out" / "fit_methods.csv")))
        return
    runs = RUNS[:2] if args.quick else RUNS
    frames = [run("default", load_model("procedural"), args.scans, runs)]
    ict = SHARED / "models" / "ict-facekit" / "FaceXModel"
    if ict.exists():
        frames.append(run("ICT", load_model(ict), args.scans, runs))
    df = pd.concat(frames)
    (ROOT / "benchmarks" / "out").mkdir(exist_ok=True)
    df.to_csv(ROOT / "benchmarks" / "out" / "fit_methods.csv", index=False)
    table = _summary(df)
    cmd_s = command_seconds()
    _plot(table)
    lines = [f"## Fitting methods ({args.scans} synthetic Kinect v1 scans per model)", "",
             f"Machine: {machine()}. Script: `benchmarks/fit_methods.py`.", "",
             f"Scans at 0.715-0.74 m with Kinect v1 noise, 1/8-px disparity quantisation and holes; "
             f"every second scan has {HAIR_MM:g} mm of hair. Search methods: 4 phases x 250 "
             "evaluations (the thesis's budget) incl. COBYLA polish. Shape RMSE: inner face, "
             "after rigid alignment, against the true face.", "",
             "| model | method | components | median delta_r % | mean face delta_r % | median shape RMSE mm (no hair / hair) | mean face RMSE mm | median fit s |",
             "|---|---|---|---|---|---|---|---|"]
    for r in table.itertuples():
        lines.append(f"| {r.model} | {r.method} | {r.components} | {r.delta_r:.2f} | {r.mean_face_delta_r:.2f} | "
                     f"{r.shape_rmse:.2f} ({r.rmse_no_hair:.2f} / {r.rmse_hair:.2f}) | {r.mean_face_rmse:.2f} | {r.fit_s:.2f} |")
    lines += ["", "Gauss-Newton (20 components) against the search methods, same scans:", ""]
    lines += _comparison(table)
    lines += ["", f"`pointface fit scan.png` start to finish (default model, gauss-newton): "
              f"median {cmd_s:.2f} s over 3 runs.", "",
              "![shape RMSE against fit time](benchmarks/rmse_vs_time.png)"]
    write_section("fit-methods", "\n".join(lines))
    print("\n".join(lines))


def _summary(df):
    """Medians per model, method and components, with the RMSE split by hair."""
    table = (df.groupby(["model", "method", "components"], sort=False)
             .agg(delta_r=("delta_r_percent", "median"), mean_face_delta_r=("mean_face_delta_r_percent", "median"),
                  shape_rmse=("shape_rmse_mm", "median"), mean_face_rmse=("mean_face_rmse_mm", "median"),
                  fit_s=("fit_s", "median")).reset_index())
    hair = (df.groupby(["model", "method", "components", "hair"], sort=False)["shape_rmse_mm"].median()
            .unstack("hair").reset_index().rename(columns={False: "rmse_no_hair", True: "rmse_hair"}))
    return table.merge(hair, on=["model", "method", "components"])


def _comparison(table):
    """Per model: the hair penalty of Gauss-Newton and its speed-up over the search with the
    lowest RMSE and over the fastest search."""
    out = []
    for model, part in table.groupby("model", sort=False):
        gn = part[(part.method == "gauss-newton") & (part.components == 20)].iloc[0]
        searches = part[part.method != "gauss-newton"]
        if searches.empty:
            continue
        best = searches.loc[searches.shape_rmse.idxmin()]
        fastest = searches.loc[searches.fit_s.idxmin()]
        penalty = 100.0 * (gn.rmse_hair / gn.rmse_no_hair - 1.0)
        out.append(f"- {model}: hair scans {penalty:+.0f} % RMSE against the others; "
                   f"{best.fit_s / gn.fit_s:.0f}x faster than the most accurate search "
                   f"({best.method}, {best.shape_rmse:.2f} mm against {gn.shape_rmse:.2f} mm), "
                   f"{fastest.fit_s / gn.fit_s:.0f}x faster than the fastest ({fastest.method}).")
    return out


def _plot(table):
    """Median RMSE against median fit time: colour = method and components, marker = model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    runs = list(dict.fromkeys(zip(table.method, table.components)))
    colours = dict(zip(runs, plt.cm.tab10.colors))
    for model, marker in (("default", "o"), ("ICT", "s")):
        for r in table[table.model == model].itertuples():
            ax.scatter(r.fit_s, r.shape_rmse, marker=marker, s=50,
                       color=colours[(r.method, r.components)], edgecolor="black", linewidth=0.5)
    handles = [plt.Line2D([], [], linestyle="", marker="o", color=c, label=f"{m} k={k}")
               for (m, k), c in colours.items()]
    handles += [plt.Line2D([], [], linestyle="", marker=mk, color="white", markeredgecolor="black",
                           label=f"{name} model") for name, mk in (("default", "o"), ("ICT", "s"))]
    ax.legend(handles=handles, fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.set_xscale("log")
    ax.set_xlabel("median fit time (s, log)")
    ax.set_ylabel("median inner-face shape RMSE (mm)")
    ax.set_title("Accuracy against time, per method")
    ax.grid(alpha=0.3)
    fig.savefig(ROOT / "benchmarks" / "rmse_vs_time.png", dpi=110, bbox_inches="tight")


if __name__ == "__main__":
    main()
