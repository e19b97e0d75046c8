"""Throughput of the pedestrian env: control and physics steps/s at several batch sizes.

    python eval/bench_pedestrian.py --batches 1024 4096 8192 16384 --steps 60 --out eval/results/pedestrian_bench.json

Each measurement is one jitted scan of `--steps` control steps (observation and reward included)
with small random PD targets, timed after a warm-up call. It also reports how many envs went
non-finite or were launched upwards (pelvis above 3 m): the solver setting must be stable.

    python eval/bench_pedestrian.py --stability --batches 1000 --steps 150 --out eval/results/pedestrian_stability_cpu.json

--variants runs the same measurement on changed physics settings (VARIANTS below: solver, line search,
damping, timestep, contacts), each also as a bare scan of `mjx.step` (no observation, reward or
qvel clip), to see which settings the throughput depends on:

    python eval/bench_pedestrian.py --batches 8192 --steps 60 --variants model newton2 cg4 no_eulerdamp dt90

--stability instead drives every env with uniformly random PD targets over the whole joint range
(no resets) from a mix of fallen (50 %), perturbed (30 %) and reference starts, and counts blown-up
steps (non-finite state, frozen by the env), launches (pelvis above 2 m / 3 m at any step), and how
often the qvel clip acted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time


def timed_random_rollout(env, batch: int, steps: int):
    """(final state, compile s, run s) of one jitted scan of `steps` vmapped env steps (observation and
    reward included: the final state is returned) under small random actions, after two warm-up calls.
    Any env with reset(key) / step(state, a) / action_size works (ours, MuJoCo Playground's)."""
    import jax
    import jax.numpy as jnp

    reset = jax.jit(jax.vmap(env.reset))

    @jax.jit
    def run(state, key):
        def one(s, k):
            a = jnp.clip(0.2 * jax.random.normal(k, (batch, env.action_size)), -1.0, 1.0)
            s = jax.vmap(env.step)(s, a)
            return s, s.reward

        s, r = jax.lax.scan(one, state, jax.random.split(key, steps))
        return s, r.mean()

    state = reset(jax.random.split(jax.random.PRNGKey(0), batch))
    t0 = time.time()
    s1, r = run(state, jax.random.PRNGKey(1))
    s1, r = run(s1, jax.random.PRNGKey(3))  # a second warm-up in case input types changed
    jax.block_until_ready(r)
    compile_s = time.time() - t0
    t0 = time.time()
    s2, r = run(s1, jax.random.PRNGKey(2))
    jax.block_until_ready((s2, r))
    return s2, compile_s, time.time() - t0


def _no_pairs(spec):
    for p in list(spec.pairs):
        spec.delete(p)


def _no_limits(spec):
    for j in spec.joints:
        if j.type == 3:  # hinge
            j.limited = 0


# name -> (EnvConfig physics overrides, as a training run would pass them with --env; MjSpec edits). "model" is the
# model as shipped (Newton 3 / ls 4, Euler with implicit damping, 1/120 s, floor contacts + one shin pair).
# no_limits and no_pair change the model's structure: diagnostics of what those rows cost, not settings to train with.
VARIANTS = {
    "model": ({}, []),
    "newton2": ({"solver_iterations": 2}, []),
    "ls2": ({"ls_iterations": 2}, []),
    "newton2_ls2": ({"solver_iterations": 2, "ls_iterations": 2}, []),
    "cg4": ({"solver": "cg", "solver_iterations": 4, "ls_iterations": 4}, []),
    "cg4_ls2": ({"solver": "cg", "solver_iterations": 4, "ls_iterations": 2}, []),
    "cg3": ({"solver": "cg", "solver_iterations": 3, "ls_iterations": 4}, []),
    "cg3_ls2": ({"solver": "cg", "solver_iterations": 3, "ls_iterations": 2}, []),
    "no_eulerdamp": ({"eulerdamp": False}, []),
    "dt90": ({"timestep": 1.0 / 90.0}, []),
    "elliptic": ({"friction_cone": "elliptic"}, []),  # isotropic friction; every contact condim 3 (see EnvConfig)
    "no_pair": ({}, [_no_pairs]),
    "no_limits": ({}, [_no_limits]),
}


def check_variant(name: str) -> None:
    if name not in VARIANTS:
        raise SystemExit(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")


def variant_env(name: str | None, **cfg):
    """The pedestrian env with the named variant's physics (None: the model's) and the given EnvConfig fields."""
    import mujoco
    from chatdyn.pedestrian import humanoid as H
    from chatdyn.pedestrian.env import EnvConfig, PedestrianEnv
    from chatdyn.pedestrian.motion.library import load_default_library

    overrides, edits = VARIANTS[name] if name else ({}, [])
    base = None
    if edits:  # through MjSpec, so derived sizes stay consistent
        spec = mujoco.MjSpec.from_file(str(H.MODEL_PATH))
        for edit in edits:
            edit(spec)
        base = spec.compile()
    return PedestrianEnv(load_default_library(), EnvConfig(**cfg, **overrides), mj_model=base)


def bare_physics_rate(mj_model, state_qpos, state_qvel, batch: int, steps: int) -> float:
    """Physics steps/s of a jitted scan of vmapped `mjx.step` alone, from the given states, PD targets held."""
    import jax
    from mujoco import mjx

    model = mjx.put_model(mj_model)
    d0 = mjx.make_data(model)

    @jax.jit
    def run(qpos, qvel):
        d = jax.vmap(lambda q, v: d0.replace(qpos=q, qvel=v, ctrl=q[7:]))(qpos, qvel)
        d = jax.lax.scan(lambda d, _: (jax.vmap(mjx.step, (None, 0))(model, d), None), d, None, length=steps)[0]
        return d.qpos

    jax.block_until_ready(run(state_qpos, state_qvel))
    t0 = time.time()
    jax.block_until_ready(run(state_qpos, state_qvel))
    return batch * steps / (time.time() - t0)


def bench(batch: int, steps: int, iterations: int | None = None, ls_iterations: int | None = None,
          variant: str | None = None) -> dict:
    import jax
    import jax.numpy as jnp

    its = {} if variant else {"solver_iterations": iterations or 0, "ls_iterations": ls_iterations or 0}
    env = variant_env(variant, episode_steps=10_000, **its)
    m = env.mj_model
    s2, compile_s, dt = timed_random_rollout(env, batch, steps)
    z = s2.pipeline_state.qpos[:, 2]
    finite = jnp.all(jnp.isfinite(s2.pipeline_state.qpos), axis=1)
    row = {"batch": batch, "steps": steps, "substeps": env.substeps, "iterations": int(m.opt.iterations),
           "ls_iterations": int(m.opt.ls_iterations), "compile_s": round(compile_s, 1), "run_s": round(dt, 3),
           "control_steps_per_s": batch * steps / dt, "physics_steps_per_s": batch * steps * env.substeps / dt,
           "nonfinite_frac": float(1 - finite.mean()), "launched_frac": float((z > 3.0).mean()),
           "device": str(jax.devices()[0]), "xla_flags": os.environ.get("XLA_FLAGS", "")}
    if variant:
        row["variant"] = variant
        row["solver"] = int(m.opt.solver)
        row["timestep"] = float(m.opt.timestep)
        # the same model bare, from the bench's final states (a walking mix, some fallen)
        row["bare_physics_steps_per_s"] = bare_physics_rate(m, s2.pipeline_state.qpos, s2.pipeline_state.qvel,
                                                            batch, steps * env.substeps)
    return row


def stability(batch: int, steps: int, seed: int = 0, fallen: float = 0.5, perturb: float = 0.3,
              variant: str | None = None) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    env = variant_env(variant, episode_steps=10_000, max_deviation=1e9, fallen_init_prob=fallen,
                      perturb_init_prob=perturb)

    @jax.jit
    def run(key):
        s = jax.vmap(env.reset)(jax.random.split(key, batch))
        z0 = s.pipeline_state.qpos[:, 2]

        def one(c, k):
            s, zmax, vmax, blown, clipped = c
            a = jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0)
            s = jax.vmap(env.step)(s, a)
            d = s.pipeline_state
            return (s, jnp.maximum(zmax, d.qpos[:, 2]), jnp.maximum(vmax, jnp.abs(d.qvel).max(1)),
                    blown + s.metrics["blown_up"], clipped + s.metrics["qvel_clipped"]), None

        init = (s, z0, jnp.zeros(batch), jnp.zeros(batch), jnp.zeros(batch))
        (s, zmax, vmax, blown, clipped), _ = jax.lax.scan(one, init, jax.random.split(jax.random.fold_in(key, 1), steps))
        finite = jnp.all(jnp.isfinite(s.pipeline_state.qpos), 1) & jnp.all(jnp.isfinite(s.obs), 1)
        return s.info["fallen_start"], zmax, vmax, blown, clipped, finite

    t0 = time.time()
    fs, zmax, vmax, blown, clipped, finite = (np.asarray(x) for x in jax.device_get(run(jax.random.PRNGKey(seed))))
    return {"mode": "stability", "batch": batch, "steps": steps, "iterations": int(env.mj_model.opt.iterations),
            "ls_iterations": int(env.mj_model.opt.ls_iterations), "fallen_starts": int(fs.sum()),
            "blown_up_steps": int(blown.sum()), "blown_up_envs": int((blown > 0).sum()),
            "launched_2m": int((zmax > 2.0).sum()), "launched_3m": int((zmax > 3.0).sum()),
            "max_pelvis_z": float(zmax.max()), "nonfinite_at_end": int((~finite).sum()),
            "qvel_clipped_step_frac": float(clipped.sum() / (batch * steps)),
            "max_abs_qvel": float(vmax.max()), "wall_s_with_compile": round(time.time() - t0, 1),
            "device": str(jax.devices()[0]), **({"variant": variant} if variant else {})}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--iterations", type=int, nargs="+", default=[0], help="solver iterations (0 = the model's)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--stability", action="store_true", help="random full-range actions from fallen starts")
    ap.add_argument("--variants", nargs="+", default=None, help=f"physics variants: {' '.join(VARIANTS)}")
    args = ap.parse_args(argv)
    for v in args.variants or []:
        check_variant(v)  # unknown names fail before anything runs
    if args.stability:
        runs = [lambda b=b, v=v: stability(b, args.steps, variant=v) for v in (args.variants or [None])
                for b in args.batches]
    elif args.variants:
        runs = [lambda b=b, v=v: bench(b, args.steps, variant=v) for v in args.variants for b in args.batches]
    else:
        runs = [lambda b=b, it=it: bench(b, args.steps, iterations=it or None)
                for it in args.iterations for b in args.batches]
    run_rows(runs, args.out)
    return 0


def run_rows(runs, out: str | None, line=json.dumps) -> list[dict]:
    """Run each measurement, print one line per row (`line(row)`), write all rows as JSON to out."""
    rows = []
    for run in runs:
        rows.append(run())
        print(line(rows[-1]), flush=True)
        if out:  # after every row, so a run cut short keeps what it measured
            with open(out, "w") as f:
                json.dump(rows, f, indent=1)
    return rows


if __name__ == "__main__":
    sys.exit(main())
