import sys

from cio_jax.cli import main

sys.exit(main())
