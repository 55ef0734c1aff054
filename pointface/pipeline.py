"""From a scan file to a FitResult: load, pre-process, fit. The one place that joins the layers."""
from __future__ import annotations

import os
import time
from dataclasses import replace
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

from .camera import Intrinsics
from .depth import DepthMap, Preprocessing, band_range_mm, load_depth, preprocess
from .errors import InputError
from .fitting import FitOptions, FitResult, fit_scan
from .models import MorphableModel


def load_landmarks(path) -> dict:
    """Reference points {name: (u, v)} from a JSON file, in the scan's pixel coordinates."""
    import math

    from .safeio import read_json

    path = Path(path)
    data = read_json(path, "landmark file")
    if isinstance(data, dict) and "landmarks_px" in data:  # a synth truth file works as is
        data = data["landmarks_px"]
    try:
        points = {str(k): (float(v[0]), float(v[1])) for k, v in data.items()}
    except (AttributeError, TypeError, IndexError, KeyError, ValueError):
        raise InputError(f"{path}: expected {{\"nose_tip\": [u, v], ...}} pixel positions") from None
    bad = [k for k, (u, v) in points.items() if not (math.isfinite(u) and math.isfinite(v))]
    if bad:
        raise InputError(f"{path}: landmark {bad[0]!r} has a position that is not a finite number")
    return points


def fit_file(path, model="default", options: FitOptions | None = None, *,
             intrinsics: Intrinsics | str | None = None, preprocessing: Preprocessing = Preprocessing(),
             intrinsics_source: str = "", progress=None, **option_values) -> tuple[FitResult, DepthMap | None]:
    """Load a depth file (image, array or point cloud), prepare it as `preprocessing` says, find
    the face and fit `model` (a MorphableModel, or anything `load_model` takes), with the CLI's
    defaults: `fit_file("scan.png")`, `fit_file("scan.png", method="crs2", components=10)`.

    options / option_values : a FitOptions, or its fields as keywords
    intrinsics : an Intrinsics, a spec ("kinect-v2", "FX,FY,CX,CY", a JSON file), or None: the
        scan's sidecar, an organised cloud's own camera, else Kinect v1 (as the CLI)
    Returns the FitResult (check `.ok`; timings: fit_s the localisation and fit, total_s with
    loading) and the face region it was fitted to (None when no face was found).
    """
    start = time.perf_counter()
    if not isinstance(model, MorphableModel):
        from .models import load_model

        model = load_model(model)
    options = replace(options or FitOptions(), **option_values)
    if not isinstance(intrinsics, Intrinsics):
        from .camera import resolve_intrinsics

        intrinsics, source = resolve_intrinsics(intrinsics, Path(path))
        intrinsics_source = intrinsics_source or source
    depth = load_depth(path, intrinsics, depth_scale=preprocessing.depth_scale)
    frame = preprocess(depth, preprocessing)
    result, face = fit_scan(frame, model, options, range_mm=band_range_mm(preprocessing),
                            progress=progress)
    timings = {**result.timings, "total_s": time.perf_counter() - start}
    camera = {**result.camera, "source": intrinsics_source} if intrinsics_source else result.camera
    band = [preprocessing.near_mm, preprocessing.far_mm]
    return replace(result, timings=timings, scan=str(path), camera=camera,
                   localisation={**result.localisation, "band_mm": band}), face


def fit_many(paths, model_path, options: FitOptions, *, intrinsics_spec, preprocessing,
             workers: int = 1, scheduler: str | None = None, on_done=None):
    """Fit several scan files, in `workers` processes when > 1, or on a Dask cluster
    (`scheduler`: "tcp://host:8786" or "local:N"; see `dask_client`). Returns a list of
    (path, FitResult or None, error message or None) in the order of `paths`; a FitResult may
    still say that no face was found (`result.ok`); a scan that cannot be read comes back with
    its error message. The model is checked here first (`checked_model`): ModelError, before
    any scan is fitted, when it does not load or no face can be fitted with it. `on_done` gets
    each item as it finishes.

    Each job carries the file's path and the settings only (a few hundred bytes); every worker
    process loads the model once (`_cached_model`) however many scans it fits. On a cluster the
    scan files must be readable by the workers under the same paths (a shared file system).
    Local workers are started fresh (forkserver or spawn, not fork: forking a process with
    OpenMP threads running can deadlock), so a script calling this with workers > 1 needs the
    usual `if __name__ == "__main__":` guard."""
    jobs = [(str(p), model_path, options, intrinsics_spec, preprocessing) for p in paths]
    results = [None] * len(jobs)
    if jobs:  # a model no scan can fit is one error, not one per scan
        checked_model(model_path)
    if scheduler and jobs:
        from dask.distributed import as_completed

        with dask_client(scheduler) as client:
            futures = client.map(_fit_job, jobs, pure=False)
            index = {f.key: i for i, f in enumerate(futures)}
            for future, item in as_completed(futures, with_results=True):
                results[index[future.key]] = item
                if on_done:
                    on_done(item)
        return results
    if workers > 1 and len(jobs) > 1:
        from concurrent.futures import as_completed

        with local_pool(workers) as pool:
            futures = {pool.submit(_fit_job, job): i for i, job in enumerate(jobs)}
            for future in as_completed(futures):
                results[futures[future]] = future.result()
                if on_done:
                    on_done(results[futures[future]])
    else:
        for i, job in enumerate(jobs):
            results[i] = _fit_job(job)
            if on_done:
                on_done(results[i])
    return results


