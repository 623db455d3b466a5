"""`python -m sinvig_jax.serve`: see sinvig_jax/serve/server.py."""

import sys

from sinvig_jax.serve.server import main

if __name__ == "__main__":  # not when a worker process (spawn) imports it
    sys.exit(main())
