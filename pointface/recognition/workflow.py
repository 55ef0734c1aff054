"""Enrol files, identify files, evaluate a folder of people: the recognition workflows, for the
CLI and for scripts alike (the CLI only parses options and prints what these return).

Every fit goes through `pipeline.fit_many` with the gallery's own settings (model, method,
components, band, intrinsics option), so that enrolled and probe fits compare.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import GalleryError, InputError
from ..safeio import file_sha256
from .gallery import Gallery, check_person_name, printable
from .identity import identity_vector
from .classifiers import DEFAULT_CLASSIFIER
from .openset import DEFAULT_FRR, Match


@dataclass(frozen=True)
class Acquisition:
    """How scans are fitted for a gallery: what it records at its first enrolment and checks
    every later fit against. None: the gallery's own value (or the default for a new one)."""

    model_path: str | None = None
    method: str | None = None
    components: int | None = None
    near_mm: float | None = None
    far_mm: float | None = None
    roi: tuple | None = None
    median_px: int = 0
    intrinsics: str | None = None
    depth_scale: float | None = None
    seed: int = 0
    identity: str | None = None  # "surface" or "coefficients" (identity.py); a new gallery's only

    def resolved(self, gallery: Gallery):
        """(model path, FitOptions, Preprocessing, settings dict) with the gallery's stored
        settings filling what was not given."""
        from ..depth import Preprocessing
        from ..fitting import DEFAULT_METHOD, FitOptions, default_components

        from ..camera import PRESETS
        from ..models import DEFAULT_MODEL, PROCEDURAL_MODEL, ModelSpec

        stored = gallery.settings()
        # A gallery is used from other directories than the one it was made in: the files it
        # records are recorded by their absolute paths.
        model_path = self.model_path or stored.get("model_path") or "default"
        if self.model_path:
            path = getattr(model_path, "path", model_path)
            path = path if path in (DEFAULT_MODEL, PROCEDURAL_MODEL) else absolute_if_file(path, folder=True)
            model_path = (ModelSpec(path, absolute_if_file(model_path.landmarks))
                          if isinstance(model_path, ModelSpec) else path)
        if not isinstance(model_path, ModelSpec) and stored.get("model_landmarks") and not self.model_path:
            model_path = ModelSpec(str(model_path), stored["model_landmarks"])
        landmarks = model_path.landmarks if isinstance(model_path, ModelSpec) else None
        method = self.method or stored.get("method") or DEFAULT_METHOD
        components = next(c for c in (self.components, stored.get("components"),
                                      default_components(method)) if c is not None)
        near, far = self.near_mm, self.far_mm
        if near is None and far is None and isinstance(stored.get("band"), list):
            near, far = stored["band"]
        options = FitOptions(method=method, components=components, seed=self.seed).resolved()
        preprocessing = Preprocessing(near_mm=near, far_mm=far, roi=self.roi, median_px=self.median_px,
                                      depth_scale=self.depth_scale)
        band = "auto" if near is None and far is None else [near, far]
        stored_intrinsics = stored.get("intrinsics")
        given = self.intrinsics if self.intrinsics in PRESETS else absolute_if_file(self.intrinsics)
        intrinsics = given or (
            None if stored_intrinsics in (None, "auto") else stored_intrinsics)
        settings = {"model_path": str(getattr(model_path, "path", model_path)), "method": method,
                    "components": int(components), "band": band, "intrinsics": intrinsics or "auto",
                    "model_landmarks": landmarks, "identity": self.identity or gallery.identity()}
        if settings["identity"] == "surface":
            from ..fitting.identity_surface import SURFACE_VERSION

            settings["surface_version"] = SURFACE_VERSION
        elif not components:
            raise InputError("a gallery that compares shape coefficients needs --components of "
                             "at least 1")
        return model_path, options, preprocessing, settings, intrinsics


