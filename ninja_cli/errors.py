"""Expected failures, each with a message that tells the user what to change.

The CLI turns a `NinjaError` into one line on stderr and exit code 2; anything else is a
bug and keeps its traceback.
"""


class NinjaError(Exception):
    """Base of every error a user can cause and fix."""


class StoreError(NinjaError):
    """The data directory is missing, locked oddly, or not a roboninja store."""


class RefError(NinjaError):
    """A dataset reference (`kind@vN`, `kind@latest`, `kind@<hash>`) names nothing."""


class SchemaError(NinjaError):
    """A dataset does not follow the schema its kind requires (foreign, older or broken)."""


class CorruptDataError(NinjaError):
    """Stored bytes do not match what was committed."""


class InputFileError(NinjaError):
    """A user-supplied file cannot be read or describes an invalid object."""


class CoreGeometryError(NinjaError):
    """A core contour is not a usable core: not simple, outside the block, in the knife's way."""


class ConfigError(NinjaError):
    """An option value is out of range."""
