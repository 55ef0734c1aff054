"""The `pointface` command line: parse, call the library, format. No algorithms live here.

Heavy libraries (Open3D, scipy, scikit-learn) are imported inside the commands that need them,
so that `pointface --help` answers at once.
"""
from __future__ import annotations

from .threads import MAX_WORKERS, single_threaded_defaults

single_threaded_defaults()  # before numpy or Open3D load: see threads.py

import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import click  # noqa: E402

from . import __version__  # noqa: E402
from .errors import EXIT_BAD_INPUT, EXIT_FIT_FAILED, FitFailed, PointfaceError, ReferencePointError  # noqa: E402

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


class PointfaceGroup(click.Group):
    """Turns a PointfaceError anywhere below into one line on stderr and exit status 2 (bad
    input), or 3 when the input was fine but no face was found or fitted (FitFailed)."""

    def main(self, args=None, prog_name=None, **extra):
        """click's main, with its usage errors (a bad option value, a folder where a file is
        wanted) as the one line every other bad input gets."""
        extra.pop("standalone_mode", None)
        try:
            code = super().main(args, prog_name, standalone_mode=False, **extra)
        except click.exceptions.NoArgsIsHelpError as exc:  # a bare `pointface`: its help, as click shows it
            exc.show()
            sys.exit(exc.exit_code)
        except click.UsageError as exc:
            command = exc.ctx.command_path if exc.ctx else "pointface"
            click.echo(f"pointface: error: {exc.format_message()} (see {command} --help)", err=True)
            sys.exit(EXIT_BAD_INPUT)
        except click.Abort:  # Ctrl-C
            click.echo("pointface: interrupted", err=True)
            sys.exit(130)
        except click.ClickException as exc:
            exc.show()
            sys.exit(exc.exit_code)
        sys.exit(code if isinstance(code, int) else 0)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except FitFailed as exc:
            click.echo(f"pointface: {exc}", err=True)
            ctx.exit(EXIT_FIT_FAILED)
        except PointfaceError as exc:
            click.echo(f"pointface: error: {exc}", err=True)
            ctx.exit(EXIT_BAD_INPUT)


# ---- options shared by fit, enrol and identify ------------------------------------------------

def _model_option(f):
    """--model and --model-landmarks; the command gets one `model_path`: the path, or a
    ModelSpec carrying the landmark override."""
    import functools

    @functools.wraps(f)
    def command(*args, model_landmarks=None, **kwargs):
        if model_landmarks is not None:
            from .models import ModelSpec

            kwargs["model_path"] = ModelSpec(str(kwargs.get("model_path") or "default"), str(model_landmarks))
        return f(*args, **kwargs)

    command = click.option("--model-landmarks", metavar="FILE.json", default=None,
                           type=click.Path(dir_okay=False),
                           help="Landmarks of the model ({\"nose_tip\": vertex index, ...}) instead "
                                "of its own (the nose tip places the crop).")(command)
    return click.option("--model", "model_path", metavar="PATH", default=None,
                        help="Morphable model: BFM 2009 01_MorphableModel.mat, BFM 2017/2019 .h5, "
                             "an ICT-FaceKit FaceXModel/ folder, a pointface .npz, 'default' (the "
                             "shipped ICT-FaceKit subset: 20 identities, 3 blendshapes) or "
                             "'procedural' (pointface's synthetic model).")(command)


SEED = click.IntRange(0, 2**32 - 1)  # what numpy's generators take (nlopt's is seeded per phase from it)


def _fit_options(f):
    from .fitting.result import METHODS  # light module: no heavy imports

    options = [
        click.option("--intrinsics", metavar="SPEC", default=None,
                     help="kinect-v1 (default), kinect-v2, FX,FY,CX,CY or a JSON file with fx, fy, "
                          "cx, cy. A scan.intrinsics.json beside scan.png is used automatically; "
                          "a point cloud without either has its own (organised: from its points; "
                          "sparser than Kinect v1: from their spacing)."),
        click.option("--method", type=click.Choice(METHODS), default=None,
                     help="gauss-newton: dense least squares (default, fastest and most accurate; hair "
                          "and other occluders in front of the face are left out); "
                          "crs2, isres, mlsl: nlopt global searches; anneal: simulated annealing. "
                          "The searches end with a COBYLA polish."),
        click.option("--components", type=click.IntRange(0, 1000), default=None,
                     help="Shape components to fit, the first N (default 10 for the searches, "
                          "20 for gauss-newton)."),
        click.option("--near", type=float, default=None, metavar="MM",
                     help="Keep only depth beyond this (a fixed band; default: none, the head is "
                          "found at any range)."),
        click.option("--far", type=float, default=None, metavar="MM",
                     help="Keep only depth up to this."),
        click.option("--band", type=click.Choice(["auto", "fixed"]), default="auto",
                     show_default=True,
                     help="auto: find the head at any range; fixed: the thesis's 700-800 mm band "
                          "(or --near/--far)."),
        click.option("--roi", metavar="X,Y,W,H", default=None,
                     help="Look for the face only inside this rectangle (pixels, like MATLAB's "
                          "imcrop; default: the whole frame)."),
        click.option("--median", type=click.IntRange(0, 15), default=0, metavar="PX",
                     help="Median-filter the depth with this window (0 = off)."),
        click.option("--depth-scale", type=click.FloatRange(min=0, min_open=True), default=None,
                     metavar="UNITS", help="Depth units per metre in the file (default: mm for "
                     "16-bit PNGs, detected for float arrays and point clouds; TUM RGB-D: 5000)."),
        click.option("--seed", type=SEED, default=0, help="Seed of the search methods."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


def _parse_roi(text):
    if text is None:
        return None
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise click.BadParameter("expected four integers X,Y,W,H", param_hint="--roi")
    return values


def _preprocessing(near, far, band, roi, median, depth_scale):
    from .depth import THESIS_BAND_MM, Preprocessing

    if band == "fixed":
        near = THESIS_BAND_MM[0] if near is None else near
        far = THESIS_BAND_MM[1] if far is None else far
    return Preprocessing(near_mm=near, far_mm=far, roi=_parse_roi(roi), median_px=median,
                         depth_scale=depth_scale)


def _fit_settings(method, components, seed, **extra):
    from .fitting import DEFAULT_METHOD, FitOptions

    return FitOptions(method=method or DEFAULT_METHOD, components=components, seed=seed,
                      **extra).resolved()


class Progress:
    """A tqdm bar per fitting stage on stderr; silent when quiet or stderr is not a terminal."""

    def __init__(self, quiet: bool, prefix: str = ""):
        self.enabled = not quiet and sys.stderr.isatty()
        self.prefix = prefix
        self.bar = None
        self.stage = None

    def __call__(self, stage, steps, total):
        if not self.enabled:
            return
        from tqdm import tqdm

        if stage != self.stage or self.bar is None or self.bar.n >= self.bar.total:
            self.close()
            self.stage = stage
            self.bar = tqdm(total=total, desc=f"{self.prefix}{stage}", unit="eval" if stage != "gauss-newton" else "it",
                            leave=False, file=sys.stderr)
        self.bar.update(steps)

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _bar(total, desc, quiet):
    if quiet or not sys.stderr.isatty() or not total:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="scan", file=sys.stderr)


def _write_json(path, data) -> None:
    """Strict JSON (NaN and infinities become null), written atomically."""
    from .fitting.result import finite

    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(finite(data), indent=2, allow_nan=False) + "\n")
    tmp.replace(path)


