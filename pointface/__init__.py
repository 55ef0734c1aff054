"""pointface: fit a 3-D morphable face model to depth maps and recognise people by shape.

The public API is imported lazily, so that `import pointface` (and `pointface --help`) stays fast:

    from pointface import load_depth, preprocess, load_model, fit, FitOptions

`dir(pointface)` lists it: depth maps and point clouds in (load_depth, from_open3d), models
(load_model), fitting (fit, fit_file, fit_many, fitted_triangle_mesh), tables of many fits
(fit_dataset, fit_to_table, read_fit_table), recognition (Gallery, enrol_files, identify_files,
Identifier, open_set_protocol) and figures that return matplotlib Figures (fit_figure,
recognition_figure).
"""
__version__ = "0.2.0"

_API = {
    "Intrinsics": "camera", "KINECT_V1": "camera", "KINECT_V2": "camera",
    "DepthMap": "depth", "load_depth": "depth", "preprocess": "depth", "Preprocessing": "depth",
    "check_depth_map": "depth",
    "MorphableModel": "models", "load_model": "models",
    "Pose": "pose",
    "fit": "fitting", "fit_scan": "fitting", "FitOptions": "fitting", "FitResult": "fitting",
    "fitted_mesh": "fitting", "fitted_triangle_mesh": "fitting", "fitted_depth": "fitting",
    "fit_file": "pipeline", "fit_many": "pipeline", "load_landmarks": "pipeline",
    "from_open3d": "pointcloud",
    "person_frames": "dataset", "fit_dataset": "dataset", "fit_row": "dataset", "to_frame": "dataset",
    "read_fit_table": "dataset", "fit_to_table": "batch",
    "Gallery": "recognition", "Identifier": "recognition",
    "enrol_files": "recognition.workflow", "identify_files": "recognition.workflow",
    "Acquisition": "recognition.workflow",
    "open_set_protocol": "evaluation", "shape_rmse": "evaluation",
    "fit_figure": "plots", "recognition_figure": "plots",
    "synthesize": "synth",
    "PointfaceError": "errors", "InputError": "errors", "ModelError": "errors",
    "GalleryError": "errors", "FitError": "errors", "FitFailed": "errors",
}
__all__ = sorted(_API)


def __dir__():
    return sorted(set(globals()) | set(__all__))


def __getattr__(name):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(f".{_API[name]}", __name__), name)
    raise AttributeError(f"module 'pointface' has no attribute {name!r}")
