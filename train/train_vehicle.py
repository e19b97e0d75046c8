"""Train the TD3 trajectory tracker (or one of its ablations / the Xu et al. baseline).

  python train/train_vehicle.py --config tiny|cpu|full [--variant ours|xu|no_filter|direct|no_history]
      [--ckpt DIR] [--minutes M] [--seed S] [--ship weights.msgpack] [--set env.termination_penalty=-60 ...]
  python train/train_vehicle.py --config full --variants ours,xu,no_filter,direct,no_history --ship-dir DIR

Resumes from DIR's newest checkpoint; a run stopped by --minutes (or killed) continues where its
last checkpoint left it. --ship writes the policy as msgpack with a JSON sidecar (command, config,
training log, machine). --variants trains several variants side by side in one vmapped program
(the same iterations, updates and seed for each: a like-for-like ablation) and --ship-dir writes
DIR/<variant>.msgpack (+ .json) for each. A variant may carry its own env settings as
BASE@FIELD=VALUE[@FIELD=VALUE...] (e.g. --variants ours@termination_penalty=-60,ours@termination_penalty=-200:
a sweep trained side by side); its files are named with '@' and '=' kept and '/' removed.

--devices N trains data parallel on the first N visible devices (default: all): each device steps
num_envs / N envs and keeps buffer_size / N replay rows; num_envs, batch_size and buffer_size must
be multiples of N. --distributed (or CHATDYN_DISTRIBUTED=1) joins a multi-host run first
(jax.distributed; see chatdyn.parallel).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import shlex
import sys
import time
from pathlib import Path

import jax

from chatdyn import parallel as par
from chatdyn.compile_cache import enable_compile_cache
from chatdyn.errors import ChatDynError
from chatdyn.rl.overrides import apply_overrides
from chatdyn.vehicle import env as E
from chatdyn.vehicle import td3
from chatdyn.vehicle.executor import save_policy

VARIANTS = {
    "ours": {},
    "xu": {"history": False, "action_mode": "direct", "alpha": 0.0},  # plain state, direct actions, no filter
    "no_filter": {"alpha": 0.0},
    "direct": {"action_mode": "direct"},
    "no_history": {"history": False},
    # ours with the first version's observation and reward (absolute planned speeds, speed weight
    # 0.2, fixed reset-noise scale): isolates what the speed-error changes buy
    "v1_obs": {"relative_speed": False, "w_vel": 0.2, "reset_noise_uniform": False},
}


def build_config(name: str, variant: str, iterations: int | None = None, pad_history: bool = False) -> td3.TD3Config:
    """The config of `variant`: a name of VARIANTS, optionally followed by @FIELD=VALUE env settings."""
    if name not in td3.CONFIGS:
        raise SystemExit(f"--config must be one of {sorted(td3.CONFIGS)}, not {name!r}")
    base, *env_sets = variant.split("@")
    if base not in VARIANTS:
        raise SystemExit(f"--variant must be one of {sorted(VARIANTS)} (optionally BASE@FIELD=VALUE), not {variant!r}")
    cfg = td3.CONFIGS[name]
    env = dataclasses.replace(cfg.env, **VARIANTS[base])
    try:  # only env fields: everything else is shared by the variants of one program
        env = apply_overrides(env, env_sets)
    except ValueError as e:
        raise SystemExit(f"variant {variant!r}: {e}") from None
    if pad_history and not env.history:  # one observation layout for variants trained together
        env = dataclasses.replace(env, pad_history=True)
    cfg = dataclasses.replace(cfg, env=env)
    if iterations is not None:
        cfg = dataclasses.replace(cfg, iterations=(iterations // cfg.chunk) * cfg.chunk)
    return cfg


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--variant", default="ours")
    ap.add_argument("--ckpt", type=Path, default=None, help="checkpoint directory (resumed if it has one)")
    ap.add_argument("--minutes", type=float, default=None, help="wall-clock budget; stops and checkpoints")
    ap.add_argument("--iterations", type=int, default=None, help="override the config's iteration count")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ship", type=Path, default=None, help="write the trained policy here (+ .json sidecar)")
    ap.add_argument("--log", type=Path, default=None, help="append per-chunk metrics here (JSON lines)")
    ap.add_argument("--variants", default=None, help="comma list: train these variants together (vmapped)")
    ap.add_argument("--ship-dir", type=Path, default=None, help="with --variants: write DIR/<variant>.msgpack")
    ap.add_argument("--devices", type=int, default=None, help="train data parallel on N devices (default: all visible)")
    ap.add_argument("--distributed", action="store_true", help="join a multi-host run (jax.distributed) first")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a TD3Config field, dotted into nested ones (e.g. --set uncapped_share=0.3, "
                         "--set env.termination_penalty=-60); applied after the variant's own settings; repeatable")
    args = ap.parse_args(argv)
    par.init_distributed(args.distributed or None)
    enable_compile_cache()  # resumed calls load the training-chunk compile from disk

    names = [v for v in args.variants.split(",") if v] if args.variants else [args.variant]
    configs = {v: build_config(args.config, v, args.iterations, pad_history=len(names) > 1) for v in names}
    try:
        configs = {v: apply_overrides(c, args.set) for v, c in configs.items()}
    except ValueError as e:
        raise SystemExit(f"--set: {e}") from None
    cfg = configs[names[0]]
    logf = open(args.log, "a") if args.log else None
    tag = ",".join(names)

    def log(line):
        print(f"[{tag}] {line}", flush=True)

    try:
        devices = par.devices(args.devices)
    except ChatDynError as e:
        raise SystemExit(f"--devices: {e}") from None
    print(f"devices: {devices}  obs {E.obs_size(cfg.env)}  envs {cfg.num_envs}  variants {names}", flush=True)
    t0 = time.time()
    envs = {v: c.env for v, c in configs.items()} if len(names) > 1 else None
    try:
        train = td3.make_train(cfg, ckpt_dir=args.ckpt, minutes=args.minutes, log=log, envs=envs, devices=devices)
    except par.DeviceCountError as e:
        raise SystemExit(f"--devices {len(devices)}: {e}") from None
    params, out = train(jax.random.PRNGKey(args.seed))
    wall = time.time() - t0
    params = params if envs else {names[0]: params}
    if logf:
        for m in out["history"]:
            logf.write(json.dumps({"variants": names, **m}) + "\n")
        logf.close()
    last = out["history"][-1] if out["history"] else {}
    print(f"done: iteration {out['iteration']} in {wall:.1f} s; last {json.dumps(last)}", flush=True)
    targets = {}
    if args.ship:
        if len(names) > 1:
            raise SystemExit("--ship writes one policy; with --variants use --ship-dir")
        targets[names[0]] = args.ship
    if args.ship_dir:
        args.ship_dir.mkdir(parents=True, exist_ok=True)
        targets.update({v: args.ship_dir / f"{v.replace('/', '')}.msgpack" for v in names})
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])])
    for v, path in targets.items():
        prefix = f"{v}/" if envs else ""
        hist = [{k.removeprefix(prefix): x for k, x in m.items() if k.startswith(prefix) or "/" not in k}
                for m in out["history"]]
        final = hist[-1] if hist else {}
        meta = {
            "command": command,
            "variant": v,
            "trained_with": names,
            "config": dataclasses.asdict(configs[v]),
            "iterations": out["iteration"],
            "env_steps": out["iteration"] * cfg.num_envs,
            "wall_s": round(wall, 1),
            "device": str(jax.devices()[0].device_kind),
            "devices": len(devices),
            "host": platform.node(),
            "train_eval": {k: final[k] for k in ("eval_pos_err", "eval_vel_err") if k in final},
            # config.select_best: the evaluation whose policy ships (its row is in "history")
            "selected": (out["selected"].get(v) if envs else out["selected"]) if "selected" in out else None,
            "history": hist,
        }
        save_policy(path, params[v], meta)
        side = {k: x for k, x in meta.items() if k != "history"}
        path.with_suffix(".json").write_text(json.dumps(side, indent=2, default=str))
        print(f"wrote {path}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
