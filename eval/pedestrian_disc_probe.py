"""Probe: does the style reward still tell a policy which way the clips lie once the discriminator is sure?

    python eval/pedestrian_disc_probe.py --paths 64 --steps 2000

A discriminator of the training's layout and regularisation (amp.disc_loss: gradient penalty 5, logit and weight
regularisation, TrainConfig.disc_hidden) is fitted, once per loss (TrainConfig.disc_loss), to a fixed set: the
library's windows (the trainer's "mixed" expert sampling) against windows of the shipped policy's own rollouts
(C MuJoCo, held-out paths of the eval set, frames before a fall). Then, on the policy's windows: D, the style reward,
the share of windows whose reward has no gradient at all, and how well the reward's gradient points from each window
toward the clips' mean (cosine, over all features and over the arms' alone: shoulder and elbow angles and the hands'
positions, where session 10 found the discriminator's main cue), and the style reward by the window's root speed.
`--time-scales 0.8,1.25` gives the expert side the training library with those playback speeds added
(EnvConfig.clip_time_scales). This is a fixed-policy probe: it shows what signal each loss leaves the policy at the
point where training sat, not how a run with it will go.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, str(Path(__file__).resolve().parent))
import pedestrian_eval as PE  # noqa: E402

from chatdyn.pedestrian import amp  # noqa: E402
from chatdyn.pedestrian import executor as X  # noqa: E402
from chatdyn.pedestrian import features as Fe  # noqa: E402
from chatdyn.pedestrian import humanoid as H  # noqa: E402
from chatdyn.pedestrian.ppo import FULL, expert_window_weights  # noqa: E402

ARM_JOINTS = [n for n in H.JOINT_NAMES if "shoulder" in n or "elbow" in n]
SPEED_BINS = (0.0, 1.0, 1.5, 2.0, 2.5, np.inf)  # m/s, a window's mean root speed


def arm_feature_mask() -> np.ndarray:
    """(AMP_FEATURE_SIZE,) True on the arms' features (layout of features.amp_features)."""
    mask = np.zeros(Fe.AMP_FEATURE_SIZE, bool)
    joints = 13 + np.array([H.JOINT_NAMES.index(n) for n in ARM_JOINTS])
    mask[joints] = True
    keys = 13 + 2 * H.NUM_JOINTS
    for k, body in enumerate(H.KEY_BODY_IDS):
        if "hand" in H.BODY_NAMES[body]:
            mask[keys + 3 * k: keys + 3 * k + 3] = True
    return mask


def policy_windows(weights: Path, paths: int, window: int) -> np.ndarray:
    """(N, window * F) raw AMP feature windows of the policy's upright frames on held-out paths."""
    policy = X.load_policy(weights)
    p = PE.heldout_paths(paths, 10.0, 0)
    rec = X.rollout(policy, list(p), jax.random.PRNGKey(0), backend="native")
    n = p.shape[1]
    feats = jax.jit(jax.vmap(jax.vmap(Fe.amp_features)))(rec["qpos"][:, :n], rec["qvel"][:, :n], rec["xpos"][:, :n])
    feats = np.asarray(feats)
    upright = ~np.logical_or.accumulate(rec["fell"][:, :n], axis=1)
    out = []
    for f, ok in zip(feats, upright):
        last = int(ok.sum())  # frames before the first fall
        out.extend(f[t:t + window].reshape(-1) for t in range(1, last - window + 1))  # frame 0: the start pose
    return np.asarray(out, np.float32)


def fit(kind: str, expert: jnp.ndarray, expert_p: jnp.ndarray, policy: jnp.ndarray, steps: int, batch: int,
        lr: float, seed: int):
    disc = amp.make_discriminator(FULL.disc_hidden)
    params = disc.init(jax.random.PRNGKey(seed), expert[:1])
    opt = optax.adam(lr)

    @jax.jit
    def step(carry, key):
        params, st = carry
        ke, kp = jax.random.split(key)
        e = expert[jax.random.choice(ke, expert.shape[0], (batch,), p=expert_p)]
        p = policy[jax.random.randint(kp, (batch,), 0, policy.shape[0])]
        (_, m), g = jax.value_and_grad(lambda q: amp.disc_loss(disc, q, e, p, FULL.disc_grad_penalty, kind=kind),
                                       has_aux=True)(params)
        up, st = opt.update(g, st)
        return (optax.apply_updates(params, up), st), m

    carry = (params, opt.init(params))
    for k in jax.random.split(jax.random.PRNGKey(seed + 1), steps):
        carry, m = step(carry, k)
    return disc, carry[0]


