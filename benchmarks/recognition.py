"""Recognition benchmarks: real people (kinect2-faces), synthetic people in the hard simulator's
scenes (in and outside the fitted span) and in the plain one, one person enrolled, and
identification latency for a gallery of 1000 people; tables go to BENCHMARKS.md, the DET plot to
benchmarks/recognition.png.

Usage: python benchmarks/recognition.py [--refit] [--skip-latency]

Protocol (`pointface evaluate`): every frame fitted with the defaults; each person in turn is the
stranger; the first 5 well-fitted frames of everyone else are enrolled, all their other frames are
probes; the gate is calibrated to 5 % false rejection on the enrolled frames alone.
"""
from __future__ import annotations

from pointface.threads import single_threaded_defaults

single_threaded_defaults()  # as `pointface fit` runs, before numpy loads

import argparse  # noqa: E402
import itertools  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from common import ROOT, SHARED, kept_subsection, machine, markdown_table, write_section  # noqa: E402

from pointface.dataset import fit_dataset, person_frames, read_fit_table, write_fit_table  # noqa: E402
from pointface.evaluation import enrollable_rows, enrolment_mask, fit_people, open_set_protocol  # noqa: E402
from pointface.fitting import FitOptions, FitResult  # noqa: E402
from pointface.fitting.identity_surface import SURFACE_VERSION  # noqa: E402
from pointface.fitting.quality import QualityLimits  # noqa: E402
from pointface.models import load_model  # noqa: E402
from pointface.pose import Pose  # noqa: E402
from pointface.recognition import CLASSIFIERS, Gallery  # noqa: E402

FACES = SHARED / "data" / "kinect2-faces"
DEFAULT = load_model("default")  # the fitted model: the gate's population covariance
OUT = ROOT / "benchmarks" / "out"
PERCENT = ("rank1", "false_rejection", "strangers_rejected", "open_set_accuracy",
           "dir_at_fpir_0.01", "dir_at_fpir_0.05", "dir_at_fpir_0.1")


def shown(summary):
    table = summary.drop(columns=["folds", "no_face_frames"]).copy()
    for col in PERCENT:
        table[col] = (100 * table[col]).map(lambda v: f"{v:.1f} %")
    return table


def real_people(refit: bool):
    path = OUT / "kinect2_fits_default.csv"
    if path.exists() and not refit:
        return read_fit_table(path)
    start = time.perf_counter()
    fits = fit_dataset(person_frames(FACES), "default", FitOptions(components=20), workers=2)
    print(f"fitted {len(fits)} frames in {time.perf_counter() - start:.0f} s", flush=True)
    write_fit_table(fits, path)
    return fits


def by_pitch(scores):
    """Genuine probes (whitened) by how far their head is pitched beyond the pitches of their
    best match's enrolled frames (what `identify` notes from 10 deg on)."""
    known = scores[(scores.classifier == "whitened") & scores.enrolled]
    edges = [-1.0, 0.0, 5.0, 10.0, 15.0, 20.0, 90.0]
    labels = ["within their range", "0-5 deg beyond", "5-10 deg", "10-15 deg", "15-20 deg", "> 20 deg"]
    bins = pd.cut(known.pitch_beyond_enrolled_deg, edges, labels=labels)
    table = known.groupby(bins, observed=False).agg(
        probes=("accepted", "size"), falsely_rejected=("accepted", lambda a: f"{100 * (1 - a.mean()):.1f} %"),
        rank1=("correct", lambda c: f"{100 * c.mean():.1f} %"))
    near = known.pitch_beyond_enrolled_deg <= 10.0
    return table.reset_index(names="pitch beyond the enrolled frames"), near.mean(), 1 - known[near].accepted.mean()


def one_person_enrolled(fits):
    """Every ordered pair (enrolled, stranger) of people: a gallery of one."""
    rows = []
    for a, b in itertools.permutations(sorted(fits.person.unique()), 2):
        pair = fits[fits.person.isin([a, b])]
        summary, scores = open_set_protocol(pair, classifiers=["whitened"], model=DEFAULT)
        part = scores[scores.stranger == b]
        known, strangers = part[part.enrolled], part[~part.enrolled]
        rows.append({"false_rejection": 1 - known.accepted.mean(),
                     "strangers_rejected": 1 - strangers.accepted.mean()})
    frame = pd.DataFrame(rows)
    return frame.mean()


