"""Train the pedestrian trajectory-following policy (PPO + AMP) in commands that resume.

    python train/train_pedestrian.py --config tiny --ckpt /tmp/ped --iterations 2
    python train/train_pedestrian.py --config full --ckpt train/checkpoints/pedestrian --minutes 8 \
        --log eval/results/pedestrian_train_log.jsonl [--export train/checkpoints/pedestrian/policy.msgpack]

Each call restores the newest checkpoint in --ckpt (if any), trains for --minutes (wall clock of the
training loop, compile included) or --iterations, and checkpoints (every `checkpoint_every`
iterations and at the end, keeping the newest --keep); a training run spans several calls.
With --config full a checkpoint is about 10 MB (Adam moments in bfloat16), so it can come back from
a GPU call as one file (train/checkpoints/ is git-ignored: carry it to resume). The shipped direct-PD policy is
src/chatdyn/pedestrian/weights/direct_pd.msgpack (its command and eval/pedestrian_eval.py figures in direct_pd.json);
the executor's default, weights/policy.msgpack, is its hierarchical student (train/distill_pedestrian.py).

--set FIELD=VALUE / --env FIELD=VALUE change a training / env config field for this call (a resumed
run takes the new value; the checkpoint's config records it).

Hierarchical control (chatdyn/pedestrian/latent.py), two runs:

    python train/train_pedestrian.py --config full --hierarchy skill --ckpt CK_LOW --minutes 8 --export low.msgpack
    python train/train_pedestrian.py --config full --hierarchy high --low-level low.msgpack --ckpt CK_HIGH \
        --minutes 8 --export policy.msgpack      # the export carries its low level: the executor runs it as is

or over a PULSE student's prior and decoder (chatdyn/pedestrian/pulse.py, train/distill_pedestrian.py), the policy
outputting a residual on the prior's mean; a path follower's student can be the warm start (its encoder):

    python train/train_pedestrian.py --config full --hierarchy pulse --low-level student.msgpack --ckpt CK_PULSE \
        --minutes 8 --init-policy student.msgpack --set policy_hidden=512,256 --set policy_activation=silu \
        --export policy.msgpack

The teacher of PULSE's route to the latent space (chatdyn/pedestrian/imitation.py): a motion imitator that
tracks the library's clips frame by frame (PHC's reward; --no-amp for the tracking reward alone):

    python train/train_pedestrian.py --config full --task imitate --no-amp --ckpt CK_IMIT --minutes 8 \
        --export imitator.msgpack        # evaluate: python eval/pedestrian_imitation_eval.py --weights imitator.msgpack

--devices N trains data parallel on the first N visible devices (default: all): each device steps
num_envs / N envs; checkpoints look the same for any N, so a run may resume on another device
count. --distributed (or CHATDYN_DISTRIBUTED=1) joins a multi-host run first (jax.distributed).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="PPO + AMP pedestrian training (resumable)")
    ap.add_argument("--config", choices=["tiny", "full", "paper"], default="tiny")
    ap.add_argument("--ckpt", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=None)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--num-envs", type=int, default=None)
    ap.add_argument("--no-amp", action="store_true", help="baseline: PPO on the task reward only")
    ap.add_argument("--task-warmup", type=int, default=None,
                    help="style first: ramp the task reward weight in over this many iterations (from iteration 0)")
    ap.add_argument("--hierarchy", choices=["direct", "skill", "high", "pulse"], default="direct",
                    help="direct: PD targets from the task policy (plain AMP); skill: pretrain the low-level latent "
                         "skill controller; high: a task policy over the latents of --low-level; pulse: a task "
                         "policy over the prior and decoder of the PULSE student --low-level")
    ap.add_argument("--task", choices=["follow", "imitate"], default=None,
                    help="follow = paths (default); imitate = track the library's clips (the hierarchy's teacher)")
    ap.add_argument("--low-level", type=Path, default=None,
                    help="--hierarchy high: the skill run's --export file; pulse: a distilled student")
    ap.add_argument("--latent-dim", type=int, default=None, help="skill latent size (default 32; pulse: the student's)")
    ap.add_argument("--plan-paths", type=int, default=None,
                    help="planner pedestrian paths in the training mix (pool size; 0 = random paths only; "
                         "full default 256, a quarter of the episodes)")
    ap.add_argument("--disc-replay", type=int, default=None,
                    help="AMP replay: past policy windows kept per env for the discriminator (0 = off, default)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a training-config field, dotted into nested ones (e.g. --set disc_grad_penalty=10); "
                         "repeatable; a resumed run takes the new value")
    ap.add_argument("--env", action="append", default=[], metavar="FIELD=VALUE",
                    help="the same for the env config: --env max_deviation=3.0 is --set env.max_deviation=3.0")
    ap.add_argument("--log", type=Path, default=None, help="append one JSON line per iteration")
    ap.add_argument("--export", type=Path, default=None, help="write the policy weights (msgpack) at the end")
    ap.add_argument("--keep", type=int, default=2, help="checkpoints kept in --ckpt")
    ap.add_argument("--from-scratch", action="store_true", help="refuse to run if --ckpt already holds a checkpoint")
    ap.add_argument("--init-policy", type=Path, default=None,
                    help="warm start a new run (empty --ckpt) from an exported policy (--export file): its weights "
                         "and observation statistics; value net and discriminator start fresh, the policy is held "
                         "for --set policy_warmup=N iterations (default 50 with this option) while they learn")
    ap.add_argument("--devices", type=int, default=None, help="train data parallel on N devices (default: all visible)")
    ap.add_argument("--distributed", action="store_true", help="join a multi-host run (jax.distributed) first")
    args = ap.parse_args(argv)
    if args.minutes is None and args.iterations is None:
        ap.error("give --minutes or --iterations")

    import jax

    from chatdyn import parallel as par
    from chatdyn.compile_cache import enable_compile_cache
    from chatdyn.errors import ChatDynError
    from chatdyn.pedestrian import ppo
    from chatdyn.rl import checkpoint, normalize
    from chatdyn.rl.loop import JsonLines
    from chatdyn.rl.overrides import apply_overrides

    par.init_distributed(args.distributed or None)
    # a resumed call on a warm machine loads the ~1 min training-step compile from disk
    enable_compile_cache()
    try:
        devices = par.devices(args.devices)
    except ChatDynError as e:
        ap.error(f"--devices: {e}")

    if args.from_scratch and checkpoint.latest_step(args.ckpt) is not None:
        ap.error(f"--from-scratch: {args.ckpt} already holds checkpoint {checkpoint.latest_step(args.ckpt)}")
    cfg = ppo.CONFIGS[args.config]
    if args.num_envs:
        cfg = dataclasses.replace(cfg, num_envs=args.num_envs)
    if args.no_amp:
        cfg = dataclasses.replace(cfg, use_amp=False)
    if args.task_warmup is not None:
        cfg = dataclasses.replace(cfg, task_warmup=args.task_warmup)
    if args.disc_replay is not None:
        cfg = dataclasses.replace(cfg, disc_replay=args.disc_replay)
    if args.plan_paths is not None:
        if args.plan_paths < 0:
            ap.error("--plan-paths must be >= 0")
        cfg = dataclasses.replace(cfg, plan_paths=args.plan_paths)
    if args.init_policy is not None:
        cfg = dataclasses.replace(cfg, policy_warmup=50)  # the default hold; --set policy_warmup=N overrides it
    try:
        cfg = apply_overrides(cfg, [*args.set, *(f"env.{item}" for item in args.env)])
    except ValueError as e:
        ap.error(f"--set/--env: {e}")
    if args.init_policy is not None:
        if checkpoint.latest_step(args.ckpt) is not None:
            ap.error(f"--init-policy starts a new run: {args.ckpt} already holds checkpoint "
                     f"{checkpoint.latest_step(args.ckpt)} (resume it without --init-policy)")
    if args.hierarchy == "high" and args.low_level is None:
        ap.error("--hierarchy high needs --low-level (the weight file a --hierarchy skill run exported)")
    if args.hierarchy == "pulse":
        if args.low_level is None:
            ap.error("--hierarchy pulse needs --low-level (a student train/distill_pedestrian.py exported)")
        from chatdyn.pedestrian import pulse

        try:
            args.latent_dim = args.latent_dim or pulse.load_student(args.low_level).latent_dim
        except ChatDynError as e:
            ap.error(f"--low-level: {e}")
    if args.task is not None:
        cfg = dataclasses.replace(cfg, task=args.task)
    cfg = dataclasses.replace(cfg, hierarchy=args.hierarchy, low_level=str(args.low_level or ""),
                              **({"latent_dim": args.latent_dim} if args.latent_dim else {}))
    t0 = time.time()
    try:
        trainer = ppo.make_train(cfg, devices=devices)
    except par.DeviceCountError as e:
        ap.error(f"--devices {len(devices)}: {e}")
    except ChatDynError as e:
        ap.error(str(e))
    except ValueError as e:  # the env's checks of its config's words (init_sampling, path_start_speed, pd_offset, ...)
        ap.error(f"env config: {e}")
    log = JsonLines(args.log)

    warm = None
    if args.init_policy is not None:
        from chatdyn.pedestrian import executor

        try:
            warm = ppo.warm_start_from(executor.load_policy(args.init_policy), cfg)
        except ChatDynError as e:
            ap.error(f"--init-policy {args.init_policy}: {e}")
    resumed = checkpoint.latest_step(args.ckpt)
    print(f"config {args.config}: {cfg.num_envs} envs x {cfg.rollout_len} steps, policy {cfg.policy_hidden}, "
          f"value {cfg.value_hidden}, disc {cfg.disc_hidden}, task {cfg.task}, hierarchy {cfg.hierarchy}; "
          f"{len(devices)} device(s); "
          + (f"resuming from iteration {resumed}" if resumed is not None else
             f"warm start from {args.init_policy} (policy held {cfg.policy_warmup} iterations)" if warm else
             "from scratch"), flush=True)
    learner, history = trainer.train(jax.random.PRNGKey(cfg.seed), ckpt_dir=str(args.ckpt), minutes=args.minutes,
                                     iterations=args.iterations, log=log, keep=args.keep, warm_start=warm)
    log.close()
    print(f"done: iteration {int(learner.iteration)} after {time.time() - t0:.0f} s on {jax.devices()[0]}", flush=True)
    if args.export and jax.process_index() == 0:
        from chatdyn.pedestrian import latent

        payload = {"policy": learner.export_policy, "obs_stats": normalize.to_stored(learner.obs_stats)}
        extra_meta = {}
        if cfg.hierarchy == "high":  # self-contained: the executor needs the frozen low level too
            payload["low"] = latent.low_level_payload(trainer.env.low)
        if cfg.hierarchy == "pulse":
            from chatdyn.pedestrian import pulse

            payload["low"], extra_meta["low_level"] = pulse.student_payload(trainer.env.low)
        if cfg.hierarchy == "skill":  # the high level's style critic (frozen there)
            payload["disc"] = learner.disc
        checkpoint.save_params(args.export, payload,
                               meta={"command": " ".join(sys.argv), "iteration": int(learner.iteration),
                                     "config": dataclasses.asdict(cfg), "device": str(jax.devices()[0]),
                                     "devices": len(devices), **extra_meta})
    return 0


if __name__ == "__main__":
    sys.exit(main())
