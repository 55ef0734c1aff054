"""The `pointface` command line: parse, call the library, format. No algorithms live here.

Heavy libraries (Open3D, scipy, scikit-learn) are imported inside the commands that need them,
so that `pointface --help` answers at once.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import click

from . import __version__
from .errors import PointfaceError

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


class PointfaceGroup(click.Group):
    """Turns a PointfaceError anywhere below into one line on stderr and exit status 2."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except PointfaceError as exc:
            click.echo(f"pointface: error: {exc}", err=True)
            ctx.exit(2)


# ---- options shared by fit, enrol and identify ------------------------------------------------

def _model_option(f):
    return click.option("--model", "model_path", metavar="PATH", default=None,
                        help="Morphable model: BFM 2009 01_MorphableModel.mat, BFM 2017/2019 .h5, "
                             "an ICT-FaceKit FaceXModel/ folder, or 'default' (the embedded "
                             "synthetic model).")(f)


def _fit_options(f):
    from .fitting.result import METHODS  # light module: no heavy imports

    options = [
        click.option("--intrinsics", metavar="SPEC", default=None,
                     help="kinect-v1 (default), kinect-v2, FX,FY,CX,CY or a JSON file with fx, fy, "
                          "cx, cy. A scan.intrinsics.json beside scan.png is used automatically."),
        click.option("--method", type=click.Choice(METHODS), default=None,
                     help="gauss-newton: dense least squares (default, fastest and most accurate); "
                          "crs2, isres, mlsl: nlopt global searches; anneal: simulated annealing. "
                          "The searches end with a COBYLA polish."),
        click.option("--components", type=click.IntRange(0, 1000), default=None,
                     help="Shape components to fit, the first N (default 10 for the searches, "
                          "20 for gauss-newton)."),
        click.option("--near", type=float, default=None, metavar="MM",
                     help="Near end of the depth band (default 700 mm, as in the thesis)."),
        click.option("--far", type=float, default=None, metavar="MM",
                     help="Far end of the depth band (default 800 mm)."),
        click.option("--band", type=click.Choice(["fixed", "auto"]), default="fixed",
                     help="auto: place the band around the nearest surface instead."),
        click.option("--roi", metavar="X,Y,W,H", default=None,
                     help="Face rectangle in pixels, like MATLAB's imcrop (default: automatic, "
                          "a sphere around the nose tip)."),
        click.option("--median", type=click.IntRange(0, 15), default=0, metavar="PX",
                     help="Median-filter the depth with this window (0 = off)."),
        click.option("--seed", type=int, default=0, help="Seed of the search methods."),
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


def _preprocessing(near, far, band, roi, median):
    from .depth import Preprocessing

    if band == "auto":
        return Preprocessing(near_mm=near, far_mm=far, roi=_parse_roi(roi), median_px=median)
    return Preprocessing(near_mm=700.0 if near is None else near, far_mm=800.0 if far is None else far,
                         roi=_parse_roi(roi), median_px=median)


def _fit_settings(method, components, seed, **extra):
    from .fitting import DEFAULT_METHOD, FitOptions

    method = method or DEFAULT_METHOD
    if components is None:
        components = 20 if method == "gauss-newton" else 10
    return FitOptions(method=method, components=components, seed=seed, **extra)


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


def _write_json(path, data) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


def _check_writable(*paths):
    for p in paths:
        if p is not None and not Path(p).resolve().parent.is_dir():
            from .errors import InputError
            raise InputError(f"{p}: the folder to write into does not exist")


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

    Depth maps are 16-bit PNG in mm (0 = no data), .npy or MATLAB .mat arrays. Every command
    answers --help. Bad input ends with one line on stderr and exit status 2.
    """


@cli.command(context_settings=CONTEXT)
@click.argument("scan", type=click.Path(dir_okay=False, path_type=Path))
@_model_option
@_fit_options
@click.option("--expression", is_flag=True,
              help="Also fit expression coefficients (models that have them; gauss-newton).")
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
@click.option("-q", "--quiet", is_flag=True, help="No progress bars and no summary.")
def fit(scan, model_path, intrinsics, method, components, near, far, band, roi, median, seed,
        expression, landmarks, landmark_weight, evaluations, json_path, mesh, plot, quiet):
    """Fit the morphable model to one depth map.

    The scan is cropped to the depth band and the face (or --roi), the cropped mean face is
    aligned to its point cloud by ICP, then pose and shape are optimised by --method. The
    summary gives the pose, the first coefficients and the thesis's errors: the relative
    error per pixel (delta_r, % of the band's depth range), the mean absolute and RMS depth
    error in mm.

    \b
    Examples:
      pointface fit scan.png
      pointface fit scan.png --model 01_MorphableModel.mat --components 10 \\
          --json fit.json --mesh fit.ply --plot fit.png
      pointface fit scan.npy --method crs2 --seed 3 --intrinsics 525,525,319.5,239.5
    """
    import time

    start = time.perf_counter()
    from .camera import resolve_intrinsics
    from .models import load_model
    from .pipeline import fit_file, load_landmarks

    _check_writable(json_path if str(json_path) != "-" else None, mesh, plot)
    k = resolve_intrinsics(intrinsics, scan)
    model = load_model(model_path)
    points = load_landmarks(landmarks) if landmarks else None
    settings = _fit_settings(method, components, seed, expression=expression,
                             evaluations_per_phase=evaluations, landmarks_px=points,
                             landmark_weight=landmark_weight)
    progress = Progress(quiet)
    try:
        result, face = fit_file(scan, model, settings, intrinsics=k,
                                preprocessing=_preprocessing(near, far, band, roi, median),
                                progress=progress)
    finally:
        progress.close()
    from dataclasses import replace

    result = replace(result, timings={**result.timings, "total_s": time.perf_counter() - start})
    data = result.to_dict()
    if mesh:
        from .fitting import fitted_mesh
        from .mesh import write_ply

        write_ply(mesh, *fitted_mesh(result, model))
    if plot:
        from .fitting import fitted_depth
        from .plots import fit_figure

        m = result.metrics
        fit_figure(face.depth_mm, fitted_depth(face, model, result), plot,
                   title=f"{Path(scan).name}: {result.method}, delta_r "
                         f"{m['relative_error_percent']:.2f} %, RMSE {m['rmse_mm']:.2f} mm")
    if json_path:
        if str(json_path) == "-":
            click.echo(json.dumps(data, indent=2))
            return
        _write_json(json_path, data)
    if not quiet:
        _print_fit(result)


def _print_fit(result):
    m, p = result.metrics, result.pose
    rot = ", ".join(f"{a:+.1f}" for a in p.rotation_deg)
    tr = ", ".join(f"{t:.1f}" for t in p.translation_mm)
    coeffs = " ".join(f"{a:+.2f}" for a in result.shape_coefficients[:10])
    more = " ..." if len(result.shape_coefficients) > 10 else ""
    click.echo(f"scan        {result.scan}")
    click.echo(f"model       {result.model_name} ({result.model_fingerprint})")
    click.echo(f"method      {result.method}, {len(result.shape_coefficients)} components, "
               f"fit {result.timings['fit_s']:.2f} s (total {result.timings.get('total_s', 0):.2f} s)")
    click.echo(f"pose        rotation ({rot}) deg, translation ({tr}) mm, scale {p.scale:.3f}")
    click.echo(f"shape       {coeffs}{more}")
    click.echo(f"error       delta_r {m['relative_error_percent']:.2f} % (mean face "
               f"{result.initial_metrics['relative_error_percent']:.2f} %), mean |d| "
               f"{m['mean_abs_mm']:.2f} mm, RMSE {m['rmse_mm']:.2f} mm, coverage "
               f"{100 * m['coverage']:.0f} % of {m['pixels']} pixels")
    if "landmark_error_mm" in m:
        click.echo(f"landmarks   mean distance {m['landmark_error_mm']:.2f} mm")


@cli.command(context_settings=CONTEXT)
@click.argument("output", type=click.Path(dir_okay=False, path_type=Path))
@_model_option
@click.option("--seed", type=int, default=0, show_default=True, help="Random face and pose.")
@click.option("--coefficients", metavar="A1,A2,...", default=None,
              help="Shape coefficients in sigmas (the rest are 0) instead of a random face.")
@click.option("--hair-mm", type=click.FloatRange(0, 60), default=0.0, show_default=True,
              help="Hair over the forehead and crown, this thick.")
@click.option("--clean", is_flag=True, help="No noise, quantisation or holes (the true depth).")
@click.option("--intrinsics", metavar="SPEC", default=None,
              help="Camera (default kinect-v1); anything else is written as OUTPUT's sidecar "
                   "<name>.intrinsics.json so that fit picks it up.")
def synth(output, model_path, seed, coefficients, hair_mm, clean, intrinsics):
    """Simulate a Kinect v1 scan of a random (or given) face in a random pose.

    Writes OUTPUT as a 16-bit PNG (mm, 0 = no data) and <name>.truth.json beside it with the
    true coefficients, pose, landmark pixels and model fingerprint. The sensor model: axial
    noise growing with depth and incidence (Nguyen et al. 2012), 1/8-pixel disparity
    quantisation, holes at depth edges, grazing angles and random dark patches.

    \b
    Examples:
      pointface synth out.png --seed 7
      pointface synth hairy.png --seed 3 --hair-mm 10
      pointface synth known.png --coefficients 2,-1,0.5 --clean
    """
    import numpy as np
    from PIL import Image

    from .camera import KINECT_V1, parse_intrinsics, sidecar_path
    from .errors import InputError
    from .models import load_model
    from .synth import SensorModel, synthesize

    if output.suffix.lower() != ".png":
        raise InputError(f"{output}: synth writes 16-bit PNG; give a .png name")
    _check_writable(output)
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
        alpha = np.zeros(model.n_components)
        alpha[:len(given)] = given[:model.n_components]
    sensor = SensorModel(noise=not clean, quantise=not clean, holes=not clean)
    scan, truth = synthesize(model, rng=np.random.default_rng(seed), coefficients=alpha,
                             intrinsics=k, hair_mm=hair_mm, sensor=sensor)
    truth["seed"] = seed
    truth_path = output.with_name(output.stem + ".truth.json")
    tmp = output.with_name(output.stem + ".part.png")
    Image.fromarray(scan).save(tmp)
    tmp.replace(output)
    _write_json(truth_path, truth)
    if k != KINECT_V1:
        _write_json(sidecar_path(output), k.to_dict())
    p = truth["pose"]
    click.echo(f"wrote {output} and {truth_path.name}: {model.name}, rotation "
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
        click.echo(f"{key:22s} {value}")


def main():
    cli(prog_name="pointface")


if __name__ == "__main__":
    main()
