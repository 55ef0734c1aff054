"""The one small hierarchy of errors pointface raises; the CLI turns each into one line and exit 2."""


class PointfaceError(Exception):
    """Base of every error the library raises on purpose."""


class InputError(PointfaceError):
    """A scan, an intrinsics file, a landmark file or an option value is unusable."""


class ModelError(PointfaceError):
    """A morphable-model file is missing, malformed or not of a known layout."""


class FitError(PointfaceError):
    """A fit could not be carried out on otherwise valid input (e.g. no face found)."""


class GalleryError(PointfaceError):
    """The gallery database is corrupt, empty, or does not match the request."""
