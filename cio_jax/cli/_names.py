"""The library's names that the parsers show, as constants here so that building the
parser imports no library package (each loads JAX).  ``tests/test_cli.py`` checks each
against the library's own (``cio_jax.sim.FAMILIES`` ...), so that they cannot drift."""

from __future__ import annotations

#: ``cio_jax.sim.scenarios.FAMILIES``: the scenario families of ``cio simulate --scenario``
FAMILIES = ("wall", "rolling-wall", "rolling-box", "free-flight", "corridor", "maze", "table2", "table3",
            "paper-maze", "tunnel", "random-maze")
#: ``cio_jax.io.DEFAULT_MAPPINGS``: the default mapping of each ``cio import`` format
DEFAULT_MAPPINGS = {"ulog": "px4_ulog", "rosbag": "ros_imu", "csv": "flight_csv", "blackbox": "betaflight_blackbox"}
#: ``cio_jax.model.BUILTIN``: the shipped vehicle configs ``--vehicle NAME`` takes
BUILTIN = ("rollocopter", "crazyflie21", "px4_450")
#: ``cio_jax.tuning.INS_FORMAT``: the format of ``cio tune --estimator ins``'s JSON (``cio evaluate --params``)
INS_FORMAT = "cio_jax.tuned-ins/1"
