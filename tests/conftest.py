"""Test-suite wide settings."""

import os

import pytest

from chatdyn.map import data_dir

# On CI the shared data must be there: a missing folder would otherwise turn data tests into skips.
if os.environ.get("CI") and not (data_dir() / "SOURCES.md").exists():
    raise RuntimeError(f"CI=true but the shared data is missing at {data_dir()} (set CHATDYN_DATA)")

# Tests leave JAX's compilation cache alone (CLI commands run in-process would otherwise switch it on
# for the rest of the worker); tests/test_compile_cache.py checks it in subprocesses.
os.environ.setdefault("CHATDYN_COMPILE_CACHE", "off")

# Tests spend most of their time compiling tiny MJX/PPO programs: LLVM's optimisation level 0 cuts that by ~25 %
# (the same XLA programs, only LLVM's machine-code optimisation is skipped: results agree to rounding, the CPU code
# runs slower). Set before JAX starts its backend.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()


# Tests marked slow compile MJX training steps; on a loaded CI machine they ran 3-7x their local time (one passed the
# suite-wide 900 s at 809 s for its first stage's compile), so they get a longer limit unless they set their own.
SLOW_TIMEOUT_S = 2700


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("slow") and not item.get_closest_marker("timeout"):
            item.add_marker(pytest.mark.timeout(SLOW_TIMEOUT_S))
