"""The thesis's recognition protocol on synthetic people, and identification latency for a
gallery of 1000 people; tables go to BENCHMARKS.md.

Usage: python benchmarks/recognition.py
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from common import SHARED, machine, write_section

from pointface.evaluation import fit_people, thesis_protocol
from pointface.fitting import FitOptions, FitResult
from pointface.models import load_model
from pointface.pose import Pose
from pointface.recognition import Gallery, identify


def protocol(model, hair_mm):
    fits = fit_people(model, 9, 12, FitOptions(components=20), seed=1, hair_mm=hair_mm)
    summary, _ = thesis_protocol(fits)
    return fits, summary


def latency(people=1000, scans=7, k=20, classifiers=("min-distance", "weighted")):
    """Median seconds to identify one probe's coefficients against the stored gallery: open the
    database, load the cached classifier, score, threshold. Training happens at enrolment."""
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "g.sqlite"
        g = Gallery(path)
        settings = {"model_path": "default", "model_fingerprint": "bench", "method": "gauss-newton",
                    "components": k}
        centres = rng.standard_normal((people, k))
        for p in range(people):
            fits = [(f"{p}-{s}.png", f"{p}-{s}", FitResult(tuple(centres[p] + 0.1 * rng.standard_normal(k)), (),
                     Pose(), {"relative_error_percent": 1.0}, {}, "gauss-newton", "m", "default",
                     "bench", {"fit_s": 0.0})) for s in range(scans)]
            g.enrol(f"person{p}", fits, settings)
        probe = centres[123] + 0.1 * rng.standard_normal(k)
        for name in classifiers:
            start = time.perf_counter()
            g.trained(name, 0.05)
            train_s = time.perf_counter() - start
            times = []
            for _ in range(20):
                start = time.perf_counter()
                gallery = Gallery(path, create=False)
                clf, threshold = gallery.trained(name, 0.05)
                match = identify(clf, probe[None], threshold)[0]
                gallery.close()
                times.append(time.perf_counter() - start)
            rows.append((name, float(np.median(times)), train_s, match.person))
    return rows


def main():
    lines = ["## Recognition (thesis protocol, 9 synthetic people x 12 scans)", "",
             f"Machine: {machine()}. Script: `benchmarks/recognition.py`. Fitting: gauss-newton, "
             "20 components. First 7 scans of people 1-8 enrolled, their other 5 identified "
             "(40 probes), person 9 never enrolled (12 probes). Threshold: leave-one-out on the "
             "enrolled scans, 5 % target false rejection.", ""]
    cases = [("default", load_model("procedural"), 0.0)]
    ict = SHARED / "models" / "ict-facekit" / "FaceXModel"
    if ict.exists():
        cases.append(("ICT, hair 10 mm on every 2nd scan", load_model(ict), 10.0))
    for label, model, hair in cases:
        fits, summary = protocol(model, hair)
        lines += [f"### {label}: median shape RMSE {fits.shape_rmse_mm.median():.2f} mm, "
                  f"median delta_r {fits.delta_r_percent.median():.2f} %", "",
                  "| classifier | train acc | test acc | known probes rejected | unknown rejected | DIR @ FPIR 0 | DIR @ FPIR 0.1 |",
                  "|---|---|---|---|---|---|---|"]
        for _, r in summary.iterrows():
            lines.append(f"| {r.classifier} | {100 * r.train_accuracy:.1f} % | {100 * r.test_accuracy:.1f} % | "
                         f"{100 * r.known_rejected:.1f} % | {r.unknown_rejected} of {r.unknown_probes} | "
                         f"{100 * r['dir_at_fpir_0']:.1f} % | {100 * r['dir_at_fpir_0.1']:.1f} % |")
        lines.append("")
        print("\n".join(lines), flush=True)
    lines += ["### Identification latency, 1000 enrolled people x 7 scans, 20 coefficients", "",
              "Per probe, fit excluded: open the SQLite gallery, load the classifier cached in it, "
              "score and threshold (median of 20). Training and calibration happen once, at "
              "enrolment.", "", "| classifier | identify one probe (ms) | train + calibrate once (s) |",
              "|---|---|---|"]
    for name, seconds, train_s, person in latency():
        lines.append(f"| {name} | {1000 * seconds:.1f} | {train_s:.1f} |")
    write_section("recognition", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