def local_pool(workers: int):
    """A ProcessPoolExecutor of `workers` fresh processes with one OpenMP/BLAS thread each (and
    one hypothesis-verification thread: `threads.verification_threads`)."""
    from concurrent.futures import ProcessPoolExecutor

    import multiprocessing

    from .threads import thread_settings, worker_defaults

    # Not fork: a child forked from a process whose OpenMP/Open3D threads are running can
    # deadlock (seen with open3d 0.18); forkserver children start from a clean process.
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    # One thread per worker, like Dask's: two workers with two OpenMP threads each on two cores
    # fought over them (1.15-1.39x instead of up to 2x). Set in each worker before its first job
    # imports numpy or Open3D, from our variables as they are now: a forkserver's children
    # inherit the server's environment, which is ours of when the process's first pool started.
    # (A forkserver also re-imports the parent's __main__, in the environment of when the first
    # pool started: a script that imports numpy at its top gives every worker numpy's threads as
    # that environment set them, whatever worker_defaults sets later.)
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method),
                               initializer=worker_defaults, initargs=(thread_settings(),))


def check_scheduler(scheduler: str) -> None:
    """Refuse a --scheduler that is neither local:N (1 <= N <= threads.MAX_WORKERS) nor a
    host:port address, before anything is started or written."""
    from .threads import MAX_WORKERS

    if scheduler.startswith("local:"):
        count = scheduler.split(":", 1)[1]
        if not count.isdigit() or not 1 <= int(count) <= MAX_WORKERS:
            raise InputError(f"--scheduler {scheduler}: expected local:N with 1 <= N <= {MAX_WORKERS}")
        return
    from urllib.parse import urlsplit

    address = urlsplit(scheduler if "://" in scheduler else f"tcp://{scheduler}")
    try:
        port = address.port
    except ValueError:
        port = None
    if not address.hostname or port is None:
        raise InputError(f"--scheduler {scheduler}: expected local:N or a scheduler's address "
                         "host:port (tcp://host:8786)")


@contextmanager
def dask_client(scheduler: str):
    """A dask.distributed Client, closed afterwards: "local:N" starts (and then stops) N
    single-threaded worker processes here; anything else is a scheduler's address."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--scheduler needs Dask: pip install 'pointface[dask]'") from None
    check_scheduler(scheduler)
    if scheduler.startswith("local:"):
        n = int(scheduler.split(":", 1)[1])
        import dask

        from .threads import VERIFICATION_THREADS_VARIABLE as THREADS

        # Dask's nannies start workers with MALLOC_TRIM_THRESHOLD_=65536 (to return memory to
        # the system), which pins glibc's mmap threshold: every array over 128 kB is then mapped
        # and unmapped afresh, and a fit took 18 % longer (27 real frames: 7.5 -> 8.8 s). None
        # unsets a variable there (distributed.nanny._get_env_variables).
        # Each worker verifies hypotheses on one thread, as a local pool's do, unless the user
        # chose otherwise (threads.py).
        with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                              f"distributed.nanny.pre-spawn-environ.{THREADS}": os.environ.get(THREADS, "1")}), \
                LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                             dashboard_address=None) as cluster, Client(cluster) as client:
            yield client
        return
    try:
        client = Client(scheduler, timeout=10)
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc})") from None
    with client:
        yield client


def _fit_job(job):
    """One scan in a worker: (path, result, None) or (path, None, the one-line reason)."""
    from .camera import resolve_intrinsics
    from .errors import PointfaceError

    path, model_path, options, intrinsics_spec, preprocessing = job
    try:
        model = _cached_model(model_path)
        intrinsics, source = resolve_intrinsics(intrinsics_spec, Path(path))
        result, _ = fit_file(path, model, options, intrinsics=intrinsics, intrinsics_source=source,
                             preprocessing=preprocessing)
        return path, result, None
    except PointfaceError as exc:
        return path, None, str(exc)


def checked_model(model_path):
    """The model a batch fits, loaded once per process; ModelError (one line) when it does not
    load or no face can be fitted with it (`models.conform.check_fittable`). A batch on a Dask
    cluster needs the model readable here too."""
    from .models.conform import check_fittable

    model = _cached_model(model_path)
    check_fittable(model)
    return model


@lru_cache(maxsize=2)
def _cached_model(model_path):
    """One model load per worker process, however many scans it fits."""
    from .models import load_model

    return load_model(model_path)
