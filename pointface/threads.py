"""One thread per fit: OpenMP, BLAS, and Open3D's own threads.

A fit's ICPs, k-d trees and 27 x 27 solves are too small to gain much from threads: 27 real
Kinect v2 frames took 8.2 s of wall clock (14.8 s of CPU) with the default two OpenMP threads
and 7.5 s (9.2 s of CPU) with one, on this project's 2-core benchmark machine. Parallelism pays
across scans instead (`--workers`, `--scheduler`; Dask's workers are single-threaded the same
way). The variables are read when numpy and Open3D load, so `single_threaded_defaults` must run
first; a value the user set is kept.

Open3D's registration runs on TBB threads, which no variable limits, and its TBB reductions add
up in an order that depends on how the threads split the work: one ICP (6,000 points onto
20,000) repeated gave 24 different transforms in 30 runs, and a fit's residuals differed by
1e-8 mm from run to run. Such a difference can flip a discrete choice (a correspondence, the
best of two hypotheses): most likely why a batch of 1,000 frames once had a row 0.16 apart
between one process and two workers. `one_open3d_thread` runs each ICP on one thread, which
makes every fit repeatable bit for bit, in one process, in workers and on Dask (with Open3D's
`set_max_threads`; older versions need OMP_NUM_THREADS=1, which the CLI sets). It makes one
process about 14 % slower (40 full frames: 24.5 -> 28.0 s; the second core helped only the
ICPs) and workers no slower (they had no idle core to gain from).

The second core is used across a fit's hypotheses instead (`verification_threads`, session 11):
the localiser aligns its 30-40 candidate placements on two Python threads at once (Open3D's
registration and SciPy's filters release the GIL), each ICP still on one Open3D thread and the
hypotheses collected in their order, so the fit is the same to the bit on one thread or two.
Measured on 30 hard 640x480 frames in one process: the localisation 0.274 -> 0.187 s per frame,
the median fit_s 0.50-0.54 -> 0.41-0.42 s. Workers (`--workers`, local Dask) verify on one
thread: two workers of two threads each were no faster (60 frames: 2.48 and 2.50 frames/s).
"""
from __future__ import annotations

import os
import threading
from contextlib import contextmanager

VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_defaults() -> None:
    """Set each variable to 1 unless it is set already (for this process and its children; a
    worker pool's initializer, see pipeline.local_pool)."""
    for name in VARIABLES:
        os.environ.setdefault(name, "1")


# Open3D's thread limit is process-wide: ICPs from several Python threads (a Dask worker with
# nthreads > 1, a notebook's thread pool) take turns, so that each runs on one thread and the
# limit before is restored when the last one ends.
_OPEN3D_LOCK = threading.RLock()


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@contextmanager
def one_open3d_thread():
    """Open3D on one thread inside the block; the limit before is restored afterwards (none,
    when it allowed every core). Open3D without `set_max_threads` (older than about 0.19) runs
    its registration on OpenMP threads instead, which OMP_NUM_THREADS=1 limits (the CLI sets it:
    `single_threaded_defaults`)."""
    import open3d as o3d

    limit = getattr(o3d.utility, "set_max_threads", None)
    if limit is None:
        yield
        return
    with _OPEN3D_LOCK:
        before = o3d.utility.get_max_threads()
        limit(1)
        try:
            yield
        finally:
            # get_max_threads reports the cores when no limit was set: lift it again then.
            limit(0 if before >= _cores() else before)


THREADS_VARIABLE = "POINTFACE_THREADS"


def verification_threads() -> int:
    """Python threads on which one fit verifies its face hypotheses at once: every core, or
    POINTFACE_THREADS (1 in the workers of `--workers` and local Dask clusters, which already
    keep every core busy with frames of their own). Each ICP still runs on one Open3D thread,
    so a fit's result does not depend on how many there are."""
    try:
        return max(1, int(os.environ.get(THREADS_VARIABLE, _cores())))
    except ValueError:
        return 1


def worker_defaults() -> None:
    """A worker process's settings (a pool's initializer): one thread of everything."""
    single_threaded_defaults()
    os.environ.setdefault(THREADS_VARIABLE, "1")