def absolute_if_file(spec, *, folder: bool = False):
    """`spec` (a model, landmark or intrinsics option) as an absolute path when it names an
    existing file (or, with `folder`, a folder: an ICT-FaceKit model); anything else (numbers,
    None) as it is. Callers keep the names they know (presets, "default") out of it."""
    if isinstance(spec, str) and spec and (os.path.isfile(spec) or (folder and os.path.isdir(spec))):
        return str(Path(spec).resolve())
    return spec


@dataclass
class EnrolReport:
    person: str
    added: int = 0
    duplicates: list = field(default_factory=list)   # already enrolled for this person
    skipped: list = field(default_factory=list)      # (path, reason): unreadable
    refused: list = field(default_factory=list)      # (path, reason): no plausible face
    # (lowest, highest) pitch in deg of all the person's enrolled frames after this enrolment
    # (None: no pose has a rotation): `identify` notes probes pitched more than POSE_NOTE_DEG beyond
    pitch_range_deg: tuple | None = None


# Identity surfaces still move with the head's pitch (the fit's pose and the forehead's slope
# trade against each other). Real people (kinect2-faces, 5 consecutive frames enrolled; BENCHMARKS.md
# "Recognition"): genuine probes pitched at most 10 deg beyond the pitches of their best match's
# enrolled frames were falsely rejected 7.3 % of the time (the gate's target is 5 %), 10-15 deg
# beyond 26 %, 15-20 deg 70 %, further 95 % (session 14). So an answer says how far its probe
# lies beyond the enrolled pitches of its best match, and notes it from POSE_NOTE_DEG on.
# Enrolling more poses is no cure: 5 frames spread over each sequence let 77 % of strangers'
# frames through (docs/architecture.md, session 11), so the note says that too.
POSE_NOTE_DEG = 10.0


def enrolled_pitches(gallery: Gallery, person: str) -> list:
    """The head pitch (deg) of each of the person's enrolled frames; NaN where a (hand-edited)
    pose has no rotation."""
    return [(s["pose"].get("rotation_deg") or [np.nan])[0] for s in gallery.scans(person)]


def pitch_beyond_enrolled(enrolled_pitch_deg, pitch_deg: float) -> float:
    """How far (deg, >= 0) a pitch lies outside the range of the enrolled frames' pitches;
    NaN when the pitch or every enrolled pitch is unknown (not finite)."""
    enrolled = np.asarray(enrolled_pitch_deg, float)
    enrolled = enrolled[np.isfinite(enrolled)]
    if not len(enrolled) or not np.isfinite(pitch_deg):
        return float("nan")
    return float(max(enrolled.min() - pitch_deg, pitch_deg - enrolled.max(), 0.0))


@dataclass(frozen=True)
class ProbeAnswer:
    scan: str                  # one file, or several joined by ", " when fused
    match: Match | None        # None: no plausible face (or nothing readable)
    status: str                # the fit's status ("ok", "no-face", "implausible") or "error"
    reasons: tuple = ()
    fits: tuple = ()           # the FitResults behind the answer
    # deg beyond the pitches of the best match's enrolled frames (the fits' median), and what
    # that means for the answer (see POSE_NOTE_DEG)
    pitch_beyond_enrolled_deg: float | None = None
    notes: tuple = ()

    @property
    def person(self) -> str | None:
        return self.match.person if self.match else None

    def to_dict(self) -> dict:
        out = {"scan": self.scan, "person": self.person, "status": self.status,
               "reasons": list(self.reasons)}
        if self.match:
            out.update(self.match.to_dict())
            out["pitch_beyond_enrolled_deg"] = self.pitch_beyond_enrolled_deg
            out["notes"] = list(self.notes)
        out["fits"] = [f.to_dict() for f in self.fits]
        return out


