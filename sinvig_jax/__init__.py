"""sinvig_jax: SInViG (self-evolving interactive visual grounding) in JAX / Flax."""

import logging

_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def setup_cli_logging(level: int = logging.INFO) -> None:
    """Command-line entry points: this project's loggers at `level`, everything else at WARNING.

    `logging.basicConfig` alone is a no-op here: importing orbax (absl) already gives the root logger a
    handler, and its WARNING level hid every INFO line (mesh, resume, compile times).
    """
    root = logging.getLogger()
    # Replace only plain stream handlers (a library's basicConfig); keep any other (e.g. pytest's capture).
    if all(type(h) is logging.StreamHandler for h in root.handlers):
        logging.basicConfig(level=logging.WARNING, format=_FORMAT, force=True)
    for name in ("sinvig_jax", "data_pipelines", "configs", "__main__"):
        logging.getLogger(name).setLevel(level)
