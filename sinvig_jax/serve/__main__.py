"""`python -m sinvig_jax.serve`: see sinvig_jax/serve/server.py."""

import sys

from sinvig_jax.serve.server import main

sys.exit(main())
