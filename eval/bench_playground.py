"""The peer of issue 5's env benchmark: MuJoCo Playground's HumanoidWalk, timed like bench_pedestrian.py.

    python eval/bench_playground.py --batches 8192 16384 --steps 60 --out eval/results/playground_bench.json

Playground (`playground` on PyPI, module mujoco_playground) is not a chatdyn dependency: install it
beside (`pip install --no-deps playground mediapy lxml tqdm`; brax, etils, ml-collections come with
chatdyn). Its default implementation is MuJoCo Warp; `impl="jax"` (MJX, as our env) runs without
warp-lang. Each measurement is one jitted scan of `--steps` env steps (observation and reward
included, the final state returned so nothing is optimised away) with random actions, timed after
a warm-up call; physics steps/s = env steps/s x ctrl_dt / sim_dt. Run it on the same card as
bench_pedestrian.py to compare.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))  # bench_pedestrian's timing loop


def bench(batch: int, steps: int, env_name: str = "HumanoidWalk", impl: str = "jax") -> dict:
    import jax
    import jax.numpy as jnp
    from mujoco_playground import registry

    from bench_pedestrian import timed_random_rollout

    env = registry.load(env_name, config_overrides={"impl": impl})
    substeps = int(round(env.dt / env.sim_dt))
    s2, compile_s, dt = timed_random_rollout(env, batch, steps)
    finite = jnp.all(jnp.isfinite(s2.data.qpos), axis=1)
    return {"env": env_name, "impl": impl, "batch": batch, "steps": steps, "substeps": substeps,
            "action_size": int(env.action_size), "ctrl_dt": float(env.dt), "sim_dt": float(env.sim_dt),
            "compile_s": round(compile_s, 1), "run_s": round(dt, 3),
            "env_steps_per_s": batch * steps / dt, "physics_steps_per_s": batch * steps * substeps / dt,
            "nonfinite_frac": float(1.0 - jnp.mean(finite)), "device": str(jax.devices()[0]),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--env", default="HumanoidWalk")
    ap.add_argument("--impl", default="jax", choices=["jax", "warp"])
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    try:
        import mujoco_playground  # noqa: F401
    except ImportError as e:
        raise SystemExit(f"bench_playground: MuJoCo Playground is not installed ({e}); see this script's docstring")
    from bench_pedestrian import run_rows

    def line(row):
        return (f"{row['env']} ({row['impl']}) batch {row['batch']:6d}: {row['env_steps_per_s'] / 1e3:9.1f} k env "
                f"steps/s, {row['physics_steps_per_s'] / 1e6:6.3f} M physics steps/s, compile {row['compile_s']} s, "
                f"non-finite {row['nonfinite_frac']:.4f}")

    run_rows([lambda b=b: bench(b, args.steps, args.env, args.impl) for b in args.batches], args.out, line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
