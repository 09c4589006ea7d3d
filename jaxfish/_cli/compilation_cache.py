"""JAX's persistent compilation cache for the command line."""

from __future__ import annotations

import os
import pathlib

import jax


def cache_dir() -> pathlib.Path:
    """`$JAXFISH_CACHE_DIR`, else `$XDG_CACHE_HOME/jaxfish/jax` (default `~/.cache`)."""
    if "JAXFISH_CACHE_DIR" in os.environ:
        return pathlib.Path(os.environ["JAXFISH_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    return pathlib.Path(base) / "jaxfish" / "jax"


def enable_compilation_cache(path: pathlib.Path | None = None) -> pathlib.Path:
    """Store compiled programs on disk, so that a repeated command skips XLA compilation.

    Raises `OSError` naming the directory if it cannot be created."""
    path = cache_dir() if path is None else pathlib.Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OSError(f"cannot create the cache directory {path}: {err.strerror}") from err
    jax.config.update("jax_compilation_cache_dir", str(path))
    # Cache everything: our solves compile in seconds but are re-run in fresh processes.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path
