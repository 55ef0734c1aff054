"""What session 4's fitting defaults cost and gain on clean simulated scans: the prior weight (1 or
3) and the last Gauss-Newton level on the face above the mouth (on or off), on plain synthetic
Kinect v1 scans of the default model (half with 10 mm of hair); the table goes to BENCHMARKS.md.
The real-data side of the same choice is in docs/architecture.md and the "Recognition" and "Real
Kinect frames" sections.

Usage: python benchmarks/fit_variants.py [--scans 20]
"""
from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from common import default_model_scans, machine, markdown_table, write_section

import pointface.fitting.gauss_newton as gn
from pointface.camera import KINECT_V1
from pointface.depth import DepthMap, check_depth_map
from pointface.evaluation import shape_rmse
from pointface.fitting import FitOptions, fit


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=20)
    args = parser.parse_args()
    model, scans = default_model_scans(args.scans, seed=5, hair_mm=10.0)
    full = gn.GaussNewtonSchedule().levels
    variants = [("prior 3 + level above the mouth (the default)", 3.0, full),
                ("prior 3, no level above the mouth", 3.0, full[:2]),
                ("prior 1 + level above the mouth", 1.0, full),
                ("prior 1, no level above the mouth (session 3)", 1.0, full[:2])]
    rows = []
    for name, prior, levels in variants:
        schedule = gn.GaussNewtonSchedule(levels=levels)
        errors, delta_r, seconds = [], [], []
        for depth, truth in scans:
            frame = DepthMap(check_depth_map(depth), KINECT_V1)
            gn.gauss_newton_fit.__defaults__ = (schedule,) + gn.gauss_newton_fit.__defaults__[1:]
            result = fit(frame, model, FitOptions(components=20, prior_weight=prior))
            if result.ok:
                errors.append(shape_rmse(model, result.shape_coefficients, truth["shape_coefficients"]))
                delta_r.append(result.metrics["relative_error_percent"])
                seconds.append(result.timings["fit_s"])
        rows.append({"fitting": name, "ok": f"{len(errors)} of {len(scans)}",
                     "median inner-face shape RMSE mm": round(float(np.median(errors)), 2),
                     "median delta_r %": round(float(np.median(delta_r)), 2),
                     "median fit s": round(float(np.median(seconds)), 2)})
        print(rows[-1], flush=True)
    text = (f"## Session 4's fitting defaults on clean simulated scans\n\nMachine: {machine()}. "
            f"Script: `benchmarks/fit_variants.py`: {len(scans)} plain synthetic Kinect v1 scans of "
            "the default model (head alone, 0.7 m, yaw to +-20 deg; every second one with 10 mm of "
            "hair), gauss-newton with 20 components.\n\n" + markdown_table(pd.DataFrame(rows))
            + "\n\nThe level above the mouth costs the clean best case shape accuracy on the lower "
            "face (it is no longer fitted last), and it was kept because real frames decide: on "
            "the 324 real Kinect v2 frames it took rank-1 recognition from 74 to 82 % and the "
            "fits reported ok but more than 20 mm off from 3 to 0, and on the hard simulation "
            "(beards, hands, fringes) the median shape error went from 0.92 to 0.87 mm with no "
            "ok fit above 3 mm (docs/architecture.md).\n")
    write_section("fit-variants", text)
    print(text)


if __name__ == "__main__":
    main()
