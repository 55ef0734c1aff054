"""Speed against an earlier revision: this checkout's fits timed frame by frame beside those of
another git revision, in one process, on the same hard 640x480 frames and real Kinect v2 crops;
every FitResult compared (all but its timings, in the keys both versions write). The table goes
to BENCHMARKS.md.

Usage: python benchmarks/speed_against.py REVISION [--frames 30] [--crops 27] [--rounds 2]

Why paired: on this 2-core virtual machine the same code's median fit_s drifts by 10-30 % from
one run to the next (session 12: 0.47 and 0.55 s on the same 30 hard frames minutes apart),
more than most speed changes. Here the two versions alternate fit by fit (the order flipped every
frame and round), so the drift falls on both; the ratio of each frame's times is the measure.
The revision's `pointface/` is extracted with `git archive` and imported as `pointface_base`
(the package imports itself relatively only).
"""
from __future__ import annotations

from pointface.threads import single_threaded_defaults

single_threaded_defaults()  # as `pointface fit` runs, before numpy loads

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from common import ROOT, SHARED, extract_package, machine, markdown_table, write_section  # noqa: E402
from hard_sim import ICT, frame  # noqa: E402

from pointface.camera import load_intrinsics_json, sidecar_path  # noqa: E402
from pointface.dataset import person_frames  # noqa: E402
from pointface.depth import load_depth  # noqa: E402

BASE_PACKAGE = "pointface_base"


def import_revision(revision: str, into: Path):
    """The revision's pointface package, imported as BASE_PACKAGE from a copy under `into`."""
    extract_package(revision, into)
    (into / "pointface").rename(into / BASE_PACKAGE)
    sys.path.insert(0, str(into))
    return importlib.import_module(BASE_PACKAGE)


def fitter(package: str):
    """(fit, FitOptions, ICT model, default model) of one version."""
    fitting = importlib.import_module(f"{package}.fitting")
    models = importlib.import_module(f"{package}.models")
    return fitting.fit, fitting.FitOptions, models.load_model(ICT), models.load_model("default")


def timed(version, depth, which):
    """(seconds, the result without its timings, status) of one fit."""
    fit, options, ict, default = version
    start = time.perf_counter()
    result = fit(depth, ict if which == "hard" else default, options(components=20))
    seconds = time.perf_counter() - start
    record = result.to_dict()
    record.pop("timings", None)
    return seconds, record, result.status


def same_result(a: dict, b: dict) -> bool:
    """Two results' records equal in every key both have (a key one version added, such as
    `enrollable`, is not a difference in the fit)."""
    keys = sorted(a.keys() & b.keys())
    return (json.dumps({k: a[k] for k in keys}, sort_keys=True, default=str)
            == json.dumps({k: b[k] for k in keys}, sort_keys=True, default=str))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("revision", help="the git revision to compare with (e.g. a commit)")
    parser.add_argument("--frames", type=int, default=30, help="hard simulated 640x480 frames")
    parser.add_argument("--crops", type=int, default=27, help="real kinect2-faces crops")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    revision = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", args.revision],
                              check=True, capture_output=True, text=True).stdout.strip()
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                          check=True, capture_output=True, text=True).stdout.strip()
    if subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "pointface"],
                      check=True, capture_output=True, text=True).stdout.strip():
        head += " with uncommitted changes"
    with tempfile.TemporaryDirectory() as tmp:
        import_revision(revision, Path(tmp))
        versions = {revision: fitter(BASE_PACKAGE), "this checkout": fitter("pointface")}
        ict = versions["this checkout"][2]
        # Even seeds: Kinect v1 (640x480) frames of benchmarks/hard_sim.py.
        hard = [frame(ict, 5000 + 2 * i)[0] for i in range(args.frames)]
        crops = [load_depth(path, load_intrinsics_json(sidecar_path(path)))
                 for _, path in person_frames(SHARED / "data" / "kinect2-faces")[::12][:args.crops]]
        for version in versions.values():  # warm-up: imports, caches
            timed(version, hard[0], "hard")
        table = []
        for name, scans, which in (("hard 640x480 frames (ICT)", hard, "hard"),
                                   ("real Kinect v2 crops (default)", crops, "crop")):
            seconds = {v: [] for v in versions}
            same, ok = 0, []
            for round_ in range(args.rounds):
                for i, depth in enumerate(scans):
                    order = list(versions)[::1 if (i + round_) % 2 == 0 else -1]
                    runs = {v: timed(versions[v], depth, which) for v in order}
                    same += same_result(runs[revision][1], runs["this checkout"][1])
                    for v in versions:
                        seconds[v].append(runs[v][0])
                    ok.append(runs["this checkout"][2] == "ok")
            ok = np.array(ok)
            ratio = np.array(seconds["this checkout"]) / np.array(seconds[revision])
            for v in versions:
                s = np.array(seconds[v])
                table.append({"scans": f"{name}, {len(scans)} x {args.rounds}",
                              "code": v if v != "this checkout" else f"{head} (this checkout)",
                              "median fit_s": round(float(np.median(s)), 3),
                              "median fit_s of ok fits": round(float(np.median(s[ok])), 3) if ok.any() else "",
                              "median time ratio to the revision": 1.0 if v == revision
                              else round(float(np.median(ratio)), 3),
                              "results equal": f"{same} of {len(ok)}"})
                print(table[-1], flush=True)
    text = (f"## Speed against an earlier revision\n\nMachine: {machine()}. Script: "
            f"`benchmarks/speed_against.py {revision}`: this checkout and revision {revision} fit the "
            f"same scans in one process, alternating fit by fit ({args.rounds} rounds, the order "
            "flipped every frame), so that the machine's drift falls on both; every FitResult but "
            "its timings compared. The ratio is the median over the scans of this checkout's time "
            "over the revision's.\n\n" + markdown_table(pd.DataFrame(table)) + "\n")
    write_section("speed-against", text)
    print(text)


if __name__ == "__main__":
    main()
