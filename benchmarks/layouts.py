"""The same faces in every model layout: the default model written by `models.export` in each
layout pointface reads, loaded back (with the corrections each needs), and the same synthetic
scans fitted with each; the fitted shapes are compared with the pointface .npz copy's. The table
goes to BENCHMARKS.md.

Usage: python benchmarks/layouts.py [--scans 6]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from common import default_model_scans, machine, markdown_table, write_section

from pointface.camera import KINECT_V1
from pointface.depth import DepthMap, check_depth_map
from pointface.fitting import FitOptions, fit
from pointface.models import load_model
from pointface.models.export import LAYOUTS, write_layout

SUFFIX = {"bfm2009": ".mat", "face3d": ".mat", "deep3d": ".mat", "statismo": ".h5", "flame": ".pkl",
          "npz": ".npz"}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=6)
    args = parser.parse_args()
    source, scans = default_model_scans(args.scans, seed=3)
    scans = [depth for depth, _ in scans]
    options = FitOptions(components=20, expression=False)  # not every layout has expression
    fitted, rows = {}, []
    inner = np.flatnonzero(source.regions["inner_face"])  # the face, not the extrapolated head
    with tempfile.TemporaryDirectory() as tmp:
        for layout in ("npz",) + tuple(l for l in LAYOUTS if l != "npz"):
            path = write_layout(source, Path(tmp) / f"model-{layout}{SUFFIX[layout]}", layout)
            start = time.perf_counter()
            model = load_model(path)
            load_s = time.perf_counter() - start
            shapes, times, ok = [], [], 0
            for scan in scans:
                result = fit(DepthMap(check_depth_map(scan), KINECT_V1), model, options)
                times.append(result.timings["fit_s"])
                ok += result.ok
                shapes.append(model.instance(result.shape_coefficients, vertices=inner) if result.ok else None)
            fitted[layout] = shapes
            diffs = [float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))
                     for a, b in zip(shapes, fitted["npz"]) if a is not None and b is not None]
            rows.append({"layout": layout, "file": path.name, "load s": round(load_s, 2),
                         "corrections on loading": "; ".join(n.split(":")[0] for n in model.notes) or "none",
                         "fits ok": f"{ok} of {len(scans)}",
                         "inner face vs .npz copy's fit, RMS mm: median (max)":
                             f"{np.median(diffs):.4f} ({max(diffs):.4f})" if diffs else "-",
                         "median fit s": round(float(np.median(times)), 2)})
            print(rows[-1], flush=True)
    text = (f"## The same faces in every model layout\n\nMachine: {machine()}. Script: "
            f"`benchmarks/layouts.py`: the packaged default model written by `pointface.models.export` "
            f"in each layout as that layout's tools write it (BFM 2009 in micrometres with BFM's "
            f"winding, face3d's `model` struct, Deep3DFaceRecon's bases x sigma in its own unit, "
            f"statismo HDF5, FLAME in metres with 300 + 100 directions, pointface .npz), loaded back "
            f"and fitted to the same {len(scans)} synthetic Kinect v1 scans (gauss-newton, 20 "
            "components, no expression). The difference is the RMS distance over the inner face between "
            "the fitted shape and the .npz copy's fitted shape, vertex by vertex (median and max over "
            "the scans). Layouts that cannot carry landmarks (BFM 2009 at another vertex count than "
            "53,490, FLAME) get them carried over by ICP from the packaged face; here the faces "
            "are that face's own, so the carry-over is exact (on another face model it lands "
            "within 3-10 mm: tests/test_models.py, the procedural model). statismo carries them "
            "as named 3-D points. The 0.1 mm on one scan of the BFM-unit layouts: the mean stored "
            "in micrometres as float32 differs by about a nanometre, which flips one discrete "
            "choice (a correspondence or visibility test) in that fit.\n\n"
            + markdown_table(pd.DataFrame(rows)) + "\n")
    write_section("layouts", text)
    print(text)


if __name__ == "__main__":
    main()
