"""Test-suite wide settings."""

import os

from chatdyn.map import data_dir

# On CI the shared data must be there: a missing folder would otherwise turn data tests into skips.
if os.environ.get("CI") and not (data_dir() / "SOURCES.md").exists():
    raise RuntimeError(f"CI=true but the shared data is missing at {data_dir()} (set CHATDYN_DATA)")

# Tests leave JAX's compilation cache alone (CLI commands run in-process would otherwise switch it on
# for the rest of the worker); tests/test_compile_cache.py checks it in subprocesses.
os.environ.setdefault("CHATDYN_COMPILE_CACHE", "off")