def _with_pose_note(answer: ProbeAnswer, gallery: Gallery, enrolled: dict) -> ProbeAnswer:
    """`answer` with how far its probe is pitched beyond the best match's enrolled frames
    (`enrolled` caches person -> their pitches, read once per person)."""
    person = answer.match.best
    if person not in enrolled:
        enrolled[person] = enrolled_pitches(gallery, person)
    pitches = enrolled[person]
    pitch = float(np.median([r.pose.rotation_deg[0] for r in answer.fits]))
    beyond = pitch_beyond_enrolled(pitches, pitch)
    if not np.isfinite(beyond):
        return replace(answer, pitch_beyond_enrolled_deg=None)
    notes = ()
    if beyond > POSE_NOTE_DEG:
        known = [p for p in pitches if np.isfinite(p)]
        who = (printable(person) if answer.match.person
               else f"the best match, {printable(person)}")
        notes = (f"the head is pitched {pitch:+.0f} deg, {beyond:.0f} deg beyond every enrolled "
                 f"frame of {who} ({min(known):+.0f} to {max(known):+.0f} deg): identities this far "
                 f"from every enrolled pose are often rejected; if this is {printable(person)}, "
                 "enrol frames at this pose (which also lets strangers pass more often: README, "
                 "honest limits)",)
    return replace(answer, pitch_beyond_enrolled_deg=beyond, notes=notes)


def _model_and_settings(gallery, acquisition):
    from ..pipeline import checked_model

    model_path, options, preprocessing, settings, intrinsics = acquisition.resolved(gallery)
    model = checked_model(model_path)  # the same load the fits of this process reuse
    settings["model_fingerprint"] = model.fingerprint
    settings["expression_fingerprint"] = model.expression_fingerprint
    gallery.check_settings(settings)
    return model, model_path, options, preprocessing, settings, intrinsics


class _GalleryNotCreated:
    """What a gallery that does not exist yet would answer: no settings, the default identity."""

    def settings(self) -> dict:
        return {}

    def identity(self) -> str:
        from .identity import DEFAULT_IDENTITY

        return DEFAULT_IDENTITY

    def check_settings(self, settings: dict) -> None:
        return None


def check_first_enrolment(acquisition: Acquisition = Acquisition()) -> None:
    """Raise what an enrolment with `acquisition` into a gallery not created yet would raise
    before fitting (a model that does not load, settings no gallery takes), so that a caller can
    refuse it before creating the file."""
    _model_and_settings(_GalleryNotCreated(), acquisition)


def enrol_files(gallery: Gallery, person: str, paths, acquisition: Acquisition = Acquisition(), *,
                workers: int = 1, on_done=None) -> EnrolReport:
    """Fit each file and store the plausible fits under `person`, all in one transaction.
    Unreadable files are skipped and scans without a plausible face refused (both reported), as
    are files already enrolled for another person; files already enrolled for this person are
    not fitted again."""
    from ..fitting.quality import enrolment_refusal
    from ..pipeline import fit_many

    check_person_name(person)
    model, model_path, options, preprocessing, settings, intrinsics = _model_and_settings(gallery, acquisition)
    report = EnrolReport(person)
    todo, shas = [], {}
    for path in map(Path, paths):
        if not os.path.isfile(path):  # os.path: False on any OSError (a name too long, ...)
            report.skipped.append((str(path), "not a regular file" if os.path.exists(path) else "file not found"))
            continue
        try:
            sha = file_sha256(path)
        except OSError as exc:
            report.skipped.append((str(path), f"cannot read it ({exc.strerror})"))
            continue
        if gallery.has_scan(person, sha) or sha in shas.values():
            report.duplicates.append(str(path))
            continue
        others = gallery.people_with_scan(sha)
        if others:  # one frame standing for two people would make them look alike
            names = ", ".join(map(printable, others))
            report.refused.append((str(path), f"the same file is enrolled for {names}: a scan "
                                              f"stands for one person (`gallery remove` first if "
                                              f"it was enrolled by mistake)"))
            continue
        shas[str(path)] = sha
        todo.append(path)
    good = []
    for path, result, error in fit_many(todo, model_path, options, intrinsics_spec=intrinsics,
                                        preprocessing=preprocessing, workers=workers, on_done=on_done):
        if error:
            report.skipped.append((path, error))
        elif not result.ok:
            from ..fitting.result import describe_failure

            report.refused.append((path, describe_failure(result)))
        elif noisy := enrolment_refusal(result):
            report.refused.append((path, noisy))
        else:
            good.append((path, shas[path], result))
    if good:
        added, duplicates = gallery.enrol(person, good, settings)
        report.added += added
        report.duplicates += duplicates
    if report.added:  # train and calibrate now, not on the first probe
        gallery.identifier(DEFAULT_CLASSIFIER, DEFAULT_FRR, model)
        known = [p for p in enrolled_pitches(gallery, person) if np.isfinite(p)]
        report.pitch_range_deg = (float(min(known)), float(max(known))) if known else None
    return report