# ---- the command group --------------------------------------------------------------------------

@click.group(cls=PointfaceGroup, context_settings=CONTEXT)
@click.version_option(__version__, prog_name="pointface")
def cli():
    """pointface: fit a 3-D morphable face model to Kinect depth maps and recognise people
    from the fitted shape.

    \b
    Typical use:
      pointface synth scan.png --seed 7        a synthetic Kinect v1 scan with its truth
      pointface fit scan.png --plot fit.png    fit the default model, show the residual
      pointface enrol alice scans/alice/*.png  store fits of a person in the gallery
      pointface identify probe.png             who is it (or unknown)?

    Depth maps are 16-bit PNG in mm (0 = no data), .npy or MATLAB .mat arrays; point clouds
    .pcd or .ply. Every command answers --help. Bad input ends with one line on stderr and exit
    status 2; a readable scan with no plausible face ends with its reasons and exit status 3.
    """


@cli.command(context_settings=CONTEXT)
@click.argument("scans", nargs=-1, required=True, type=click.Path(path_type=Path))
@_model_option
@_fit_options
@click.option("--expression/--no-expression", default=None,
              help="Fit expression coefficients apart from identity (default: whenever the "
                   "model has them and the method is gauss-newton).")
@click.option("--landmarks", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="JSON with reference points {\"nose_tip\": [u, v], ...} in scan pixels "
                   "(a synth .truth.json works), weighted into the error (thesis eq. 7.2).")
@click.option("--landmark-weight", type=click.FloatRange(0), default=1.0, show_default=True,
              help="Weight of the reference-point distance against the depth error.")
@click.option("--evaluations", type=click.IntRange(10), default=250, show_default=True,
              help="Evaluation budget per search phase (4 phases: pose, shape, pose, shape).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the full result as JSON ('-' for stdout).")
@click.option("--mesh", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the fitted instance as PLY (camera frame, mm).")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path),
              help="Write a PNG: scan | fitted depth | residual heat map (mm).")
@click.option("--keep-failed", is_flag=True,
              help="Write --json (with status and reasons) also when no face was found or the "
                   "fit is implausible, and --mesh/--plot when there was a fit at all (the exit "
                   "status is still 3).")
@click.option("--table", "table_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Many scans: write one row per scan (status, pose, coefficients, checks, "
                   "timings, camera) to this .csv or .parquet table.")
@click.option("--resume", is_flag=True,
              help="With --table: keep the rows already there and fit only the other scans "
                   "(and rows whose identity surface is of an older version).")
@click.option("--person-from-folder", is_flag=True,
              help="With --table: fill the person column with each scan's folder name.")
@click.option("--workers", type=click.IntRange(1, MAX_WORKERS), default=1, show_default=True,
              help="Many scans: fit in this many local processes.")
