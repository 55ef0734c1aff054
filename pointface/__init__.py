"""pointface: fit a 3-D morphable face model to depth maps and recognise people by shape.

The public API is imported lazily, so that `import pointface` (and `pointface --help`) stays fast:

    from pointface import load_depth, preprocess, load_model, fit, FitOptions
"""
__version__ = "0.1.0"

_API = {
    "Intrinsics": "camera", "KINECT_V1": "camera", "KINECT_V2": "camera",
    "DepthMap": "depth", "load_depth": "depth", "preprocess": "depth", "Preprocessing": "depth",
    "check_depth_map": "depth",
    "MorphableModel": "models", "load_model": "models",
    "Pose": "pose",
    "fit": "fitting", "FitOptions": "fitting", "FitResult": "fitting", "fitted_mesh": "fitting",
    "synthesize": "synth",
    "PointfaceError": "errors", "InputError": "errors", "ModelError": "errors",
    "GalleryError": "errors", "FitError": "errors",
}
__all__ = sorted(_API)


def __getattr__(name):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(f".{_API[name]}", __name__), name)
    raise AttributeError(f"module 'pointface' has no attribute {name!r}")
