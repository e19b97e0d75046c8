"""A persistent XLA compilation cache for the commands that compile rollouts.

A fresh `chatdyn generate` on a GPU spends ~50 s compiling the batched MJX pedestrian rollout (and a
few seconds for the vehicle one) before it simulates anything; with JAX's persistent cache a later
process with the same shapes loads the executable instead (measured on this CPU: a cold MJX rollout
37 s -> 8 s). `chatdyn generate`, `track`, `demo` and the train/ scripts turn it on; library users call
`enable_compile_cache()` themselves.

CHATDYN_COMPILE_CACHE: a folder (default ~/.cache/chatdyn/xla, or $XDG_CACHE_HOME/chatdyn/xla), or
"off" to leave JAX's settings alone.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV = "CHATDYN_COMPILE_CACHE"
OFF = ("0", "off", "no", "false", "none")


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "chatdyn" / "xla"


def enable_compile_cache(path: str | Path | None = None, min_compile_s: float = 1.0) -> Path | None:
    """Point JAX's persistent compilation cache at `path` (default: $CHATDYN_COMPILE_CACHE or
    default_dir()); executables that took at least min_compile_s to compile are kept. Returns the
    folder, or None when switched off or the folder cannot be made (a warning says why; compiling
    still works, only without the cache)."""
    if path is None:
        setting = os.environ.get(ENV, "").strip()
        if setting.lower() in OFF:
            return None
        path = Path(setting).expanduser() if setting else default_dir()
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"chatdyn: compilation cache off ({path}: {e.strerror or e})", file=sys.stderr)
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


__all__ = ["ENV", "default_dir", "enable_compile_cache"]
