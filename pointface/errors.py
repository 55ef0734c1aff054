"""The one small hierarchy of errors pointface raises; the CLI turns each into one line and exit 2."""


class PointfaceError(Exception):
    """Base of every error the library raises on purpose."""


class InputError(PointfaceError):
    """A scan, an intrinsics file, a landmark file or an option value is unusable."""


class ReferencePointError(InputError):
    """A reference point (--landmarks) that cannot be used on its scan."""


class ModelError(PointfaceError):
    """A morphable-model file is missing, malformed or not of a known layout."""


class FitError(PointfaceError):
    """A fit could not be carried out on otherwise valid input."""


class FitFailed(FitError):
    """The scan was read, but no face was found or no plausible fit: not bad input, so the CLI
    exits with EXIT_FIT_FAILED (3), not 2. `FitResult.raise_for_status()` raises it."""


EXIT_BAD_INPUT = 2
EXIT_FIT_FAILED = 3


class GalleryError(PointfaceError):
    """The gallery database is corrupt, empty, or does not match the request."""
