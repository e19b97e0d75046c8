"""The persistent compilation cache the compiling commands switch on."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = """
import json, sys, jax, jax.numpy as jnp
from chatdyn.compile_cache import enable_compile_cache
where = enable_compile_cache(min_compile_s=float(sys.argv[1]))
f = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T + 3.0)
y = float(f(jnp.ones((8, 8))).sum())
print(json.dumps({"dir": None if where is None else str(where), "y": y}))
"""


def _run(env_value: str | None, tmp: Path, min_s: float = 0.0) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "CHATDYN_COMPILE_CACHE"}
    env.update(JAX_PLATFORMS="cpu", XDG_CACHE_HOME=str(tmp / "xdg"))
    if env_value is not None:
        env["CHATDYN_COMPILE_CACHE"] = env_value
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(min_s)], env=env, cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_cache_folder_from_env_default_and_off(tmp_path):
    cache = tmp_path / "cache"
    first = _run(str(cache), tmp_path)
    assert first["dir"] == str(cache) and any(cache.rglob("*")), "nothing was written to the cache"
    again = _run(str(cache), tmp_path)  # a second process loads it: same answer
    assert again["y"] == first["y"]
    default = _run(None, tmp_path)
    assert default["dir"] == str(tmp_path / "xdg" / "chatdyn" / "xla")
    assert _run("off", tmp_path)["dir"] is None


def test_unusable_folder_warns_and_compiles_without_cache(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    env = {k: v for k, v in os.environ.items() if k != "CHATDYN_COMPILE_CACHE"}
    env.update(JAX_PLATFORMS="cpu", CHATDYN_COMPILE_CACHE=str(blocker / "sub"))
    out = subprocess.run([sys.executable, "-c", SCRIPT, "0"], env=env, cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout.strip().splitlines()[-1])["dir"] is None
    assert "compilation cache off" in out.stderr
