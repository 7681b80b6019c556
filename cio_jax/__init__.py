"""cio_jax: Contact Inertial Odometry in JAX.

Data flows one way, and the subpackages follow it:

    scenario -> sim (ground truth) -> sensors -> observers -> detection
             -> contact -> ekf -> metrics -> reports (cli)

``model`` holds the vehicle (parameters, thrust, mixer, multibody dynamics, MJCF),
``io`` the flight-log schema shared by simulated and logged flights,
``quantization`` the encoder-noise theory.  ``cio_jax.sysid`` and
``cio_jax.sweeps`` (top-level folders ``sysid/`` and ``sweeps/``) build on them.

Nothing here is jit-compiled at import and no global JAX flag is set: entry
points (CLI, sweeps, sysid, tests) decide jit and precision.
"""

__version__ = "0.1.0"
