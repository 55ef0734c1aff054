"""Helpers shared by the benchmark scripts: machine description and BENCHMARKS.md sections."""
from __future__ import annotations

import datetime
import io
import os
import platform
import re
import subprocess
import tarfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"


def extract_package(revision: str, into: Path) -> Path:
    """The revision's `pointface/` (from `git archive`) written under `into`; returns `into`."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", revision, "pointface"],
                             check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    return into


def rotation_angle_deg(rotation) -> float:
    """The angle (deg) of a 3x3 rotation matrix."""
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))))


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(re.search(r"MemTotal:\s+(\d+)", Path("/proc/meminfo").read_text()).group(1))
        mem = f", {kb / 1024 ** 2:.0f} GiB"
    except (OSError, AttributeError):
        pass
    return (f"{os.cpu_count()} cores ({cpu}){mem}, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}; {datetime.date.today().isoformat()}")


def write_section(name: str, text: str) -> None:
    """Replace (or append) the section between <!-- name --> markers in BENCHMARKS.md."""
    path = ROOT / "BENCHMARKS.md"
    body = path.read_text() if path.exists() else "# Benchmarks\n\nMeasured by the scripts in `benchmarks/`; each section says the machine and the date.\n"
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    block = f"{start}\n{text.rstrip()}\n{end}"
    if start in body and end in body:
        body = body[:body.index(start)] + block + body[body.index(end) + len(end):]
    else:
        body = body.rstrip() + "\n\n" + block + "\n"
    path.write_text(body)


def kept_subsection(name: str, heading: str) -> str:
    """The text of BENCHMARKS.md's section `name` from the line `heading` to the section's end
    ("" when there is none): what a run that skips a part writes back unchanged."""
    path = ROOT / "BENCHMARKS.md"
    body = path.read_text() if path.exists() else ""
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    if start not in body or end not in body:
        return ""
    section = body[body.index(start):body.index(end)]
    return section[section.index(heading):].rstrip() if heading in section else ""


def _table_cell(value) -> str:
    return str(value).replace("|", "\\|")  # |yaw| inside a cell is not a column


def markdown_table(frame) -> str:
    """A pandas DataFrame as a GitHub table (pandas' own to_markdown needs tabulate)."""
    head = "| " + " | ".join(map(_table_cell, frame.columns)) + " |"
    rule = "|" + "---|" * len(frame.columns)
    rows = ["| " + " | ".join(map(_table_cell, row)) + " |" for row in frame.itertuples(index=False)]
    return "\n".join([head, rule, *rows])


def default_model_scans(count: int, seed: int, hair_mm: float = 0.0):
    """(the default model, [(depth, truth)] of `count` plain synthetic Kinect v1 scans of it),
    every second one with `hair_mm` of hair."""
    import numpy as np

    from pointface.models import load_model
    from pointface.synth import synthesize

    model = load_model("default")
    rng = np.random.default_rng(seed)
    return model, [synthesize(model, rng=rng, hair_mm=hair_mm if i % 2 else 0.0) for i in range(count)]
