"""Distil a trained pedestrian teacher into PULSE's encoder -> Gaussian latent -> decoder (with a learned prior).

    python train/distill_pedestrian.py --teacher imitator.msgpack --config tiny --ckpt /tmp/pulse --iterations 2
    python train/distill_pedestrian.py --teacher imitator.msgpack --config full --ckpt train/checkpoints/pulse \
        --minutes 8 --log eval/results/pedestrian_distill_log.jsonl --export train/checkpoints/pulse/student.msgpack

The teacher is a direct-PD export of train_pedestrian.py (or one of its training checkpoints): a motion imitator
(--task imitate: distilled on the imitation env) or a path follower (distilled on the path env); its env config
is the distillation's. Each call restores the newest checkpoint in --ckpt (if any), runs DAgger iterations for
--minutes (wall clock, compile included) or --iterations, checkpoints every `checkpoint_every` iterations and at
the end (keeping the newest --keep), prints one JSON line of metrics per iteration and a summary line, and with
--export writes the student (chatdyn.pedestrian.pulse.load_student reads it). See chatdyn/pedestrian/pulse.py.

--set FIELD=VALUE changes a DistillConfig field for this call (e.g. --set kl_weight=0.005); a resumed run takes
the new value. The export is a moving average of the weights (ema_decay, 0.98 by default; --set ema_decay=0
exports the last iterate instead). --init-student FILE starts an empty --ckpt from an exported student's weights
(fresh Adam moments, the file's iteration count), to go on from an export whose checkpoint is gone.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="PULSE distillation of a pedestrian teacher (resumable)")
    ap.add_argument("--teacher", type=Path, required=True,
                    help="the teacher: a direct-PD export (or training checkpoint) of train_pedestrian.py")
    ap.add_argument("--config", choices=["tiny", "full"], default="tiny")
    ap.add_argument("--ckpt", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=None)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--export", type=Path, default=None, help="write the student weights (msgpack) at the end")
    ap.add_argument("--log", type=Path, default=None, help="append one JSON line per iteration")
    ap.add_argument("--keep", type=int, default=2, help="checkpoints kept in --ckpt")
    ap.add_argument("--init-student", type=Path, default=None,
                    help="an empty --ckpt starts from this exported student's weights (ignored when resuming)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a DistillConfig field (repeatable; a resumed run takes the new value)")
    args = ap.parse_args(argv)
    if (args.minutes is None) == (args.iterations is None):
        ap.error("give one of --minutes or --iterations")
    if (args.iterations is not None and args.iterations < 0) or (args.minutes is not None and args.minutes < 0):
        ap.error("--minutes and --iterations must be >= 0")
    if not args.teacher.exists():
        ap.error(f"--teacher {args.teacher}: no such file")
    if args.init_student is not None and not args.init_student.exists():
        ap.error(f"--init-student {args.init_student}: no such file")

    import jax

    from chatdyn.compile_cache import enable_compile_cache
    from chatdyn.errors import ChatDynError
    from chatdyn.pedestrian import pulse
    from chatdyn.rl import checkpoint
    from chatdyn.rl.loop import JsonLines
    from chatdyn.rl.overrides import apply_overrides

    enable_compile_cache()  # a resumed call on a warm machine loads the iteration's compile from disk
    try:
        cfg = apply_overrides(pulse.CONFIGS[args.config], args.set)
    except ValueError as e:
        ap.error(f"--set: {e}")
    t0 = time.time()
    try:
        distiller = pulse.make_distill(cfg, args.teacher)
    except ChatDynError as e:
        ap.error(str(e))
    except ValueError as e:  # the env's checks of its config's words
        ap.error(f"teacher env config: {e}")
    log = JsonLines(args.log)

    resumed = checkpoint.latest_step(args.ckpt)
    print(f"config {args.config}: {cfg.num_envs} envs x {cfg.rollout_len} steps, latent {cfg.latent_dim}, encoder "
          f"{cfg.encoder_hidden}, prior {cfg.prior_hidden}, decoder {cfg.decoder_hidden}; teacher {args.teacher} "
          f"(task {distiller.teacher_task}, policy {distiller.teacher.hidden}); "
          + (f"resuming from iteration {resumed}" if resumed is not None else
             f"from the student {args.init_student}" if args.init_student else "from scratch")
          + (f"; exporting the weights' moving average (decay {cfg.ema_decay})" if cfg.ema_decay else ""),
          file=sys.stderr, flush=True)
    try:
        state, history = distiller.train(jax.random.PRNGKey(cfg.seed), ckpt_dir=str(args.ckpt), minutes=args.minutes,
                                         iterations=args.iterations, log=log, keep=args.keep,
                                         init_student=args.init_student)
    except ChatDynError as e:
        ap.error(str(e))
    finally:
        log.close()
    command = "python train/distill_pedestrian.py " + " ".join(sys.argv[1:] if argv is None else argv)
    if args.export:
        distiller.export(args.export, state, command=command)
    last = history[-1] if history else {}
    print(json.dumps({"done": True, "iteration": int(state.iteration), "iterations_run": len(history),
                      "wall_s": round(time.time() - t0, 1), "device": str(jax.devices()[0]),
                      **{k: last[k] for k in ("action_mse", "fresh_mse", "kl", "deviation", "fell") if k in last},
                      "export": str(args.export) if args.export else None}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