def fused(fits, lengths=(1, 3, 6), enrolled=5):
    """`identify --fuse` on sequences of `length` consecutive probe frames of one person (the
    fold protocol above, whitened)."""
    from pointface.dataset import coefficient_matrix
    from pointface.recognition import Identifier
    from pointface.recognition.identity import population

    fits = fits.reset_index(drop=True)
    ok = (fits.status == "ok").to_numpy()
    X, w = coefficient_matrix(fits, "s"), fits.quality.to_numpy(float)
    enrol = enrolment_mask(fits, enrolled)
    index = fits.groupby("person").cumcount().to_numpy()
    rows = []
    covariance, space = population("surface", X.shape[1], DEFAULT)
    for length in lengths:
        right = accepted = known = rejected = strangers = 0
        for stranger in sorted(fits.person.unique()):
            train = enrol & (fits.person != stranger).to_numpy()
            identifier = Identifier("whitened", population_covariance=covariance, space=space).fit(
                X[train], fits.person[train], w[train])
            for person in sorted(fits.person.unique()):
                probes = np.flatnonzero(ok & (~enrol | (person == stranger))
                                        & (fits.person == person).to_numpy())
                for group in np.unique(index[probes] // length):
                    r = probes[index[probes] // length == group]
                    match = identifier.identify_fused(X[r], w[r])
                    if person == stranger:
                        strangers += 1
                        rejected += match.person is None
                    else:
                        known += 1
                        right += match.best == person
                        accepted += match.person == person
        rows.append({"frames fused": length, "sequences": known + strangers,
                     "rank1": f"{100 * right / known:.1f} %",
                     "open-set accuracy": f"{100 * accepted / known:.1f} %",
                     "strangers rejected": f"{100 * rejected / strangers:.1f} %"})
    return pd.DataFrame(rows)


def latency(people=1000, scans=7, k=104):
    """Per classifier: train + calibrate once (s), and identify one probe (ms, median of 20):
    open the gallery read-only, load its cached identifier, score, gate. Identity surfaces of
    k cells (the default model's 104)."""
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "g.sqlite"
        g = Gallery(path)
        settings = {"model_path": "default", "model_fingerprint": "bench", "method": "gauss-newton",
                    "components": 20, "band": "auto", "identity": "surface",
                    "surface_version": SURFACE_VERSION}
        centres = rng.standard_normal((people, k))
        checks = {"inlier_share": 0.9, "robust_residual_mm": 1.0}
        for p in range(people):
            fits = [(f"{p}-{s}.png", f"{p}-{s}",
                     FitResult(tuple(np.zeros(20)), (), Pose(),
                               {"rmse_mm": 1.0}, {}, "gauss-newton", "m", "default", "bench",
                               {"fit_s": 0.0}, checks=checks,
                               identity_surface=tuple(centres[p] + 0.3 * rng.standard_normal(k)),
                               identity_surface_version=SURFACE_VERSION))
                    for s in range(scans)]
            g.enrol(f"person{p:04d}", fits, settings)
        probe = centres[123] + 0.3 * rng.standard_normal(k)
        for name in CLASSIFIERS:
            start = time.perf_counter()
            g.identifier(name, 0.05, DEFAULT)
            train_s = time.perf_counter() - start
            times = []
            for _ in range(20):
                start = time.perf_counter()
                with Gallery(path, create=False, readonly=True) as gallery:
                    match = gallery.identifier(name, 0.05, DEFAULT).identify(probe)[0]
                times.append(time.perf_counter() - start)
            rows.append({"classifier": name, "identify one probe (ms)": round(1000 * float(np.median(times)), 1),
                         "train + calibrate once (s)": round(train_s, 1),
                         "probe of person0123 answered": match.person})
            print(rows[-1], flush=True)
    return pd.DataFrame(rows)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--refit", action="store_true", help="fit the real frames again")
    parser.add_argument("--skip-latency", action="store_true")
    args = parser.parse_args()
    OUT.mkdir(exist_ok=True)
    lines = ["## Recognition", "", f"Machine: {machine()}. Script: `benchmarks/recognition.py`. "
             "Protocol of `pointface evaluate`: each person in turn is the stranger, the first 5 "
             "well-fitted frames of every other person are enrolled and all their other frames "
             "identified; the gate (the evidence for the claimed person against anyone: a "
             "log-likelihood ratio, `recognition/openset.py`) is calibrated on the enrolled frames "
             "alone to 5 % false rejection. "
             "Percentages over all folds.", ""]
    if FACES.exists():
        fits = real_people(args.refit)
        summary, scores = open_set_protocol(fits, model=DEFAULT)
        from pointface.plots import recognition_figure

        recognition_figure(scores, "whitened", ROOT / "benchmarks" / "recognition.png")
        ok = fits.status == "ok"
        noisy = int((ok & ~enrollable_rows(fits)).sum())
        single = one_person_enrolled(fits)
        coefficients, _ = open_set_protocol(fits, identity="coefficients")
        pitch_table, near_share, near_frr = by_pitch(scores)
        lines += [f"### Real people: `kinect2-faces`, 6 people x 54 Kinect v2 frames ({int(ok.sum())} "
                  f"fitted, {int((~ok).sum())} refused and never enrolled or identified)", "",
                  f"{noisy} of the fitted frames are too noisy to enrol (`enrol` refuses them: "
                  f"robust residual above {QualityLimits().max_robust_residual_mm:g} mm at 0.9 m, "
                  f"`fitting/quality.py`); they are probed only.", "",
                  "Identity surface (the default; `fitting/identity_surface.py`):", "",
                  markdown_table(shown(summary)), "",
                  "The same fits compared by their 20 shape coefficients (the thesis's identity; "
                  "`--identity coefficients`):", "",
                  markdown_table(shown(coefficients)), "",
                  f"One person enrolled (each of the 30 ordered pairs of people, whitened): "
                  f"{100 * single.strangers_rejected:.1f} % of the stranger's frames rejected, "
                  f"{100 * single.false_rejection:.1f} % of the person's own frames rejected.", "",
                  "DET curves: `benchmarks/recognition.png`.", "",
                  "Known probes by how far the head is pitched beyond the pitches of the best "
                  "match's enrolled frames (whitened; `identify` adds a note beyond 10 deg). The "
                  "enrolled frames are each person's first five, in one pose; later frames tilt "
                  "the head by up to 30 deg:", "",
                  markdown_table(pitch_table), "",
                  f"Within 10 deg of the enrolled pitches ({100 * near_share:.0f} % of the known "
                  f"probes) {100 * near_frr:.1f} % are falsely rejected (the gate's target: 5 %).", "",
                  "Fused probes (`identify --fuse`): consecutive probe frames of one person; the "
                  "classifier judges their quality-weighted mean identity, the gate their mean "
                  "evidence against the single-frame limit (no credit taken for the frames being "
                  "several):", "",
                  markdown_table(fused(fits)), ""]
        print("\n".join(lines), flush=True)
    default = DEFAULT
    for label, components, hard in (
            ("in hard scenes (torso, wall or chair, flying pixels, fringes, beards, glasses, "
             "hands; 0.65-1.1 m, yaw to +-30 deg), made from all 20 modes and fitted with 10: "
             "outside the fitted span", 10, True),
            ("in the same hard scenes, fitted with all 20 modes", 20, True),
            ("in the plain simulator (head alone, 0.7 m, yaw to +-20 deg), fitted with 20: the "
             "best case", 20, False)):
        fits = fit_people(default, 9, 12, FitOptions(components=components), seed=1, hard=hard)
        summary, _ = open_set_protocol(fits, model=DEFAULT)
        coefficients, _ = open_set_protocol(fits, classifiers=["whitened"], identity="coefficients")
        c = coefficients.iloc[0]
        ok = int((fits.status == "ok").sum())
        lines += [f"### Synthetic: 9 people of the default model {label}; 12 Kinect v1 scans "
                  f"each, {ok} fitted", "", markdown_table(shown(summary)), "",
                  f"By the shape coefficients instead (whitened): rank-1 {100 * c.rank1:.1f} %, "
                  f"false rejection {100 * c.false_rejection:.1f} %, strangers rejected "
                  f"{100 * c.strangers_rejected:.1f} %, DIR at FPIR 5 % "
                  f"{100 * c['dir_at_fpir_0.05']:.1f} %.", ""]
        print("\n".join(lines[-6:]), flush=True)
    heading = "### Identification latency: 1000 enrolled people x 7 fits, identity surfaces of 104 cells"
    if not args.skip_latency:
        lines += [heading, "",
                  "Fit excluded. Training and calibration happen once, after each enrolment; the "
                  "trained identifier is cached in the gallery as arrays (no pickle).", "",
                  markdown_table(latency()), ""]
    else:  # the section is written whole: keep the latency table measured before
        lines += [kept_subsection("recognition", heading)]
    write_section("recognition", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
