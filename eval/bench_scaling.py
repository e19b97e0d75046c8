"""Data-parallel scaling: TD3 and PPO/AMP training steps/s and generate_scenes scenes/s on 1..N devices.

    python eval/bench_scaling.py --size gpu --devices 1,2,4,8 --out eval/results/scaling_gpu
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \
        python eval/bench_scaling.py --size tiny --devices 1,2,4 --out /tmp/scaling_cpu

Weak scaling: the per-device batch is fixed (envs per device for training, scenes per device for
generation), so N devices do N times the work per step; efficiency(N) = rate(N) / (N * rate(1)).
Training steps/s are env steps per second including the updates (TD3: num_envs x chunk
iterations per jitted chunk, with critic_updates updates each; PPO: num_envs x rollout_len per
iteration, with its minibatch epochs). Scenes/s time the execution part of generate_scenes (the
vehicle executor track_plans and the pedestrian executor track_pedestrians on planned scenes);
planning is excluded (done once, offline planner). Every rate is the median of --repeats timed
calls after one warm-up call (compile). Writes <out>.json and <out>.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import jax

from chatdyn import parallel as par

SIZES = {
    # per device: TD3 envs / batch / buffer rows, PPO envs, scenes
    "tiny": {"td3_envs": 8, "td3_batch": 32, "td3_buffer": 2048, "td3_chunk": 10, "ppo_envs": 4, "scenes": 4},
    "gpu": {"td3_envs": 1024, "td3_batch": 2048, "td3_buffer": 250_000, "td3_chunk": 50, "ppo_envs": 4096,
            "scenes": 64},
}


def _timed(fn, repeats: int) -> tuple[float, float]:
    """(compile + first call seconds, median seconds of the next `repeats` calls)."""
    t = time.perf_counter()
    fn()
    first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return first, statistics.median(times)


def bench_td3(n: int, size: dict, repeats: int) -> dict:
    from chatdyn.vehicle import td3

    base = td3.CONFIGS["tiny"] if size is SIZES["tiny"] else td3.CONFIGS["full"]
    cfg = dataclasses.replace(base, num_envs=size["td3_envs"] * n, batch_size=size["td3_batch"] * n,
                              buffer_size=size["td3_buffer"] * n, chunk=size["td3_chunk"], warmup=0,
                              iterations=size["td3_chunk"] * (repeats + 1))
    mesh = par.make_mesh(n)
    init, chunk, _ = td3.make_fns(cfg, mesh=mesh)
    pool = td3.make_pool(cfg)
    ts = par.place(jax.jit(init)(jax.random.PRNGKey(0), pool), mesh, td3.state_specs())
    chunk_j = jax.jit(chunk, donate_argnums=0)
    state = {"ts": ts}

    def call():
        state["ts"], m = chunk_j(state["ts"], pool)
        jax.block_until_ready(m)

    first, dt = _timed(call, repeats)
    steps = cfg.num_envs * cfg.chunk
    return {"devices": n, "num_envs": cfg.num_envs, "batch_size": cfg.batch_size, "first_call_s": round(first, 2),
            "step_s": round(dt, 4), "env_steps_per_s": round(steps / dt, 1),
            "updates_per_s": round(cfg.chunk * cfg.critic_updates / dt, 2)}


def bench_ppo(n: int, size: dict, repeats: int) -> dict:
    from chatdyn.pedestrian import ppo

    base = ppo.TINY if size is SIZES["tiny"] else ppo.FULL
    cfg = dataclasses.replace(base, num_envs=size["ppo_envs"] * n)
    trainer = ppo.make_train(cfg, devices=n)
    learner = trainer.init(jax.random.PRNGKey(0))
    env_state, hist = trainer.init_envs(jax.random.PRNGKey(1))
    state = {"x": (trainer.place(learner), env_state, hist)}

    def call():
        learner, env_state, hist, m = trainer.iteration(*state["x"])
        state["x"] = (learner, env_state, hist)
        jax.block_until_ready(m)

    first, dt = _timed(call, repeats)
    steps = cfg.num_envs * cfg.rollout_len
    return {"devices": n, "num_envs": cfg.num_envs, "first_call_s": round(first, 2), "step_s": round(dt, 4),
            "env_steps_per_s": round(steps / dt, 1)}


def _planned(count: int, duration: float):
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_generate import INSTRUCTIONS, MAP

    from chatdyn.plan.planner import plan_scenes

    texts = [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(min(count, len(INSTRUCTIONS)))]
    plans = [p for p in plan_scenes(texts, MAP, seed=0, duration=duration) if hasattr(p, "actors")]
    return [plans[i % len(plans)] for i in range(count)]


def bench_scenes(n: int, size: dict, repeats: int, duration: float) -> dict:
    from chatdyn.pedestrian import executor as PX
    from chatdyn.vehicle import executor as VX

    plans = _planned(size["scenes"] * n, duration)
    ped_weights = PX.WEIGHTS if PX.WEIGHTS.exists() else None
    vparams, vmeta = VX.load_policy()
    counts = {"vehicles": sum(a.kind == "vehicle" for p in plans for a in p.actors),
              "pedestrians": sum(a.kind == "pedestrian" for p in plans for a in p.actors)}

    def call():
        VX.track_plans(plans, vparams, "td3", vmeta, devices=n)
        if ped_weights is not None and counts["pedestrians"]:
            PX.track_pedestrians(plans, weights=ped_weights, devices=n)

    first, dt = _timed(call, repeats)
    return {"devices": n, "scenes": len(plans), **counts, "pedestrians_executed": ped_weights is not None,
            "first_call_s": round(first, 2), "step_s": round(dt, 4), "scenes_per_s": round(len(plans) / dt, 2)}


def efficiency(rows: list[dict], key: str) -> None:
    one = next((r for r in rows if r["devices"] == 1), None)
    for r in rows:
        r["efficiency"] = round(r[key] / (r["devices"] * one[key]), 3) if one else None


def table(results: dict, meta: dict) -> str:
    lines = [f"# Data-parallel scaling ({meta['size']} sizes, {meta['device_kind']} x {meta['visible_devices']})", "",
             f"Command: `{meta['command']}`", "",
             "Weak scaling (fixed per-device batch); efficiency = rate(N) / (N x rate(1)).", ""]
    keys = {"td3": "env_steps_per_s", "ppo": "env_steps_per_s", "scenes": "scenes_per_s"}
    for name, rows in results.items():
        k = keys[name]
        lines += [f"## {name}", "", f"| devices | batch | {k} | efficiency | step s | first call s |",
                  "|---:|---:|---:|---:|---:|---:|"]
        for r in rows:
            batch = r.get("num_envs", r.get("scenes"))
            lines.append(f"| {r['devices']} | {batch} | {r[k]} | {r['efficiency']} | {r['step_s']} | {r['first_call_s']} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", choices=sorted(SIZES), default="tiny")
    ap.add_argument("--devices", default="1,2,4,8", help="device counts to try (those visible are run)")
    ap.add_argument("--what", default="td3,ppo,scenes")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--duration", type=float, default=8.0, help="planned scene length (s) for the scenes bench")
    ap.add_argument("--out", type=Path, required=True, help="writes OUT.json and OUT.md")
    ap.add_argument("--distributed", action="store_true", help="join a multi-host run (jax.distributed) first")
    args = ap.parse_args(argv)
    par.init_distributed(args.distributed or None)
    visible = len(jax.devices())
    counts = [c for c in (int(x) for x in args.devices.split(",") if x) if c <= visible]
    size = SIZES[args.size]
    meta = {"size": args.size, "per_device": size, "visible_devices": visible, "counts": counts,
            "device_kind": jax.devices()[0].device_kind, "platform": jax.devices()[0].platform,
            "host": platform.node(), "jax": jax.__version__, "repeats": args.repeats,
            "command": "python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])}
    results = {}
    for name in [w for w in args.what.split(",") if w]:
        rows = []
        for n in counts:
            if name == "td3":
                row = bench_td3(n, size, args.repeats)
            elif name == "ppo":
                row = bench_ppo(n, size, args.repeats)
            elif name == "scenes":
                row = bench_scenes(n, size, args.repeats, args.duration)
            else:
                raise SystemExit(f"--what: unknown benchmark {name!r} (td3, ppo, scenes)")
            print(name, json.dumps(row), flush=True)
            rows.append(row)
        efficiency(rows, "scenes_per_s" if name == "scenes" else "env_steps_per_s")
        results[name] = rows
    md = table(results, meta)
    print(md)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    args.out.with_suffix(".md").write_text(md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
