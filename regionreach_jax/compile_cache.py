"""JAX's persistent compilation cache, on by default for the command line and sweep workers.

Every process compiles its programs afresh (a sweep chunk 7-11 s, a ``simulate`` run about
4 s here); with the cache a repeated compile is a read from disk. JAX keys each entry by
the program, the compile options, the XLA flags and the jaxlib version. The folder adds the
JAX version and the CPU (model and instruction-set flags), so a cache on a shared home
folder never hands one node's machine code to a different CPU.

Where the cache lives, first match wins: an explicit path (``--compile-cache DIR``), the
``REGIONREACH_COMPILE_CACHE`` environment variable (an empty value disables the cache), or
``<user cache folder>/regionreach_jax/xla``. Clearing it is ``rm -rf`` of that folder.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import platform
import sys

ENV_VAR = "REGIONREACH_COMPILE_CACHE"
MIN_COMPILE_TIME_S = 0.0
"""Cache every program: a ``simulate`` run is a few programs of 0.1-3 s each, and the small
ones add up to a second on their own."""


def user_cache_root() -> pathlib.Path:
    """The platform's per-user cache folder (``$XDG_CACHE_HOME`` or ``~/.cache`` on Linux)."""
    if sys.platform == "darwin":
        return pathlib.Path.home() / "Library" / "Caches"
    if sys.platform == "win32" and os.environ.get("LOCALAPPDATA"):
        return pathlib.Path(os.environ["LOCALAPPDATA"])
    return pathlib.Path(os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache")


def cpu_key() -> str:
    """The machine architecture and a short hash of the CPU model and its feature flags."""
    text = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [line for line in fh if line.startswith(("model name", "flags", "Features"))]
        text = "".join(sorted(set(lines)))
    except OSError:
        pass
    return f"{platform.machine() or 'cpu'}-{hashlib.sha256(text.encode()).hexdigest()[:10]}"


def cache_root(path=None) -> pathlib.Path | None:
    """The cache's root folder (``None``: disabled): ``path``, else the environment
    variable, else the user cache folder's ``regionreach_jax/xla``; see the module docstring."""
    if path is None:
        path = os.environ.get(ENV_VAR)
    if path is None:
        return user_cache_root() / "regionreach_jax" / "xla"
    return None if str(path) == "" else pathlib.Path(path).expanduser()


def cache_dir(path=None) -> pathlib.Path | None:
    """This process' cache folder: :func:`cache_root` plus the JAX version and :func:`cpu_key`."""
    import jax

    root = cache_root(path)
    return None if root is None else root / f"jax-{jax.__version__}-{cpu_key()}"


def enable(path=None) -> pathlib.Path | None:
    """Point JAX's persistent cache at :func:`cache_dir` (before the process' first compile:
    JAX reads the setting once). Returns the folder, or ``None`` when disabled."""
    import jax

    folder = cache_dir(path)
    if folder is None:
        return None
    folder.mkdir(parents=True, exist_ok=True)
    if jax.config.jax_compilation_cache_dir != str(folder):
        jax.config.update("jax_compilation_cache_dir", str(folder))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


__all__ = ["ENV_VAR", "cache_root", "cache_dir", "enable", "cpu_key", "user_cache_root"]
