"""Error types.  Every user-facing error derives from ``CioError`` (a ValueError):
its message names the field or key and what was expected.  The CLI prints these
without a traceback; any other exception is a bug and keeps its traceback.

An error about one option of a library call carries that option's name::

    raise ConfigError("expected one of 'nll', 'rmse'", field="loss")

``str(e)`` is then ``"loss: expected one of 'nll', 'rmse'"``; ``e.field`` is
``"loss"`` and ``e.detail`` the text after it.  The library never names a
command-line flag: the CLI maps ``field`` to its own flag (``--loss``) when it
prints the error (``cio_jax.cli._fields``)."""

from __future__ import annotations


def _rebuild(cls, detail, field):
    return cls(detail, field=field)


class CioError(ValueError):
    """Base class of user-facing input errors.

    Args:
        detail: what is wrong and what was expected.
        field: the name of the offending option or key, when there is one; it
            prefixes the message (``"field: detail"``).
    """

    def __init__(self, detail: str = "", *, field: str | None = None):
        self.detail = str(detail)
        self.field = field
        super().__init__(f"{field}: {detail}" if field else detail)

    def __reduce__(self):  # picklable across processes (Dask, multiprocessing)
        return (_rebuild, (type(self), self.detail, self.field))


class ConfigError(CioError):
    """A vehicle, scenario, sensor or option configuration is invalid."""


class SchemaError(CioError):
    """A flight log does not follow the schema (names the HDF5 field)."""


class LogImportError(CioError):
    """A source log cannot be imported (names the topic, field or column)."""


class WriteError(CioError):
    """Writing an output file failed for an OS reason (names the file)."""


class CLIError(CioError):
    """Bad command-line usage."""
