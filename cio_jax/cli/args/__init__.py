"""The parsers of the ``cio`` subcommands, one module each: ``register(subparsers)``
adds the subcommand's options (built from ``cio_jax.cli._adders``, ``_numbers``,
``_inputs``, ``_outputs``) and sets ``func`` to a ``cio_jax.cli._parser.Command``
naming the command module.  These modules import no library package and no numpy:
``cio --help`` and a usage error answer without loading JAX (``tests/test_cli.py``
checks it in a fresh process)."""
