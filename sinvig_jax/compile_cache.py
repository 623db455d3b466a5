"""JAX's persistent compilation cache, shared by the trainer, the agent and the server."""

from __future__ import annotations

import os

import jax


def enable_compile_cache(path: str) -> str:
    """Turns on JAX's persistent compilation cache in `path` (train.compile_cache), unless the process
    already has one (JAX_COMPILATION_CACHE_DIR or jax.config): a resumed run, the next self-evolution
    round or a sweep's next arm loads the train and eval programs it compiled before instead of
    compiling them again (~25 s each per batch shape at tabletop_tiny). Returns the directory in use."""
    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    path = os.path.expanduser(path)
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path
