"""Flight logs: the HDF5 schema ``cio_jax.flightlog`` v1 (docs/schema.md) and importers.

Public API::

    FlightLog, Truth                       in-memory containers (numpy arrays)
    validate(log)                          -> log, or SchemaError naming the field
    require(log, *what, purpose=None)      SchemaError naming what a consumer misses
    write_log(path, log)                   atomic write
    read_log(path, episodes=None)          read + validate (optionally some episodes)
    iter_log(path, chunk_episodes=256)     read a large file in chunks
    LogWriter(path, ...)                   streaming writer (context manager, .append)
    concat(logs), log_info(path)
    FIELDS, TRUTH_FIELDS, REFERENCE_FIELDS the schema table
    Reference                              a reference trajectory (mocap or an estimate)

Importers (mapping configs: docs/sysid.md, examples in data/mappings/)::

    import_ulog(path, mapping), import_rosbag(path, mapping), import_csv(path, mapping),
    import_blackbox(path, mapping=None, log_index=1)
    import_mapping(format, mapping=None, vehicle=None, rate_hz=None)   the mapping with overrides
    import_log(format, path, mapping), import_summary(log, out)         what `cio import` runs
    load_mapping(path, format=None), parse_mapping(dict, ...), builtin_mapping(name)
    LogImportError

Checks shared with other packages: ``check_holes(log)`` (holes in /time),
``ulog_truncation(path)``, ``read_csv_columns(path)``.
"""

from cio_jax.errors import LogImportError, SchemaError
from cio_jax.io._blackbox import import_blackbox
from cio_jax.io._csv import import_csv, read_csv_columns
from cio_jax.io._fields import (
    ALL_FIELDS,
    FIELDS,
    REFERENCE_FIELDS,
    REFERENCE_SOURCES,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    TRUTH_FIELDS,
    Field,
)
from cio_jax.io._h5read import iter_log, log_info, read_log
from cio_jax.io._h5write import LogWriter, write_log
from cio_jax.io._import import DEFAULT_MAPPINGS, import_log, import_mapping, import_summary
from cio_jax.io._integrity import ULOG_MAGIC, ulog_truncation
from cio_jax.io._mapping import ImportMapping, builtin_mapping, load_mapping, parse_mapping
from cio_jax.io._resample import convert_attitude
from cio_jax.io._rosbag import import_rosbag
from cio_jax.io._schema import FlightLog, Reference, Truth, concat, get_field, require
from cio_jax.io._timing import check_holes
from cio_jax.io._ulog import import_ulog
from cio_jax.io._validate import validate

__all__ = [
    "ALL_FIELDS", "FIELDS", "TRUTH_FIELDS", "SCHEMA_NAME", "SCHEMA_VERSION", "Field",
    "FlightLog", "Truth", "Reference", "REFERENCE_FIELDS", "REFERENCE_SOURCES", "SchemaError", "LogWriter", "concat",
    "get_field", "iter_log", "log_info", "read_log", "require", "validate", "write_log",
    "ImportMapping", "LogImportError", "builtin_mapping", "convert_attitude", "import_blackbox", "import_csv",
    "import_rosbag", "import_ulog", "load_mapping", "parse_mapping",
    "ULOG_MAGIC", "check_holes", "read_csv_columns", "ulog_truncation",
    "DEFAULT_MAPPINGS", "import_log", "import_mapping", "import_summary",
]
