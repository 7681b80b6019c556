"""cio_jax: Contact Inertial Odometry in JAX.

Data flows one way:

    scenario -> sim (ground truth) -> sensors -> observers -> detection
             -> contact -> ekf -> scores

and the subpackages import in layers, each only from the layers below it
(docs/architecture.md; checked by ``tools/lint_imports.py``):

    cli
    navigation | tuning | sweeps
    pipeline
    ekf | sim | sysid | detection
    io | contact | observers
    sensors | model | quantization
    metrics
    files | geometry | jsonio
    errors

``model`` holds the vehicle (parameters, thrust, mixer, multibody dynamics, MJCF),
``io`` the flight-log schema shared by simulated and logged flights,
``quantization`` the encoder-noise theory, ``pipeline`` the stages composed
(``detect_log``, ``evaluate_log``).  ``cio_jax.sysid`` and ``cio_jax.sweeps``
(top-level folders ``sysid/`` and ``sweeps/``) install inside the package.

Nothing here is jit-compiled at import and no global JAX flag is set (``use_cpu_cores``
sets one on request): stages never jit; drivers do (the CLI, the sweeps engine, the navigation loop, the tuning driver,
the benchmarks), and entry points decide precision.
"""

__version__ = "0.1.0"


def use_cpu_cores() -> int | None:
    """One JAX CPU device per core, so that the batched filters (``ekf.run_batch``,
    ``ekf.run_ins_batch``) split their episodes across the cores; call it before the
    first JAX computation (``cio`` does).  Returns the device count set, or None when
    nothing changed (``cio_jax._devices``)."""
    from cio_jax._devices import use_cpu_cores as _use

    return _use()
