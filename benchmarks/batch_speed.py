"""Batch fitting speed: one process, local worker processes, and Dask with 1 and 2 workers, on
full 640x480 frames and on real Kinect v2 crops; the tables go to BENCHMARKS.md.

Usage: python benchmarks/batch_speed.py [--frames 48] [--full-frames 1000]

Every run fits the same frames into a table with `pointface.batch.fit_to_table` (what
`pointface fit ... --table` does), wall clock from the call to the written table, Dask's cluster
start included; rows are compared with the one-process run. The full frames are hard simulated
Kinect v1 scenes (`synth.random_scene`: torso, backdrop, flying pixels, occluders) written as
PNGs with sidecars: no 1,000 real 640x480 frames are available here. One OpenMP thread per
process, as the CLI runs (pointface/threads.py).
"""
from __future__ import annotations

from pointface.threads import single_threaded_defaults

single_threaded_defaults()  # as `pointface fit` does, before numpy loads

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from common import SHARED, machine, markdown_table, write_section  # noqa: E402

from pointface.batch import fit_to_table  # noqa: E402
from pointface.dataset import person_frames  # noqa: E402

FACES = SHARED / "data" / "kinect2-faces"
RUNS = [("one process", {}, 1), ("--workers 2", {"workers": 2}, 2),
        ("--scheduler local:1 (Dask)", {"scheduler": "local:1"}, 1),
        ("--scheduler local:2 (Dask)", {"scheduler": "local:2"}, 2)]


def full_frames(folder: Path, n: int) -> list:
    """n hard simulated 640x480 Kinect v1 frames of random default-model faces, PNG + sidecar."""
    from PIL import Image

    from pointface.camera import KINECT_V1
    from pointface.models import load_model
    from pointface.synth import random_pose, random_scene, synthesize

    model = load_model("default")
    paths = []
    for seed in range(n):
        rng = np.random.default_rng(50_000 + seed)
        alpha = np.clip(rng.standard_normal(model.n_components), -3, 3)
        pose = random_pose(model, model.instance(alpha), KINECT_V1, rng, nose_depth_mm=(600.0, 1200.0),
                           yaw_deg=(-30.0, 30.0), pitch_deg=(-15.0, 15.0), roll_deg=(-10.0, 10.0))
        scan, _ = synthesize(model, rng=rng, coefficients=alpha, pose=pose, intrinsics=KINECT_V1,
                             scene=random_scene(rng, "kinect-v1"))
        path = folder / f"frame{seed:04d}.png"
        Image.fromarray(scan).save(path)
        path.with_name(path.stem + ".intrinsics.json").write_text(json.dumps(KINECT_V1.to_dict()))
        paths.append(path)
    return paths


def timed_runs(paths, runs):
    """One row per run: seconds, throughput, whether the rows equal the one-process run's."""
    rows, reference = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for label, kwargs, workers in runs:
            start = time.perf_counter()
            table = fit_to_table(paths, Path(tmp) / f"{len(rows)}.csv", **kwargs)
            seconds = time.perf_counter() - start
            numbers = [c for c in table.select_dtypes("number").columns if not c.endswith("_s")]
            if reference is None:
                reference = table
            # Rows equal to the bit: every ICP runs on one thread (pointface/threads.py).
            diff = np.abs(reference[numbers].to_numpy(float) - table[numbers].to_numpy(float))
            same = bool((np.nan_to_num(diff) == 0).all() and (reference.status == table.status).all())
            rows.append({"run": label, "frames": len(paths), "seconds": round(seconds, 1),
                         "frames per second": round(len(paths) / seconds, 2),
                         "rows equal to one process": "yes" if same else "NO",
                         "largest difference": f"{np.nanmax(diff, initial=0.0):.1e}", "workers": workers})
            if not same:
                apart = table.scan[(np.nan_to_num(diff) > 0).any(axis=1) | (reference.status != table.status)]
                print("rows apart:", list(apart), flush=True)
            print(rows[-1], flush=True)
    frame = pd.DataFrame(rows)
    frame["speed-up"] = (frame.seconds[0] / frame.seconds).round(2)
    # The target: >= 90 % of the one-process throughput times the number of workers.
    frame["of one process x workers"] = [f"{100 * s / w:.0f} %" for s, w in zip(frame["speed-up"], frame.workers)]
    return frame.drop(columns="workers")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=48, help="real kinect2-faces crops")
    parser.add_argument("--full-frames", type=int, default=1000,
                        help="simulated 640x480 frames (0: none)")
    args = parser.parse_args()
    text = (f"## Batch fitting: processes and Dask\n\nMachine: {machine()}. Script: "
            "`benchmarks/batch_speed.py`: each run fits the same frames into a table (`pointface fit "
            "... --table`), wall clock from the call to the written table, Dask's cluster start "
            "included; one OpenMP and BLAS thread per process and ICPs on one thread, as the CLI runs "
            "(pointface/threads.py); one process verifies its hypotheses on every core, each worker "
            "on one, so the speed-up of workers over one process is less than their throughput "
            "over one worker.\n\n")
    if args.full_frames:
        with tempfile.TemporaryDirectory() as tmp:
            frames = full_frames(Path(tmp), args.full_frames)
            full = timed_runs(frames, [RUNS[0], RUNS[1], RUNS[3]])
        text += (f"{args.full_frames} simulated 640x480 Kinect v1 frames (hard scenes: torso, "
                 "backdrop, flying pixels, occluders; no 1,000 real full frames are here):\n\n"
                 + markdown_table(full) + "\n\n")
    paths = [p for _, p in person_frames(FACES)][::max(1, 324 // args.frames)][:args.frames]
    crops = timed_runs(paths, RUNS)
    text += (f"{len(paths)} real Kinect v2 crops of `kinect2-faces` (startup weighs more on so few):"
             "\n\n" + markdown_table(crops) + "\n\n"
             "How it scales: a task carries one scan's path and the fitting settings (a few hundred "
             "bytes) and returns one FitResult (a few kB); each worker process loads the model "
             "once (`pipeline._cached_model`, about 0.1 s for the default, seconds for BFM) and "
             "keeps it for every later task, so nothing heavy crosses the network per task. A fit "
             "is 0.3-0.7 s of one core with no shared state, so throughput grows with the number "
             "of worker cores until the scheduler's per-task overhead (milliseconds) or the shared "
             "file system's reads (80-600 kB per frame) dominate. Every process runs one OpenMP "
             "and BLAS thread: with the libraries' default threads a single process used 1.8 cores "
             "and was slower than with one, and two workers fought over the two cores (session 4: "
             "1.15-1.39x). Open3D's ICPs run on one thread as well: its TBB threads made one "
             "process 12 % faster (it is 14 % slower without them) but every run's rows different "
             "by rounding (pointface/threads.py); since session 11 the localiser uses the cores "
             "across a frame's quick alignments instead, in one process (each ICP on one thread). "
             "Dask's nannies start workers with "
             "MALLOC_TRIM_THRESHOLD_=65536, which made "
             "every fit 18 % slower (glibc then maps and unmaps each array over 128 kB); "
             "`--scheduler local:N` starts them without it, and a cluster's workers should be "
             "started without it too (README). Rows are written by the submitting process through the journal as "
             "results arrive, so a lost worker costs only its running task and `--resume` refits "
             "only what has no row.\n")
    write_section("batch", text)
    print(text)


if __name__ == "__main__":
    main()
