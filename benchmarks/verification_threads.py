"""One fit on one thread or on every core: the localiser's hypotheses verified on 1 and on N
Python threads (POINTFACE_THREADS), paired in one process on the same hard 640x480 frames and
real Kinect v2 crops; every FitResult compared to the bit. The table goes to BENCHMARKS.md.

Usage: python benchmarks/verification_threads.py [--frames 30] [--crops 27] [--rounds 2]

Rounds alternate the thread counts (1, N, 1, N, ...) so that the machine's drift falls on both.
"""
from __future__ import annotations

from pointface.threads import single_threaded_defaults

single_threaded_defaults()  # as `pointface fit` runs, before numpy loads

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from common import SHARED, machine, markdown_table, write_section  # noqa: E402
from hard_sim import ICT, frame  # noqa: E402

from pointface.camera import load_intrinsics_json  # noqa: E402
from pointface.dataset import person_frames  # noqa: E402
from pointface.depth import load_depth  # noqa: E402
from pointface.fitting import FitOptions, fit  # noqa: E402
from pointface.models import load_model  # noqa: E402
from pointface.threads import _cores  # noqa: E402

FACES = SHARED / "data" / "kinect2-faces"


def timed(scans, model, threads):
    """(fit_s, localise_s, a fingerprint of every result) of each scan with `threads`."""
    os.environ["POINTFACE_THREADS"] = str(threads)
    rows = []
    for depth in scans:
        start = time.perf_counter()
        result = fit(depth, model, FitOptions(components=20))
        seconds = time.perf_counter() - start
        rows.append((seconds, result.timings["localise_s"], result.status,
                     json.dumps(result.to_dict()["pose"], sort_keys=True), result.shape_coefficients))
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30, help="hard simulated 640x480 frames")
    parser.add_argument("--crops", type=int, default=27, help="real kinect2-faces crops")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    ict, default = load_model(ICT), load_model("default")
    # Even seeds: Kinect v1 (640x480) frames of benchmarks/hard_sim.py.
    hard = [frame(ict, 5000 + 2 * i)[0] for i in range(args.frames)]
    crops = []
    for _, path in person_frames(FACES)[::max(1, 324 // args.crops)][:args.crops]:
        crops.append(load_depth(path, load_intrinsics_json(path.with_name(path.stem + ".intrinsics.json"))))
    many = _cores()
    table = []
    for name, scans, model in (("hard 640x480 frames (ICT)", hard, ict),
                               ("real Kinect v2 crops (default)", crops, default)):
        runs = {1: [], many: []}
        timed(scans[:2], model, 1)  # warm-up: imports, caches
        for _ in range(args.rounds):
            for threads in (1, many):
                runs[threads].append(timed(scans, model, threads))
        reference = [r[2:] for r in runs[1][0]]
        same = all([r[2:] for r in run] == reference for rs in runs.values() for run in rs)
        for threads, rs in runs.items():
            fit_s = np.array([[r[0] for r in run] for run in rs])
            localise_s = np.array([[r[1] for r in run] for run in rs])
            ok = np.array([r[2] == "ok" for r in rs[0]])
            table.append({"scans": f"{name}, {len(scans)}", "threads": threads,
                          "median localise_s": round(float(np.median(localise_s)), 3),
                          "median fit_s": round(float(np.median(fit_s)), 3),
                          "median fit_s of ok fits": round(float(np.median(fit_s[:, ok])), 3) if ok.any() else "",
                          "mean fit_s": round(float(fit_s.mean()), 3),
                          "results equal to the bit": "yes" if same else "NO"})
            print(table[-1], flush=True)
    text = (f"## One fit on one thread or on every core\n\nMachine: {machine()}. Script: "
            "`benchmarks/verification_threads.py`: the localiser's hypotheses verified on one "
            f"Python thread and on {many} (`POINTFACE_THREADS`), {args.rounds} rounds alternating in "
            "one process on the same scans; each ICP on one Open3D thread either way, every "
            "FitResult's status, pose and coefficients compared.\n\n"
            + markdown_table(pd.DataFrame(table)) + "\n")
    write_section("verification-threads", text)
    print(text)


if __name__ == "__main__":
    main()
