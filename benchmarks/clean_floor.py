"""delta_r without the sensor: fits of noise-free renders (no noise, quantisation or holes), the
setting in which the thesis reported 0.1-0.9 %. Writes a section of BENCHMARKS.md.

Usage: python benchmarks/clean_floor.py [--scans 5]
"""
from __future__ import annotations

import argparse

import numpy as np

from common import SHARED, machine, write_section

from pointface.camera import KINECT_V1
from pointface.depth import DepthMap, check_depth_map, preprocess
from pointface.fitting import FitOptions, fit
from pointface.models import load_model
from pointface.synth import SensorModel, synthesize


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=5)
    args = parser.parse_args()
    models = [("default", load_model("procedural"))]
    if (SHARED / "models/ict-facekit/FaceXModel").exists():
        models.append(("ICT", load_model(SHARED / "models/ict-facekit/FaceXModel")))
    lines = ["## delta_r on noise-free renders", "", f"Machine: {machine()}. Script: "
             "`benchmarks/clean_floor.py`. Same faces and poses as a Kinect scan, but no noise, "
             "no quantisation, no holes (depth rounded to whole mm by the 16-bit PNG).", "",
             "| model | method | components | median delta_r % | median fit s |", "|---|---|---|---|---|"]
    for name, model in models:
        faces = []
        for i in range(args.scans):
            scan, _ = synthesize(model, rng=np.random.default_rng(500 + i),
                                 sensor=SensorModel(noise=False, quantise=False, holes=False))
            faces.append(preprocess(DepthMap(check_depth_map(scan), KINECT_V1)))
        for method, k in (("gauss-newton", 20), ("crs2", 10)):
            results = [fit(f, model, FitOptions(method=method, components=k, seed=i)) for i, f in enumerate(faces)]
            dr = np.median([r.metrics["relative_error_percent"] for r in results])
            t = np.median([r.timings["fit_s"] for r in results])
            lines.append(f"| {name} | {method} | {k} | {dr:.2f} | {t:.2f} |")
            print(lines[-1], flush=True)
    write_section("clean-floor", "\n".join(lines))


if __name__ == "__main__":
    main()
