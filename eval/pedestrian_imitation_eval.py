"""How well a motion imitator (train_pedestrian.py --task imitate) tracks the reference clips (PHC's metrics).

    python eval/pedestrian_imitation_eval.py --weights imitator.msgpack --out eval/results/pedestrian_imitation

Every clip of the imitator's training library (the default clips with their mirrors and time-scaled copies) is
tracked from evenly spaced start frames (--starts per clip, the first at frame 0), each for up to --seconds or to
the clip's end, all in one MJX batch, with the policy's mean action. A start fails when the humanoid falls or
its mean body distance to the reference exceeds 0.5 m (PHC's test); the rest succeed. Per clip and overall:
success rate, global MPJPE (mm, mean body distance to the reference), root-relative MPJPE (mm) and mean body
velocity error (m/s) over the tracked frames.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

FAIL_DISTANCE = 0.5  # m: PHC counts a clip failed beyond this mean body distance


def start_frames(lib, per_clip: int, n_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(library frame, clip index, steps to track) of `per_clip` evenly spaced starts in every clip."""
    frames, clips, steps = [], [], []
    for c, (s, n) in enumerate(zip(lib.clip_start, lib.clip_len)):
        n = int(n)
        room = max(n - 1 - n_steps, 0)  # starts late enough to run n_steps go only as far as the clip allows
        for k in range(per_clip):
            off = (room * k) // max(per_clip - 1, 1) if per_clip > 1 else 0
            frames.append(int(s) + off)
            clips.append(c)
            steps.append(min(n_steps, n - 1 - off))
    return np.asarray(frames), np.asarray(clips), np.asarray(steps)


def evaluate(weights: str, starts: int = 2, seconds: float = 10.0) -> dict:
    import jax

    from chatdyn.pedestrian import imitation as I
    from chatdyn.pedestrian.executor import make_actor
    from chatdyn.pedestrian.motion.library import load_default_library

    policy = I.load_imitator(weights)
    n_steps = int(round(seconds * policy.env_config.control_hz))
    cfg = dataclasses.replace(policy.env_config, imitation_max_error=FAIL_DISTANCE, episode_steps=max(n_steps, 1))
    lib = load_default_library(time_scales=cfg.clip_time_scales)
    env = I.make_imitation_env(cfg, lib)
    frames, clips, want = start_frames(lib, starts, n_steps)
    act = make_actor(policy.hidden, env.action_size, None)
    t0 = time.time()
    r = I.track_clips(env, act, policy.params, policy.obs_stats, frames, int(want.max()))
    wall = time.time() - t0
    # a start tracked past its own horizon (a clip shorter than the batch's) counts only up to it
    ok = (r["ended"] == 0) | (r["steps"] >= want)
    rows = []
    for c, name in enumerate(lib.names):
        m = clips == c
        rows.append({"clip": name, "starts": int(m.sum()), "success": float(ok[m].mean()),
                     "mpjpe_g_mm": float(np.nanmean(r["mpjpe_g"][m]) * 1000),
                     "mpjpe_l_mm": float(np.nanmean(r["mpjpe_l"][m]) * 1000),
                     "vel_err_m_s": float(np.nanmean(r["vel_err"][m]))})
    return {"weights": weights, "device": str(jax.devices()[0]), "starts_per_clip": starts, "seconds": seconds,
            "fail_distance_m": FAIL_DISTANCE, "wall_s": round(wall, 1), "iteration": policy.meta.get("iteration"),
            "success": float(ok.mean()), "mpjpe_g_mm": float(np.nanmean(r["mpjpe_g"]) * 1000),
            "mpjpe_l_mm": float(np.nanmean(r["mpjpe_l"]) * 1000), "vel_err_m_s": float(np.nanmean(r["vel_err"])),
            "frames_tracked": int(np.minimum(r["steps"], want).sum()), "clips": rows}


def markdown(res: dict, command: str) -> str:
    lines = ["# Motion imitator: tracking the reference clips", "", f"Command: `{command}`  ",
             f"Device: {res['device']}; weights {res['weights']} (iteration {res['iteration']}); "
             f"{res['starts_per_clip']} starts per clip, up to {res['seconds']} s each; a start fails on a fall or a "
             f"mean body distance over {res['fail_distance_m']} m; {res['frames_tracked']} frames; {res['wall_s']} s.", "",
             "| clip | starts | success | g-MPJPE (mm) | MPJPE (mm) | velocity error (m/s) |", "|---|---|---|---|---|---|"]
    for r in res["clips"] + [dict(clip="**all**", starts=sum(c["starts"] for c in res["clips"]), success=res["success"],
                                  mpjpe_g_mm=res["mpjpe_g_mm"], mpjpe_l_mm=res["mpjpe_l_mm"],
                                  vel_err_m_s=res["vel_err_m_s"])]:
        lines.append(f"| {r['clip']} | {r['starts']} | {100 * r['success']:.0f} % | {r['mpjpe_g_mm']:.0f} | "
                     f"{r['mpjpe_l_mm']:.0f} | {r['vel_err_m_s']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--starts", type=int, default=2, help="start frames per clip")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--out", default=None, help="write OUT.json and OUT.md")
    args = ap.parse_args(argv)
    if args.starts < 1 or args.seconds <= 0:
        ap.error("--starts must be >= 1 and --seconds > 0")
    from chatdyn.errors import ChatDynError

    try:
        res = evaluate(args.weights, args.starts, args.seconds)
    except ChatDynError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    md = markdown(res, "python eval/pedestrian_imitation_eval.py " + " ".join(argv or sys.argv[1:]))
    print(md)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out + ".json").write_text(json.dumps(res, indent=1))
        Path(args.out + ".md").write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