def signal(kind: str, disc, params, expert: np.ndarray, policy: jnp.ndarray, arms: np.ndarray,
           speed: np.ndarray) -> dict:
    """D and the style reward on the policy's windows (by their root speed), and what the reward's gradient says."""
    reward = lambda x: amp.style_reward(disc, params, x[None], kind)[0]  # noqa: E731
    g = np.asarray(jax.jit(jax.vmap(jax.grad(reward)))(policy))
    r = np.asarray(jax.jit(jax.vmap(reward))(policy))
    bins = np.digitize(speed, SPEED_BINS[1:-1])
    by_speed = {f"{lo:g}-{hi:g}": {"windows": int((bins == i).sum()),
                                   "style_reward": float(r[bins == i].mean()) if (bins == i).any() else None}
                for i, (lo, hi) in enumerate(zip(SPEED_BINS[:-1], SPEED_BINS[1:]))}
    toward = np.asarray(expert.mean(0))[None] - np.asarray(policy)  # from each window to the clips' mean

    def cos(a, b):
        na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        ok = na > 1e-12
        return float(np.mean(np.sum(a[ok] * b[ok], axis=1) / (na[ok] * nb[ok]))) if ok.any() else float("nan")

    d_pol = np.asarray(disc.apply(params, policy)[..., 0])
    d_exp = np.asarray(disc.apply(params, jnp.asarray(expert[:: max(1, len(expert) // 4096)]))[..., 0])
    return {"D_expert": float(d_exp.mean()), "D_policy": float(d_pol.mean()),
            "style_reward_policy": float(r.mean()), "style_reward_by_speed": by_speed,
            "share_no_gradient": float(np.mean(np.linalg.norm(g, axis=1) <= 1e-12)),
            "cos_toward_clips": cos(g, toward), "cos_toward_clips_arms": cos(g[:, arms], toward[:, arms]),
            "gradient_norm_mean": float(np.linalg.norm(g, axis=1).mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", type=Path, default=Path("src/chatdyn/pedestrian/weights/direct_pd.msgpack"))
    ap.add_argument("--paths", type=int, default=64)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-scales", default="", help="expert library playback speeds to add, e.g. 0.8,1.25")
    ap.add_argument("--out", type=Path, default=Path("eval/results/pedestrian_disc_probe.json"))
    args = ap.parse_args(argv)
    from chatdyn.pedestrian.motion.library import load_default_library

    t0 = time.time()
    W = FULL.amp_window
    scales = tuple(float(x) for x in args.time_scales.split(",") if x.strip())
    lib = load_default_library(time_scales=scales)
    # the trainer normalises with the statistics of its own (here possibly time-scaled) library
    feats = amp.expert_features(lib)
    mean, std = feats.mean(0), feats.std(0) + 1e-3  # the trainer's normalisation
    starts = lib.window_starts(W)
    expert = np.asarray(amp.windows(jnp.asarray((feats - mean) / std), jnp.asarray(starts), W))
    expert_p = expert_window_weights(lib, starts, "mixed")
    raw = policy_windows(args.weights, args.paths, W).reshape(-1, W, Fe.AMP_FEATURE_SIZE)
    speed = np.linalg.norm(raw[:, :, 7:9], axis=-1).mean(1)  # features 7-9: root velocity in the heading frame
    pol = (raw - mean) / std
    pol = jnp.asarray(pol.reshape(pol.shape[0], -1), jnp.float32)
    arms = np.tile(arm_feature_mask(), W)
    print(f"{len(expert)} expert windows, {pol.shape[0]} policy windows ({time.time() - t0:.0f} s)", flush=True)
    result = {"command": "python eval/pedestrian_disc_probe.py " + " ".join(argv or sys.argv[1:]),
              "weights": str(args.weights), "time_scales": list(scales), "expert_windows": int(len(expert)),
              "policy_windows": int(pol.shape[0]), "steps": args.steps,
              "batch": args.batch, "lr": args.lr, "disc_hidden": list(FULL.disc_hidden), "losses": {}}
    for kind in amp.DISC_LOSSES:
        t = time.time()
        disc, params = fit(kind, jnp.asarray(expert, jnp.float32), jnp.asarray(expert_p, jnp.float32), pol,
                           args.steps, args.batch, args.lr, args.seed)
        result["losses"][kind] = signal(kind, disc, params, expert, pol, arms, speed)
        print(kind, f"{time.time() - t:.0f} s", json.dumps(result["losses"][kind]), flush=True)
    result["wall_s"] = round(time.time() - t0, 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