def identify_files(gallery: Gallery, paths, acquisition: Acquisition = Acquisition(), *,
                   classifier: str | None = None, threshold: float | None = None,
                   target_frr: float = DEFAULT_FRR, fuse: bool = False, workers: int = 1,
                   on_done=None) -> list[ProbeAnswer]:
    """Fit each probe with the gallery's settings and identify it (or, with `fuse`, answer once
    for all of them: a short sequence of one person, fused by quality; frames without a
    plausible face are left out and named in the answer's notes). A probe without a plausible
    face answers "no face", never a person. An unreadable probe is an answer with status
    "error" (fused or not)."""
    from ..dataset import quality_weight
    from ..fitting.result import describe_failure
    from ..pipeline import fit_many

    if not gallery.people():
        raise GalleryError(f"{gallery.path}: the gallery is empty; enrol people first")
    model, model_path, options, preprocessing, settings, intrinsics = _model_and_settings(gallery, acquisition)
    identifier = gallery.identifier(classifier or DEFAULT_CLASSIFIER, target_frr, model)
    identity = settings["identity"]
    if identity == "surface":
        from ..fitting.identity_surface import surface_layout

        expected, what = surface_layout(model).n_cells, "identity surface cells"
    else:
        expected, what = options.components, "coefficients"
    if identifier.n_features_in_ != expected:  # before fitting anything
        raise GalleryError(f"{gallery.path}: the gallery's fits have {identifier.n_features_in_} "
                           f"{what}, not {expected}")
    results = fit_many(list(map(str, paths)), model_path, options, intrinsics_spec=intrinsics,
                       preprocessing=preprocessing, workers=workers, on_done=on_done)
    answers = []
    good = []
    for path, result, error in results:
        if error:
            answers.append(ProbeAnswer(path, None, "error", (error,)))
        elif not result.ok:
            answers.append(ProbeAnswer(path, None, result.status, (describe_failure(result),), (result,)))
        else:
            good.append((path, result))
    if fuse:  # one answer for the sequence; unreadable frames stay answers of their own (bad input)
        faceless = [a for a in answers if a.status != "error"]
        unreadable = [a for a in answers if a.status == "error"]
        if not good:
            if not faceless:
                return unreadable
            return [ProbeAnswer(", ".join(a.scan for a in faceless), None, faceless[0].status,
                                tuple(f"{a.scan}: {a.reasons[0]}" for a in faceless),
                                tuple(f for a in faceless for f in a.fits))] + unreadable
        X = np.array([identity_vector(r, identity) for _, r in good])
        w = np.array([quality_weight(r) for _, r in good])
        match = identifier.identify_fused(X, w, threshold)
        fused = _with_pose_note(ProbeAnswer(", ".join(p for p, _ in good), match, "ok", (),
                                            tuple(r for _, r in good)), gallery, {})
        left_out = tuple(f"left out, no plausible face: {a.scan} ({a.reasons[0]})" for a in faceless)
        return [replace(fused, notes=fused.notes + left_out)] + unreadable
    matches = identifier.identify(np.array([identity_vector(r, identity) for _, r in good]),
                                  threshold) if good else []
    enrolled = {}
    by_path = {p: _with_pose_note(ProbeAnswer(p, m, "ok", (), (r,)), gallery, enrolled)
               for (p, r), m in zip(good, matches)}
    failed = {a.scan: a for a in answers}
    return [by_path.get(str(p)) or failed[str(p)] for p, _, _ in results]