@click.option("--scheduler", metavar="ADDRESS", default=None,
              help="Many scans: fit on a Dask cluster (tcp://host:8786, or local:N for N local "
                   "worker processes; needs pip install 'pointface[dask]').")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars and no summary (each scan's result line stays).")
def fit(scans, model_path, intrinsics, method, components, near, far, band, roi, median,
        depth_scale, seed, expression, landmarks, landmark_weight, evaluations, json_path, mesh, plot,
        keep_failed, table_path, resume, person_from_folder, workers, scheduler, quiet):
    """Find the face on depth maps and fit the morphable model to each.

    One SCAN: the fit is printed (and written with --json/--mesh/--plot). Many SCANS (files,
    folders searched recursively, or patterns like 'data/**/*.png'): one line per scan, or one
    table row each with --table; finished rows are never lost (a journal beside the table),
    --resume goes on where a run stopped, --workers/--scheduler fit in parallel.

    The face is found on the whole frame (a person with torso, chair and walls, or a tight
    crop): nose-tip candidates on smooth surfaces are each tried with several start rotations
    by aligning the mean face, and the best verified one is kept. The mean face is then
    aligned by ICP and pose and shape are optimised by --method. The summary gives the status,
    the camera used, the pose, the first coefficients and the thesis's errors: the relative
    error per pixel (delta_r, % of the depth range), the mean absolute and RMS depth error.

    \b
    Exit status: 0 fitted; 2 bad input (one line naming the file); 3 no face found or
    no plausible fit (the reasons are printed; nothing is written unless --keep-failed).
    With several scans: 0 when any fitted, 3 when none had a plausible face, 2 when none could
    be read; a --table is written in the first two cases (its rows say what failed).

    \b
    Examples:
      pointface fit data/kinect2-faces/person01_07.png
      pointface fit 'data/**/*.png' --table fits.csv --person-from-folder --workers 2
      pointface fit frames/ --table fits.parquet --resume --scheduler tcp://head:8786
      pointface fit cloud.pcd                        an organised or unorganised point cloud
      pointface fit scan.png --model 01_MorphableModel.mat --components 10 \\
          --json fit.json --mesh fit.ply --plot fit.png
      pointface fit scan.npy --method crs2 --seed 3 --intrinsics 525,525,319.5,239.5
      pointface fit scan.png --band fixed            the thesis's 700-800 mm band
    """
    import time

    start = time.perf_counter()
    from .batch import expand_scans

    paths = expand_scans(scans)
    if table_path is None and (resume or person_from_folder):
        raise PointfaceError("--resume and --person-from-folder are for a --table")
    if table_path is not None or len(paths) != 1:
        if json_path or mesh or plot or landmarks or keep_failed:
            raise PointfaceError("--json, --mesh, --plot, --landmarks and --keep-failed are for one "
                                 "scan; many scans go into --table")
        _fit_batch(paths, table_path, model_path, intrinsics, _preprocessing(near, far, band, roi, median, depth_scale),
                   _fit_settings(method, components, seed, expression=expression,
                                 evaluations_per_phase=evaluations),
                   resume=resume, person_from_folder=person_from_folder, workers=workers,
                   scheduler=scheduler, quiet=quiet)
        return
    scan = paths[0]
    from .camera import resolve_intrinsics, sidecar_path
    from .models import load_model
    from .pipeline import fit_file, load_landmarks

    from .outputs import FIGURE, JSON, MESH, OutputPlan
    from .safeio import regular_file

    outputs = OutputPlan(json=(json_path, JSON), mesh=(mesh, MESH), plot=(plot, FIGURE),
                         inputs=(scan, sidecar_path(scan), landmarks))
    regular_file(scan, "depth map file")
    k, k_source = resolve_intrinsics(intrinsics, scan)
    model = load_model(model_path)
    points = load_landmarks(landmarks) if landmarks else None
    settings = _fit_settings(method, components, seed, expression=expression,
                             evaluations_per_phase=evaluations, landmarks_px=points,
                             landmark_weight=landmark_weight)
    progress = Progress(quiet)
    try:
        result, face = fit_file(scan, model, settings, intrinsics=k, intrinsics_source=k_source,
                                preprocessing=_preprocessing(near, far, band, roi, median, depth_scale),
                                progress=progress)
    except ReferencePointError as exc:  # the library does not know the points' file
        raise ReferencePointError(f"{landmarks}: {exc}") from None
    finally:
        progress.close()
    from dataclasses import replace

    from .fitting.result import finite

    result = replace(result, timings={**result.timings, "total_s": time.perf_counter() - start})
    if result.ok or keep_failed:
        with outputs:
            fitted = face is not None and bool(result.metrics)
            if "mesh" in outputs and fitted:
                from .fitting import fitted_mesh
                from .mesh import write_ply

                write_ply(outputs["mesh"], *fitted_mesh(result, model))
            if "plot" in outputs and fitted:
                from .fitting import fitted_depth
                from .plots import fit_figure

                m = result.metrics
                fit_figure(face.depth_mm, fitted_depth(face, model, result), outputs["plot"],
                           title=f"{Path(scan).name}: {result.method}, delta_r "
                                 f"{m['relative_error_percent']:.2f} %, RMSE {m['rmse_mm']:.2f} mm")
            if "json" in outputs:
                _write_json(outputs["json"], result.to_dict())
        if json_path is not None and str(json_path) == "-":
            click.echo(json.dumps(finite(result.to_dict()), indent=2, allow_nan=False))
    if not quiet and str(json_path) != "-":
        _print_fit(result)
        if components is not None and components > model.n_components:
            click.echo(f"note        the model has {model.n_components} shape components: "
                       f"fitted all of them, not {components}")
    result.raise_for_status()


def _fit_batch(paths, table_path, model_path, intrinsics, preprocessing, settings, *, resume,
               person_from_folder, workers, scheduler, quiet):
    """Many scans: a line each, or rows of a table; exit 0 if any fitted, 3 if none had a
    plausible face, 2 if none could be read."""
    from .batch import check_table_path, fit_to_table, scan_key
    from .fitting.quality import enrollable
    from .pipeline import fit_many

    if not paths:
        raise PointfaceError("no scans matched")
    if table_path is not None:
        check_table_path(table_path)
    bar = _bar(len(paths), "fit", quiet)
    statuses = []

    def done(item):
        if bar:
            bar.update(1)
        if table_path is None:  # (path, result, error) from fit_many
            path, result, error = item
            status = "error" if error else result.status
            line = error or ("; ".join(result.reasons) if result.reasons else
                             f"RMSE {result.metrics['rmse_mm']:.2f} mm, fit {result.timings['fit_s']:.2f} s"
                             + ("" if enrollable(result) else ", too noisy to enrol"))
            click.echo(f"{path}: {status}: {line}")
        else:  # a table row
            status = item["status"]
        statuses.append(status)

    try:
        if table_path is not None:
            frame = fit_to_table(paths, table_path, model_path or "default", settings,
                                 intrinsics_spec=intrinsics, preprocessing=preprocessing, workers=workers,
                                 scheduler=scheduler, resume=resume, person_from_folder=person_from_folder,
                                 on_done=done)
            # this run's scans only: a resumed table also holds rows of scans not asked for
            asked = {scan_key(p) for p in paths}
            statuses = list(frame.status[frame.scan.map(scan_key).isin(asked)])
        else:
            fit_many(paths, model_path or "default", settings, intrinsics_spec=intrinsics,
                     preprocessing=preprocessing, workers=workers, scheduler=scheduler, on_done=done)
    except KeyboardInterrupt:
        if table_path is None:
            raise
        from .batch import journal_path, journal_rows

        if bar:
            bar.close()
            bar = None
        kept = [r for r in journal_rows(table_path) if r.get("status") != "error"]  # what --resume keeps
        click.echo("pointface: interrupted: " + (
            f"{len(kept)} finished fit(s) are kept in {journal_path(table_path)}; the same command "
            "with --resume goes on" if kept else "no finished fit is kept"), err=True)
        sys.exit(130)
    finally:
        if bar:
            bar.close()
    ok = sum(s == "ok" for s in statuses)
    errors = sum(s == "error" for s in statuses)
    if not quiet:
        click.echo(f"fitted {ok} of {len(statuses)} scans ({len(statuses) - ok - errors} without a "
                   f"plausible face, {errors} unreadable)" + (f"; table {table_path}" if table_path else ""))
    if not ok:
        sys.exit(EXIT_BAD_INPUT if errors == len(statuses) else EXIT_FIT_FAILED)


def _print_fit(result):
    click.echo(f"scan        {result.scan}")
    click.echo(f"status      {result.status}" + (f": {'; '.join(result.reasons)}" if result.reasons else ""))
    cam = result.camera
    click.echo(f"camera      fx {cam.get('fx', 0):.1f}, fy {cam.get('fy', 0):.1f}, cx {cam.get('cx', 0):.1f}, "
               f"cy {cam.get('cy', 0):.1f} ({cam.get('source', 'given')})")
    click.echo(f"model       {result.model_name} ({result.model_fingerprint})")
    if not result.metrics:
        return
    m, p = result.metrics, result.pose
    rot = ", ".join(f"{a:+.1f}" for a in p.rotation_deg)
    tr = ", ".join(f"{t:.1f}" for t in p.translation_mm)
    coeffs = " ".join(f"{a:+.2f}" for a in result.shape_coefficients[:10])
    more = " ..." if len(result.shape_coefficients) > 10 else ""
    region = result.localisation.get("face_region_px")
    if region:
        click.echo(f"face        region x={region[0]},y={region[1]},w={region[2]},h={region[3]} px, "
                   f"{result.localisation.get('candidates', 0)} nose candidates")
    click.echo(f"method      {result.method}, {len(result.shape_coefficients)} components, "
               f"fit {result.timings['fit_s']:.2f} s (total {result.timings.get('total_s', 0):.2f} s)")
    click.echo(f"pose        rotation ({rot}) deg, translation ({tr}) mm, scale {p.scale:.3f}")
    click.echo(f"shape       {coeffs}{more}")
    from .fitting import FitOptions  # the CLI fits with its miss penalty

    # The thesis's errors are over every pixel of the face region (hair, neck and what the
    # fit left out as occluders included), so the mean face at the start can score better.
    click.echo(f"error       delta_r {m['relative_error_percent']:.2f} % of the region's depth "
               f"range (mean face at the start {result.initial_metrics['relative_error_percent']:.2f} %), "
               f"mean |d| {m['mean_abs_mm']:.2f} mm (uncovered pixels count "
               f"{FitOptions().miss_penalty_mm:g} mm), RMSE {m['rmse_mm']:.2f} mm where the model "
               f"covers the scan, coverage {100 * m['coverage']:.0f} % of {m['pixels']} pixels")
    c = result.checks
    if c.get("robust_residual_mm") is not None:
        # quality.assess's shares: the visible face with scan under it, the part with the scan
        # well in front (occluders), the inliers among the rest; and the nose check's prominence
        click.echo(f"checks      {100 * c['partner_share']:.0f} % of the visible face on the scan "
                   f"({100 * c['occluded_share']:.0f} % behind something, {100 * c['inlier_share']:.0f} % "
                   f"of the rest within the inlier distance), robust "
                   f"residual {c['robust_residual_mm']:.2f} mm, face/smooth {c['face_to_smooth']:.2f}, "
                   f"ICP fitness {c['icp_fitness']:.2f}, nose prominence "
                   f"{c['nose_prominence_mm']:.0f} mm"
                   + (" without what lies in front of the face"
                      if c.get("nose_behind_occluders") else ""))
    from .fitting.quality import enrolment_refusal

    noisy = enrolment_refusal(result)
    if noisy:
        click.echo(f"note        {noisy}")
    if "landmark_error_mm" in m:
        click.echo(f"landmarks   mean distance {m['landmark_error_mm']:.2f} mm")
    occluded = result.convergence.get("occluded_pixels")
    if occluded:
        click.echo(f"occluders   {occluded} pixels in front of the face (hair, hands) left out of "
                   "the fit, still counted in delta_r")


MAX_SYNTH_SIGMA = 10.0  # beyond this a "face" is not one (and 1e308 overflows the renderer)


@cli.command(context_settings=CONTEXT)
@click.argument("output", type=click.Path(dir_okay=False, path_type=Path))
@_model_option
@click.option("--seed", type=SEED, default=0, show_default=True, help="Random face and pose.")
@click.option("--coefficients", metavar="A1,A2,...", default=None,
              help="Shape coefficients in sigmas (the rest are 0) instead of a random face.")
@click.option("--hair-mm", type=click.FloatRange(0, 60), default=0.0, show_default=True,
              help="Hair over the forehead and crown, this thick.")
@click.option("--smile-mm", type=click.FloatRange(0, 15), default=0.0, show_default=True,
              help="A smile: the mouth corners drawn up, out and back this far (no model here "
                   "has a blendshape for it, so a fit meets a mouth it cannot follow).")
@click.option("--clean", is_flag=True, help="No noise, quantisation or holes (the true depth).")
@click.option("--intrinsics", metavar="SPEC", default=None,
              help="Camera (default kinect-v1); anything else is written as OUTPUT's sidecar "
                   "<name>.intrinsics.json so that fit picks it up.")
def synth(output, model_path, seed, coefficients, hair_mm, smile_mm, clean, intrinsics):
    """Simulate a Kinect v1 scan of a random (or given) face in a random pose.

    Writes OUTPUT as a 16-bit PNG (mm, 0 = no data) and <name>.truth.json beside it with the
    true coefficients, pose, landmark pixels and model fingerprint. The sensor model: axial
    noise growing with depth and incidence (Nguyen et al. 2012), 1/8-pixel disparity
    quantisation, holes at depth edges, grazing angles and random dark patches.

    \b
    Examples:
      pointface synth out.png --seed 7
      pointface synth hairy.png --seed 3 --hair-mm 10
      pointface synth smiling.png --seed 3 --smile-mm 6
      pointface synth known.png --coefficients 2,-1,0.5 --clean
    """
    import numpy as np
    from PIL import Image

    from .camera import KINECT_V1, parse_intrinsics, sidecar_path
    from .errors import InputError
    from .models import load_model
    from .synth import SensorModel, synthesize

    from .outputs import DEPTH_PNG, JSON, OutputPlan

    if output.suffix.lower() != ".png":
        raise InputError(f"{output}: synth writes 16-bit PNG; give a .png name")
    truth_path = output.with_name(output.stem + ".truth.json")
    outputs = OutputPlan(output=(output, DEPTH_PNG), truth=(truth_path, JSON),
                         sidecar=(sidecar_path(output), JSON))
    k = parse_intrinsics(intrinsics) if intrinsics else KINECT_V1
    if k.width is None or k.height is None:
        from dataclasses import replace
        k = replace(k, width=640, height=480)
    model = load_model(model_path)
    alpha = None
    if coefficients:
        try:
            given = [float(c) for c in coefficients.split(",")]
        except ValueError:
            raise click.BadParameter("expected comma-separated numbers", param_hint="--coefficients")
        if not all(np.isfinite(given)) or max(map(abs, given)) > MAX_SYNTH_SIGMA:
            raise click.BadParameter(f"coefficients must be finite numbers within "
                                     f"+-{MAX_SYNTH_SIGMA:g} sigma", param_hint="--coefficients")
        if len(given) > model.n_components:
            raise click.BadParameter(f"{len(given)} values, but the model has "
                                     f"{model.n_components} components", param_hint="--coefficients")
        alpha = np.zeros(model.n_components)
        alpha[:len(given)] = given
    sensor = SensorModel(noise=not clean, quantise=not clean, holes=not clean)
    scan, truth = synthesize(model, rng=np.random.default_rng(seed), coefficients=alpha,
                             intrinsics=k, hair_mm=hair_mm, sensor=sensor, smile_mm=smile_mm)
    truth["seed"] = seed
    nose = truth["landmarks_px"].get("nose_tip")
    height, width = scan.shape
    if nose is not None and not (0 <= nose[0] < width and 0 <= nose[1] < height):
        raise PointfaceError(f"--intrinsics {intrinsics}: the face falls outside the {width}x{height} "
                             f"image (nose tip at pixel {nose[0]:.0f},{nose[1]:.0f}); put the "
                             "principal point inside it")
    with outputs:
        Image.fromarray(scan).save(outputs["output"])
        _write_json(outputs["truth"], truth)
        if k != KINECT_V1:
            _write_json(outputs["sidecar"], k.to_dict())
    p = truth["pose"]
    click.echo(f"wrote {output} and {truth_path}: {model.name}, rotation "
               f"({', '.join(f'{a:+.1f}' for a in p['rotation_deg'])}) deg, nose tip at "
               f"{truth['landmarks_px'].get('nose_tip', [0, 0])[0]:.0f},"
               f"{truth['landmarks_px'].get('nose_tip', [0, 0])[1]:.0f} px")


@cli.group(context_settings=CONTEXT)
def model():
    """Inspect morphable models."""


@model.command("info", context_settings=CONTEXT)
@click.argument("path", required=False, default="default")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def model_info(path, as_json):
    """Show a model's size, components, landmarks, regions and fingerprint.

    \b
    Examples:
      pointface model info                       the embedded default model
      pointface model info 01_MorphableModel.mat
      pointface model info ICT-FaceKit/FaceXModel --json
    """
    from .models import load_model

    info = load_model(path).summary()
    if as_json:
        click.echo(json.dumps(info, indent=2))
        return
    for key, value in info.items():
        if key == "corrections":  # one line each: what was found and corrected on loading
            for i, line in enumerate(value):
                click.echo(f"{key if i == 0 else '':22s} {line}")
        else:
            click.echo(f"{key:22s} {value}")


# ---- recognition --------------------------------------------------------------------------------

def _db_option(f):
    return click.option("--db", "db_path", type=click.Path(dir_okay=False, path_type=Path),
                        envvar="POINTFACE_DB", default=None,
                        help="Gallery database (default: POINTFACE_DB, else gallery.sqlite in the "
                             "user's data directory).")(f)


def _open_gallery(db_path, create=False, readonly=True):
    """readonly None: write only to cache a trained identifier, and only where allowed."""
    import os

    from .recognition import Gallery, default_path

    path = Path(db_path or default_path())
    if readonly is None:
        readonly = not (os.access(path, os.W_OK) and os.access(path.parent, os.W_OK))
    return Gallery(path, create=create, readonly=readonly)


def _acquisition(model_path, intrinsics, method, components, near, far, band, roi, median,
                 depth_scale, seed, identity=None):
    """The fitting options of enrol/identify; None leaves the gallery's own setting in force."""
    from .depth import THESIS_BAND_MM
    from .recognition.workflow import Acquisition

    if band == "fixed":
        near = THESIS_BAND_MM[0] if near is None else near
        far = THESIS_BAND_MM[1] if far is None else far
    return Acquisition(model_path=model_path, method=method, components=components, near_mm=near,
                       far_mm=far, roi=_parse_roi(roi), median_px=median, intrinsics=intrinsics,
                       depth_scale=depth_scale, seed=seed, identity=identity)


@cli.command(context_settings=CONTEXT)
@click.argument("person")
@click.argument("scans", nargs=-1, required=True, type=click.Path(path_type=Path))
@_db_option
@_model_option
@_fit_options
@click.option("--identity", type=click.Choice(["surface", "coefficients"]), default=None,
              help="What recognition compares: surface (default for a new gallery: the measured "
                   "face above the mouth, heights over the mean face in 10 mm cells) or "
                   "coefficients (the fitted shape coefficients, as in the thesis). Fixed by the "
                   "first enrolment.")
@click.option("--workers", type=click.IntRange(1, MAX_WORKERS), default=1, show_default=True,
              help="Fit scans in this many parallel processes.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def enrol(person, scans, db_path, model_path, intrinsics, method, components, near, far, band,
          roi, median, depth_scale, seed, identity, workers, quiet):
    """Fit each scan and store the fits under PERSON in the gallery.

    Enrolment is all or nothing for the scans that fit: a scan that cannot be read is skipped,
    a scan without a plausible face, or whose fit is ok but too noisy to enrol (a robust
    residual above 2.5 mm at 0.9 m; `fit` notes it), is refused (both named on stderr), the
    others are stored in one transaction. Nothing stored: exit 2 (unreadable) or 3 (refused).
    Enrolling the same file twice for a person changes nothing and says so; a file enrolled
    for another person is refused. The first
    enrolment fixes the gallery's model, method, components, band, intrinsics option and
    identity; later calls use them, and other values are refused (fits made otherwise would
    not compare). It ends with the head pitches the person's enrolled frames cover: identify
    notes probes pitched more than 10 deg beyond them, which are often rejected.

    \b
    Examples:
      pointface enrol alice scans/alice/*.png
      pointface enrol alice scans/alice/            every scan in it and its subfolders
      pointface enrol bob bob1.png bob2.png --db team.sqlite --workers 2
    """
    from .batch import expand_scans
    from .recognition.gallery import check_person_name, printable
    from .recognition.workflow import POSE_NOTE_DEG, enrol_files

    import os

    check_person_name(person)  # before a new gallery is created for no one
    if os.path.isfile(person):  # `pointface enrol scans/alice/*.png`: the name forgotten
        raise PointfaceError(f"{printable(person)}: is a file, not a person's name: PERSON comes "
                             "first (pointface enrol alice scans/alice/*.png)")
    scans = expand_scans(scans)  # folders and patterns as `fit` takes them
    if not scans:
        raise PointfaceError("no scans matched")
    if not any(os.path.isfile(p) for p in scans):  # nothing to enrol: do not create a gallery
        for p in scans:
            click.echo(f"pointface: skipped {p}: {'not a regular file' if os.path.exists(p) else 'file not found'}",
                       err=True)
        raise PointfaceError(f"no scan of {printable(person)} could be read; gallery unchanged")
    from .recognition import default_path
    from .recognition.workflow import check_first_enrolment

    acquisition = _acquisition(model_path, intrinsics, method, components, near, far, band, roi,
                               median, depth_scale, seed, identity)
    new_gallery = not Path(db_path or default_path()).exists()
    if new_gallery:  # bad settings or model: refused before the gallery file is created
        check_first_enrolment(acquisition)
    gallery = _open_gallery(db_path, create=True, readonly=False)
    bar = _bar(len(scans), f"enrol {printable(person)}", quiet)
    try:
        report = enrol_files(gallery, person, scans, acquisition, workers=workers,
                             on_done=(lambda _: bar.update(1)) if bar else None)
    finally:
        if bar:
            bar.close()
    for path, reason in report.skipped:
        _skipped(path, reason)
    for path, reason in report.refused:
        click.echo(f"pointface: refused {path}: {reason}", err=True)
    for path in report.duplicates:
        click.echo(f"{path}: already enrolled for {printable(person)}, nothing to do")
    if not report.added:
        if report.skipped or report.refused:  # something was asked and nothing could be stored
            # A new gallery stays, empty: removing it could remove one another process has
            # created and enrolled into meanwhile.
            click.echo(f"pointface: error: no scan of {printable(person)} could be enrolled; "
                       + ("the new gallery holds no one" if new_gallery else "gallery unchanged"),
                       err=True)
            sys.exit(EXIT_FIT_FAILED if report.refused else EXIT_BAD_INPUT)
        return
    covered = ""
    if report.pitch_range_deg:
        low, high = report.pitch_range_deg
        covered = (f"; the person's frames are pitched {low:+.0f} to {high:+.0f} deg (identify "
                   f"notes probes pitched more than {POSE_NOTE_DEG:.0f} deg beyond)")
    click.echo(f"enrolled {report.added} scan(s) of {printable(person)} in {gallery.path}{covered}")


@cli.command(context_settings=CONTEXT)
@click.argument("probes", nargs=-1, required=True, type=click.Path(path_type=Path))
@_db_option
@_model_option
@_fit_options
@click.option("--classifier", type=click.Choice(["whitened", "min-distance", "weighted",
                                                 "svm-linear", "svm-quadratic", "svm"]),
              default=None,
              help="Who is most similar: whitened (default: nearest mean in the space whitened by "
                   "the within-person scatter; best in `pointface evaluate`, see BENCHMARKS.md), "
                   "min-distance, weighted (thesis eq. 7.1), svm-linear, svm-quadratic, svm "
                   "(one-vs-all, polynomial kernel). Whether to accept is decided alike for all.")
@click.option("--threshold", type=float, default=None,
              help="Reject a best match whose evidence (the log-likelihood ratio of the person "
                   "against anyone in the population) is below this (default: calibrated on the "
                   "gallery to a 5 % false-rejection rate; 0: as likely the person as anyone).")
@click.option("--fuse", is_flag=True,
              help="The probes are frames of one person: answer once. The classifier judges "
                   "their quality-weighted mean identity, the gate their mean evidence; frames "
                   "without a plausible face are left out and named in the answer's notes.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Write a list with one object per answer ('-' for stdout).")
@click.option("--workers", type=click.IntRange(1, MAX_WORKERS), default=1, show_default=True,
              help="Fit probes in this many parallel processes.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def identify(probes, db_path, model_path, intrinsics, method, components, near, far, band, roi,
             median, depth_scale, seed, classifier, threshold, fuse, json_path, workers, quiet):
    """Identify each probe scan as an enrolled person, or as unknown.

    Each probe is fitted with the gallery's settings; its identity (the gallery's: the
    identity surface of the face above the mouth, or the shape coefficients; never the pose or
    the expression) is classified, and the best match is accepted only when the evidence for
    that person (near their enrolled fits, and unusual enough for anyone else) reaches the
    calibrated limit (open set: a stranger is answered "unknown"). One line per probe: the
    person (or unknown), the evidence and its limit, the distance to the person's enrolled
    fits (in within-person standard deviations), the runner-up; a note when the head is pitched
    more than 10 deg beyond every enrolled frame of the best match (such probes are often
    rejected; frames enrolled at that pose help, but also let strangers pass more often). A
    probe without a plausible face answers "no face", never a person;
    one that cannot be read is reported. The gallery is only read (a trained identifier is
    cached in it when the file is writable; a read-only gallery works as well).

    \b
    Exit status: 0 some probe answered; 2 bad input; 3 no probe had a plausible face.

    \b
    Examples:
      pointface identify probe.png
      pointface identify probes/*.png --classifier svm --json out.json
      pointface identify --fuse probe_frames/*.png
    """
    from .recognition.gallery import printable
    from .recognition.workflow import identify_files

    from .outputs import JSON, OutputPlan

    from .batch import expand_scans

    if threshold is not None and not math.isfinite(threshold):
        raise PointfaceError(f"--threshold {threshold}: must be a finite number")
    probes = expand_scans(probes)  # folders and patterns as `fit` takes them
    if not probes:
        raise PointfaceError("no scans matched")
    from .camera import sidecar_path

    outputs = OutputPlan(json=(json_path, JSON),
                         inputs=[*probes, *(sidecar_path(Path(p)) for p in probes)])
    gallery = _open_gallery(db_path, readonly=None)
    bar = _bar(len(probes), "identify", quiet)
    try:
        answers = identify_files(gallery, probes,
                                 _acquisition(model_path, intrinsics, method, components, near, far,
                                              band, roi, median, depth_scale, seed),
                                 classifier=classifier, threshold=threshold, fuse=fuse,
                                 workers=workers, on_done=(lambda _: bar.update(1)) if bar else None)
    finally:
        if bar:
            bar.close()
    to_stdout = json_path is not None and str(json_path) == "-"
    for answer in answers:
        if answer.status == "error":
            _skipped(answer.scan, answer.reasons[0])
        elif to_stdout:
            continue
        elif answer.match is None:
            click.echo(f"{answer.scan}: no face ({answer.reasons[0]})")
        else:
            m = answer.match
            who = printable(m.person) if m.person else f"unknown (best match {printable(m.best)})"
            runner = f", runner-up {printable(m.runner_up)}" if m.runner_up else ""
            click.echo(f"{answer.scan}: {who} (evidence {m.evidence:+.1f}, limit {m.threshold:+.1f}; "
                       f"distance {m.distance:.2f}{runner})")
            for note in answer.notes:
                click.echo(f"  note: {note}")
    readable = [a.to_dict() for a in answers if a.status != "error"]
    if json_path and readable:  # bad input only (every probe unreadable): no output file
        if to_stdout:
            from .fitting.result import finite

            click.echo(json.dumps(finite(readable), indent=2, allow_nan=False))
        else:
            with outputs:
                _write_json(outputs["json"], readable)
    if not any(a.match is not None for a in answers):  # nobody could be identified
        sys.exit(EXIT_FIT_FAILED if readable else EXIT_BAD_INPUT)


@cli.group(context_settings=CONTEXT)
def gallery():
    """List, inspect, remove and export enrolled people.

    \b
    Examples:
      pointface gallery list
      pointface gallery show alice
      pointface gallery remove alice
      pointface gallery export fits.csv
    """


@gallery.command("list", context_settings=CONTEXT)
@_db_option
@click.option("--json", "as_json", is_flag=True, help="Print as JSON.")
def gallery_list(db_path, as_json):
    """The enrolled people and how many scans each has.

    \b
    Examples:
      pointface gallery list
      pointface gallery list --db team.sqlite --json
    """
    from .recognition.gallery import printable

    g = _open_gallery(db_path)
    people = g.people()
    if as_json:
        click.echo(json.dumps({"gallery": str(g.path), "settings": g.settings(),
                               "people": [{"person": p, "scans": n} for p, n in people]}, indent=2))
        return
    s = g.settings()
    if s:
        click.echo(f"{g.path}: model {s['model_path']} ({s['model_fingerprint']}), {s.get('method')}, "
                   f"{s.get('components')} components, band {s.get('band', 'auto')}")
    for person, n in people:
        click.echo(f"{printable(person)}\t{n} scan(s)")
    if not people:
        click.echo("(no one enrolled)")


@gallery.command("show", context_settings=CONTEXT)
@click.argument("person")
@_db_option
@click.option("--json", "as_json", is_flag=True, help="Print as JSON.")
def gallery_show(person, db_path, as_json):
    """The scans of one person: file, fit quality and first coefficients.

    \b
    Examples:
      pointface gallery show alice
      pointface gallery show alice --json
    """
    from .recognition.gallery import printable

    rows = _open_gallery(db_path).scans(person)
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    for r in rows:
        coeffs = " ".join(f"{a:+.2f}" for a in r["coefficients"][:6])
        error = r["metrics"].get("rmse_mm")
        click.echo(f"{printable(r['path'])}  quality {r['quality']:.2f}  RMSE "
                   f"{error if error is None else f'{error:.2f}'} mm  {r['method']}  {coeffs} ...")


@gallery.command("remove", context_settings=CONTEXT)
@click.argument("person")
@_db_option
def gallery_remove(person, db_path):
    """Remove a person and all of their scans (the trained classifier is retrained on the
    next identify).

    \b
    Example:
      pointface gallery remove alice --db team.sqlite
    """
    from .recognition.gallery import printable

    g = _open_gallery(db_path, readonly=False)
    n = g.remove(person)
    click.echo(f"removed {printable(person)} ({n} scan(s)) from {g.path}")


@gallery.command("export", context_settings=CONTEXT)
@click.argument("output", type=click.Path(dir_okay=False, path_type=Path))
@_db_option
def gallery_export(output, db_path):
    """Write every enrolled scan as a CSV row: person, path, sha256, quality, method,
    fitted_at, rmse_mm, rotation_x_deg..rotation_z_deg, coefficients a1..aN, expression e1..eM
    and identity surface s1..sC. An empty gallery gives the header of the fixed columns;
    OUTPUT '-' writes the table to standard output.

    \b
    Example:
      pointface gallery export fits.csv
    """
    from .outputs import TABLE, OutputPlan

    outputs = OutputPlan(output=(output, TABLE))
    table = _open_gallery(db_path).to_frame()
    if str(output) == "-":  # for a pipe: the table alone on standard output
        try:
            click.echo(table.to_csv(index=False), nl=False)
        except OSError as exc:
            raise PointfaceError(f"standard output: could not write the table ({exc.strerror or exc})") from None
        return
    with outputs:
        table.to_csv(outputs["output"], index=False)
    click.echo(f"wrote {len(table)} scan(s) to {output}")


@cli.command(context_settings=CONTEXT)
@click.argument("folder", required=False, type=click.Path(file_okay=False, path_type=Path))
@_model_option
@click.option("--people", type=click.IntRange(2, 1000), default=9, show_default=True,
              help="Without FOLDER: this many synthetic people.")
@click.option("--scans", type=click.IntRange(0, 100), default=12, show_default=True,
              help="Without FOLDER: scans per synthetic person (0: 10-15 at random, as in the thesis).")
@click.option("--hair-mm", type=click.FloatRange(0, 60), default=0.0, show_default=True,
              help="Without FOLDER: hair on every second synthetic scan.")
@click.option("--enrolled", type=click.IntRange(1, 99), default=5, show_default=True,
              help="Frames enrolled per person (the first well-fitted ones); the rest are probes.")
@click.option("--method", type=click.Choice(["gauss-newton", "crs2", "isres", "mlsl", "anneal"]),
              default="gauss-newton", show_default=True, help="Fitting method.")
@click.option("--components", type=click.IntRange(1, 1000), default=None,
              help="Shape components (default 20 for gauss-newton, else 10).")
@click.option("--intrinsics", metavar="SPEC", default=None,
              help="Camera of FOLDER's scans that have no sidecar (default kinect-v1).")
@click.option("--seed", type=SEED, default=0, show_default=True, help="People, poses and noise.")
@click.option("--fits", "fits_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="A fit table (CSV): read it instead of fitting when it exists (refused when it "
                   "holds other scans than FOLDER's, or fits of another --method or --components; "
                   "without FOLDER, refused with --people, --scans, --seed or --hair-mm, which "
                   "it cannot honour), else write it.")
@click.option("--csv", "csv_prefix", type=click.Path(path_type=Path), default=None, metavar="PREFIX",
              help="Write PREFIX_summary.csv and PREFIX_scores.csv.")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the DET curves and a confusion matrix as a PNG.")
@click.option("--identity", type=click.Choice(["surface", "coefficients"]), default="surface",
              show_default=True,
              help="What is compared: the identity surface (the measured face above the mouth) "
                   "or the fitted shape coefficients (the thesis's).")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
@click.option("--workers", type=click.IntRange(1, MAX_WORKERS), default=1, show_default=True,
              help="Fit FOLDER's scans in this many parallel processes.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def evaluate(folder, model_path, people, scans, hair_mm, enrolled, method, components, intrinsics,
             seed, fits_path, csv_prefix, identity, plot, as_json, workers, quiet):
    """Run the thesis's recognition protocol on real or synthetic people.

    FOLDER holds one sub-folder per person with that person's scans in order
    (person/frame.png, with .intrinsics.json sidecars where the camera is not Kinect v1). Without
    FOLDER, PEOPLE synthetic people with SCANS Kinect v1 scans each are made (as `pointface
    synth` makes them). Every scan is fitted; then each person in turn is the stranger: the
    first ENROLLED well-fitted frames of everyone else (ok and clean enough to enrol, as
    `enrol` takes them) are enrolled, their other frames are identified, and all of the
    stranger's frames should be rejected. Per classifier: rank-1 (closed set), false
    rejections, strangers rejected (at the gate calibrated to 5 % false rejections), open-set
    accuracy and the detection-and-identification rate (DIR) at 1, 5 and 10 % false-positive
    identification rates.

    \b
    Examples:
      pointface evaluate data/people --enrolled 3 --fits fits.csv --plot det.png
      pointface evaluate --people 9 --scans 12
      pointface evaluate --model ICT-FaceKit/FaceXModel --hair-mm 8 --csv eval
    """
    from .dataset import fit_dataset, person_frames, read_fit_table, scans_unlike_folder
    from .evaluation import enrollable_rows, fit_people, open_set_protocol, other_models

    from .camera import sidecar_path
    from .outputs import FIGURE, TABLE, OutputPlan

    reuse = fits_path is not None and fits_path.exists()
    pairs = person_frames(folder) if folder else None
    read = [fits_path if reuse else None, *(p for _, scan in pairs or () for p in (scan, sidecar_path(scan)))]
    outputs = OutputPlan(plot=(plot, FIGURE), fits=(None if reuse else fits_path, TABLE),
                         summary=(f"{csv_prefix}_summary.csv" if csv_prefix else None, TABLE),
                         scores=(f"{csv_prefix}_scores.csv" if csv_prefix else None, TABLE),
                         inputs=read)
    from .models import load_model

    settings = _fit_settings(method, components, seed)
    model = load_model(model_path or "default")  # its population covariance goes to the gate
    if reuse:
        from .batch import resume_mismatch

        fits = read_fit_table(fits_path)
        others = other_models(fits, model)
        if others:
            raise PointfaceError(f"{fits_path}: fitted with another model ({', '.join(sorted(others))}) "
                                 f"than {model_path or 'default'} ({model.fingerprint}); pass its --model")
        if folder is not None:
            unlike = scans_unlike_folder(fits, folder)
            if unlike:
                raise PointfaceError(f"{fits_path}: {unlike}: name another --fits to fit {folder}")
        else:  # synthetic people: the table does not say how they were made, so nothing may ask
            given = [f"--{name.replace('_', '-')}" for name in ("people", "scans", "seed", "hair_mm")
                     if click.get_current_context().get_parameter_source(name).name != "DEFAULT"]
            if given:
                raise PointfaceError(f"{fits_path}: its fits are reused as they are, so "
                                     f"{', '.join(given)} would not apply: name another --fits to "
                                     "fit new synthetic people")
        chosen = {name for name in ("method", "components")
                  if click.get_current_context().get_parameter_source(name).name != "DEFAULT"}
        if chosen:  # settings the user asked for, which the table's fits must have
            mismatch = resume_mismatch(fits.to_dict("records"), settings, model, keys=chosen)
            if mismatch:
                raise PointfaceError(f"{fits_path}: {mismatch}")
    else:
        bar = _bar(len(pairs) if pairs else people * scans, "fit", quiet)
        try:
            if pairs:
                fits = fit_dataset(pairs, model_path or "default", settings, intrinsics_spec=intrinsics,
                                   workers=workers, on_done=(lambda _: bar.update(1)) if bar else None)
            else:
                fits = fit_people(model, people, scans, settings, seed=seed,
                                  hair_mm=hair_mm, progress=bar.update if bar else None)
        finally:
            if bar:
                bar.close()
    for row in fits[fits.status == "error"].itertuples():  # unreadable: named, not a "no face"
        _skipped(row.scan, row.reasons)
    summary, scores = open_set_protocol(fits, enrolled=enrolled, identity=identity, model=model)
    if summary.empty:
        raise PointfaceError("no person has a well-fitted frame to enrol; nothing to evaluate")
    if not summary.known_probes.any():
        most = int(fits[fits.status == "ok"].groupby("person").size().max())
        raise PointfaceError(f"--enrolled {enrolled} enrols every well-fitted frame (each person "
                             f"has at most {most}): nothing is left to probe; enrol fewer")
    if as_json:
        click.echo(json.dumps(json.loads(summary.to_json(orient="records")), indent=2))
    else:
        ok, unreadable = fits.status == "ok", int((fits.status == "error").sum())
        noisy = int((ok & ~enrollable_rows(fits)).sum())
        click.echo(f"{fits.person.nunique()} people, {len(fits)} scans, {int(ok.sum())} fitted "
                   f"({len(fits) - int(ok.sum()) - unreadable} without a plausible face, "
                   + (f"{unreadable} unreadable, " if unreadable else "")
                   + f"{noisy} too noisy to enrol and probed only); {enrolled} enrolled per person, "
                   "each person in turn the stranger")
        shown = summary.drop(columns=["folds", "no_face_frames"]).copy()
        for col in shown.columns:
            if col not in ("classifier", "known_probes", "stranger_probes"):
                shown[col] = (100 * shown[col]).map(lambda v: f"{v:.1f} %")
        click.echo(shown.to_string(index=False))
    with outputs:
        if "fits" in outputs:
            fits.to_csv(outputs["fits"], index=False)
        if "summary" in outputs:
            summary.to_csv(outputs["summary"], index=False)
            scores.to_csv(outputs["scores"], index=False)
        if "plot" in outputs:
            from .plots import recognition_figure

            from .recognition import DEFAULT_CLASSIFIER

            # the default unless another names more right (a stable sort: ties keep it first)
            order = summary.assign(default=summary.classifier != DEFAULT_CLASSIFIER)
            best = order.sort_values(["rank1", "default"], ascending=[False, True]).classifier.iloc[0]
            recognition_figure(scores, best, outputs["plot"])


def _skipped(path, reason: str) -> None:
    """The line for a scan that could not be read (the reason may name the file already)."""
    said = reason if str(reason).startswith(f"{path}:") else f"{path}: {reason}"
    click.echo(f"pointface: skipped {said}", err=True)


def main():
    cli(prog_name="pointface")


if __name__ == "__main__":
    main()
