"""JAX's persistent compilation cache, in a user cache folder: a second run in a fresh process does not pay the
compilations again.

`import jaxmotion` enables it (`enable_compilation_cache()`) unless the environment variable
`JAXMOTION_NO_CACHE` is set to anything but `""` or `"0"`, or JAX's own `jax_compilation_cache_dir` is already
set (the caller's cache is left alone). The folder is `$JAXMOTION_CACHE_DIR`, else
`$XDG_CACHE_HOME/jaxmotion/jax`, else `~/.cache/jaxmotion/jax`. `disable_compilation_cache()` switches it off
in the running process. The cache is JAX's: entries are keyed by the program, the JAX and XLA versions, the
devices and the configuration (x64 included), so a stale or foreign entry is never used.
"""

import os
import pathlib
import warnings

import jax

NO_CACHE_ENV_VAR = "JAXMOTION_NO_CACHE"
CACHE_DIR_ENV_VAR = "JAXMOTION_CACHE_DIR"
# Compilations at least this long (seconds) are written. JAX's default, 1 s, skips most of the toolkit's: its
# kernels compile in 0.1-1 s each on a CPU, and a run pays dozens of them.
MIN_COMPILE_SECONDS = 0.1


def cache_dir() -> pathlib.Path:
    """The folder `enable_compilation_cache()` uses by default (see the module notes)."""
    if os.environ.get(CACHE_DIR_ENV_VAR):
        return pathlib.Path(os.environ[CACHE_DIR_ENV_VAR]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "jaxmotion" / "jax"


def enable_compilation_cache(path: str | os.PathLike | None = None) -> pathlib.Path:
    """Write compiled programs to a persistent cache and read them back in later processes.

    Sets JAX's `jax_compilation_cache_dir` (process-wide: it caches the caller's own programs too) and
    `jax_persistent_cache_min_compile_time_secs` to `MIN_COMPILE_SECONDS`.

    **Arguments:**

    - `path`: the cache folder (created if missing); default `cache_dir()`.

    **Returns:**

    The folder.
    """
    folder = pathlib.Path(path).expanduser() if path is not None else cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return folder


def disable_compilation_cache() -> None:
    """Switch the persistent compilation cache off for the rest of this process (nothing is deleted)."""
    jax.config.update("jax_enable_compilation_cache", False)


def _switched_off() -> bool:
    return os.environ.get(NO_CACHE_ENV_VAR, "") not in ("", "0")


def enable_at_import() -> None:
    """What `import jaxmotion` does: enable the cache unless switched off or already configured. A folder
    that cannot be created leaves the cache off with a warning (an import must not fail for want of a writable
    home)."""
    if _switched_off() or jax.config.jax_compilation_cache_dir is not None:
        return
    try:
        enable_compilation_cache()
    except OSError as error:
        warnings.warn(
            f"jaxmotion: no persistent compilation cache ({error}); set {CACHE_DIR_ENV_VAR} to a writable folder "
            f"or {NO_CACHE_ENV_VAR}=1",
            stacklevel=2,
        )
