"""Error types.  Every user-facing error derives from ``CioError`` (a ValueError):
its message names the field or key and what was expected.  The CLI prints these
without a traceback; any other exception is a bug and keeps its traceback."""


class CioError(ValueError):
    """Base class of user-facing input errors."""


class ConfigError(CioError):
    """A vehicle, scenario or sensor configuration is invalid."""


class SchemaError(CioError):
    """A flight log does not follow the schema (names the HDF5 field)."""


class CLIError(CioError):
    """Bad command-line usage."""
