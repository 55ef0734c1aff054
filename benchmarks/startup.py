"""`pointface` start to finish: wall time of whole commands as a user runs them (a fresh process:
Python, imports, the model, the fit, the output files), this checkout beside another git revision;
the table goes to BENCHMARKS.md.

Usage: python benchmarks/startup.py [REVISION] [--runs 7]

Each command runs `runs` times per version, the versions alternating run by run (this machine's
speed drifts by 10-30 % within minutes: see speed_against.py), after one untimed run each so that
the files are cached. The revision's `pointface/` is extracted with `git archive` and put first
on PYTHONPATH; this checkout's is put first the same way.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from common import ROOT, extract_package, machine, markdown_table, write_section

REAL_CROP = ROOT / "data" / "kinect2-faces" / "person01_07.png"


# The package must be the one under STARTUP_ROOT (not this checkout's editable install, not one in
# the working directory that `python -c` puts first on sys.path).
LAUNCH = ("import os, sys, pointface; root = os.environ['STARTUP_ROOT']; "
          "assert os.path.realpath(pointface.__file__).startswith(root), pointface.__file__; "
          "from pointface.cli import main; sys.argv[0] = 'pointface'; main()")


def run(package_root: Path, args: list[str], cwd: Path) -> tuple[float, int]:
    """Wall time (s) and exit status of `pointface ARGS` with the package under package_root;
    exit 0 or 3 (no face) only."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", LAUNCH, *args], capture_output=True, text=True,
                          cwd=cwd, env={"PYTHONPATH": str(package_root), "PATH": "/usr/bin:/bin",
                                        "HOME": str(Path.home()),
                                        "STARTUP_ROOT": str(package_root.resolve())})
    elapsed = time.perf_counter() - start
    if done.returncode not in (0, 3):
        raise SystemExit(f"pointface {' '.join(args)} (from {package_root}): exit "
                         f"{done.returncode}\n{done.stderr[-2000:]}")
    return elapsed, done.returncode


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("revision", nargs="?", default="cc47f8c",
                        help="the version before open3d_module (default)")
    parser.add_argument("--runs", type=int, default=7)
    args = parser.parse_args()
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        versions = {"this checkout": ROOT, args.revision: extract_package(args.revision, tmp / "base")}
        scan = tmp / "synthetic.png"
        subprocess.run([sys.executable, "-c", "from pointface.cli import main; main()", "synth",
                        str(scan), "--seed", "3"], check=True, capture_output=True, cwd=tmp,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
        # Each version writes its own JSON: the timings reported are each one's own.
        outputs = {name: tmp / f"out_{i}" for i, name in enumerate(versions)}
        real_fit = f"pointface fit {REAL_CROP.relative_to(ROOT)} --json fit.json"
        commands = {"pointface --help": lambda out: ["--help"],
                    real_fit:
                        lambda out: ["fit", str(REAL_CROP), "--json", str(out / "fit.json")],
                    "pointface fit synthetic.png (synth --seed 3, 640x480)":
                        lambda out: ["fit", str(scan), "--json", str(out / "fit_synthetic.json")]}
        for out in outputs.values():
            out.mkdir()
        rows = []
        for label, command in commands.items():
            times = {name: [] for name in versions}
            statuses = {name: set() for name in versions}
            for name, root in versions.items():
                run(root, command(outputs[name]), tmp)  # untimed: files cached
            for i in range(args.runs):
                order = list(versions.items())[::1 if i % 2 == 0 else -1]
                for name, root in order:
                    for old in outputs[name].iterdir():  # a refused fit writes none
                        old.unlink()
                    elapsed, status = run(root, command(outputs[name]), tmp)
                    times[name].append(elapsed)
                    statuses[name].add(status)
            if len(statuses["this checkout"] | statuses[args.revision]) != 1:
                raise SystemExit(f"{label}: exit statuses differ between the versions: {statuses}")
            new, old = np.array(times["this checkout"]), np.array(times[args.revision])
            rows.append({"command": label, "runs": args.runs, "exit": statuses["this checkout"].pop(),
                         "this checkout, median s (range)": f"{np.median(new):.2f} ({new.min():.2f}-{new.max():.2f})",
                         f"{args.revision}, median s (range)": f"{np.median(old):.2f} ({old.min():.2f}-{old.max():.2f})",
                         "ratio of medians": round(float(np.median(new) / np.median(old)), 3)})
            print(json.dumps(rows[-1]), flush=True)
            if label == real_fit:
                fit_s = {name: json.loads((out / "fit.json").read_text())["timings"]["fit_s"]
                         if (out / "fit.json").exists() else float("nan") for name, out in outputs.items()}
    table = pd.DataFrame(rows)
    text = (f"## Start to finish\n\nMachine: {machine()}. Script: `benchmarks/startup.py {args.revision}` "
            f"(whole commands in fresh processes, {args.runs} runs each, the two versions alternating; "
            f"one untimed run first). The real crop's fit itself (fit_s) took "
            + ", ".join(f"{seconds:.2f} s ({name})" for name, seconds in fit_s.items())
            + " of it in the last run.\n\n" + markdown_table(table) + "\n")
    print(text)
    write_section("startup", text)


if __name__ == "__main__":
    main()
