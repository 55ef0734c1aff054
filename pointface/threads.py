"""Threads: one OpenMP/BLAS thread per process, one Open3D thread per ICP, and the localiser's
hypotheses verified on every core.

OpenMP and BLAS. A fit's k-d trees and 27 x 27 solves are too small to gain from them: 27 real
Kinect v2 frames took 8.2 s of wall clock (14.8 s of CPU) with the default two OpenMP threads
and 7.5 s (9.2 s of CPU) with one, on this project's 2-core benchmark machine. The variables are
read when numpy and Open3D load, so `single_threaded_defaults` must run first; a value the user
set is kept.

Open3D. Its registration runs on TBB threads, which no variable limits, and its TBB reductions
add up in an order that depends on how the threads split the work: one ICP (6,000 points onto
20,000) repeated gave 24 different transforms in 30 runs, and a fit's residuals differed by
1e-8 mm from run to run. Such a difference can flip a discrete choice (a correspondence, the
best of two hypotheses): most likely why a batch of 1,000 frames once had a row 0.16 apart
between one process and two workers. `one_open3d_thread` runs each ICP on one thread, which
makes every fit repeatable bit for bit, in one process, in workers and on Dask (with Open3D's
`set_max_threads`; older versions need OMP_NUM_THREADS=1, which the CLI sets). On its own that
made one process about 14 % slower (40 full frames: 24.5 -> 28.0 s; the second core had helped
only the ICPs) and workers no slower (they had no idle core to gain from).

Hypotheses (session 11). The cores are used across a fit's quick alignments instead
(`verification_threads`): the localiser aligns its 30-40 candidate placements on as many Python
threads as there are cores (Open3D's registration and SciPy's filters release the GIL; since
session 12 the frontal pass's segments also get their prominence maps on them), each ICP
still on one Open3D thread and the hypotheses collected in their order, so a fit is the same to
the bit on one thread or several. Measured (docs/architecture.md, session 11): the localisation
of a hard 640x480 frame 0.27 -> 0.19 s in one process. Workers (`--workers`, local Dask) verify
on one thread: with two each, two workers were no faster.
"""
from __future__ import annotations

import os
import threading
from contextlib import contextmanager

from .open3d_module import open3d

VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_defaults() -> None:
    """Set each variable to 1 unless it is set already (for this process and its children; a
    worker pool's initializer, see pipeline.local_pool)."""
    for name in VARIABLES:
        os.environ.setdefault(name, "1")


# Open3D's thread limit is process-wide. ICPs from several Python threads (the localiser's
# pool, a Dask worker with nthreads > 1, a notebook's threads) share one hold: the first to enter
# sets the limit to one thread, the last to leave restores what was there before.
_HOLD_LOCK = threading.Lock()
_holders = 0
_limit_before = 0


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@contextmanager
def one_open3d_thread():
    """Open3D on one thread inside the block, for this and every other Python thread inside such
    a block at the same time; the limit before is restored when the last of them leaves (none,
    when it allowed every core). Open3D without `set_max_threads` (older than about 0.19) runs
    its registration on OpenMP threads instead, which OMP_NUM_THREADS=1 limits (the CLI sets it:
    `single_threaded_defaults`)."""
    global _holders, _limit_before
    o3d = open3d()

    limit = getattr(o3d.utility, "set_max_threads", None)
    if limit is None:
        yield
        return
    with _HOLD_LOCK:
        if _holders == 0:
            _limit_before = o3d.utility.get_max_threads()
            limit(1)
        _holders += 1
    try:
        yield
    finally:
        with _HOLD_LOCK:
            _holders -= 1
            if _holders == 0:
                # get_max_threads reports the cores when no limit was set: lift it again then.
                limit(0 if _limit_before >= _cores() else _limit_before)


MAX_WORKERS = 64  # parallel fitting processes: --workers and --scheduler local:N
VERIFICATION_THREADS_VARIABLE = "POINTFACE_THREADS"


def verification_threads() -> int:
    """Python threads on which one fit verifies its face hypotheses at once: every core, or
    POINTFACE_THREADS (0 or empty: every core; `worker_defaults` sets 1 in the workers of
    `--workers` and local Dask clusters, which keep every core busy with frames of their own).
    Each ICP still runs on one Open3D thread, so a fit's result does not depend on how many."""
    from .errors import InputError

    value = os.environ.get(VERIFICATION_THREADS_VARIABLE, "").strip()
    try:
        threads = int(value or 0)
    except ValueError:
        threads = -1
    if threads < 0:
        raise InputError(f"{VERIFICATION_THREADS_VARIABLE}={value!r}: expected a number of threads "
                         "(0 for every core)")
    return threads or _cores()


def thread_settings() -> dict:
    """This process's values of the thread variables (those it set), for `worker_defaults`."""
    return {name: os.environ[name] for name in (*VARIABLES, VERIFICATION_THREADS_VARIABLE)
            if name in os.environ}


def worker_defaults(settings: dict | None = None) -> None:
    """A worker process's settings (a pool's initializer): the parent's thread variables
    (`thread_settings`), then one thread of everything not set. Passed explicitly because a
    forkserver's children inherit the server's environment, which is the parent's of the time the
    server started (the first pool of the process), not of now."""
    if settings is not None:
        for name in (*VARIABLES, VERIFICATION_THREADS_VARIABLE):
            os.environ.pop(name, None)
        os.environ.update(settings)
    single_threaded_defaults()
    os.environ.setdefault(VERIFICATION_THREADS_VARIABLE, "1")
