"""Probe: can the shipped direct-PD policy be distilled into the hierarchical form without losing tracking?

    python eval/pedestrian_distill_probe.py --latent 32 --rounds 3 --paths 128 --eval-paths 256

The student is the executor's hierarchical Policy: an encoder (full observation -> raw latent, put on the unit
sphere by latent.unit) and a decoder LowLevel (proprioception + latent -> PD action), i.e. what latent.py's
high level over a skill space runs. It is fitted by behaviour cloning on the teacher's rollouts (small action
noise to widen the states seen), then DAgger rounds: the student's own rollouts, labelled by the teacher.
Everything runs on C MuJoCo (pedestrian/native.py) on CPU; the evaluation is pedestrian_eval.evaluate on the
first held-out paths of the eval set (seed 0), teacher and student on the same paths.

This measures whether a latent bottleneck distilled from a trained controller keeps its tracking (the route of
PULSE, which PACER+ builds on), against pretraining the latent space by ASE-style RL (the skill lineage, see
eval/results/pedestrian_runs.md). It trains nothing that ships: the teacher is a path follower, so its latent
space covers locomotion only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax

sys.path.insert(0, str(Path(__file__).resolve().parent))
import pedestrian_eval as PE  # noqa: E402

from chatdyn.pedestrian import executor as X  # noqa: E402
from chatdyn.pedestrian import features as Fe  # noqa: E402
from chatdyn.pedestrian import latent as LT  # noqa: E402
from chatdyn.pedestrian import native as N  # noqa: E402
from chatdyn.rl import normalize as NZ  # noqa: E402
from chatdyn.rl.networks import make_mlp  # noqa: E402

N_FRAMES = 320  # 10 s paths padded to the executor's frame multiple
ENC, DEC = (512, 256), (1024, 512)
BATCH = 512


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", default="src/chatdyn/pedestrian/weights/direct_pd.msgpack")
    ap.add_argument("--latent", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=3, help="DAgger rounds after behaviour cloning")
    ap.add_argument("--paths", type=int, default=128, help="training paths per round (10 s each)")
    ap.add_argument("--eval-paths", type=int, default=256)
    ap.add_argument("--noise", type=float, default=0.03, help="action noise of the teacher's rollouts (0.1 fells half)")
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    args = ap.parse_args(argv)
    t0 = time.time()

    teacher = X.load_policy(args.weights)
    if teacher.low is not None:
        raise SystemExit(f"{args.weights}: the teacher must be a direct-PD policy")
    env = N.native_env(X.rollout_env_config(teacher.env_config, N_FRAMES))
    cfg, m, nu, P, lat = env.cfg, env.mj_model, env.action_size, Fe.PROPRIO_SIZE, args.latent
    ts = teacher.obs_stats
    teacher_act = jax.jit(X.make_actor(teacher.hidden, nu, None))
    # the decoder normalises proprioception as the teacher does; the unit latent is left as it is
    low_stats = NZ.RunningStats(ts.count, jnp.concatenate([ts.mean[:P], jnp.zeros(lat)]),
                                jnp.concatenate([ts.m2[:P], jnp.full(lat, ts.count)]))
    enc, dec = make_mlp(ENC, lat, out_scale=0.01), make_mlp(DEC, nu, out_scale=0.01)

    def student(p) -> X.Policy:
        low = LT.LowLevel({"mlp": p["dec"], "log_std": jnp.zeros(nu)}, low_stats, DEC, lat, nu)
        return X.Policy({"mlp": p["enc"], "log_std": jnp.zeros(lat)}, ts, teacher.env_config, {}, low)

    def collect(paths, key, pol, noise, seed=0):
        """pol's rollouts on C MuJoCo: observations and the teacher's actions on upright frames, fall share."""
        n = len(paths)
        paths = np.stack([X.extend_path(np.asarray(p, np.float32), env.path_len) for p in paths])
        q0, v0 = N.start_states(env, paths, jax.random.split(key, n))
        ds, backups = [mujoco.MjData(m) for _ in range(n)], [mujoco.MjData(m) for _ in range(n)]
        for d, q, v in zip(ds, q0, v0):
            d.qpos[:], d.qvel[:], d.ctrl[:] = q, v, q[7:]
            mujoco.mj_forward(m, d)
        act = N._act_fn(pol.hidden, nu, cfg.traj_points, cfg.traj_stride, cfg.task_slots + cfg.task_kinds,
                        pol.low_key, cfg.max_lead, pol.activation)
        nb = m.nbody
        xpos, xquat = np.zeros((n, nb, 3), np.float32), np.zeros((n, nb, 4), np.float32)
        cvel, com = np.zeros((n, nb, 6), np.float32), np.zeros((n, 3), np.float32)
        clock, upright = jnp.zeros(n, jnp.int32), np.ones(n, bool)
        obs_all, act_all = [], []
        rng = np.random.default_rng(seed)
        path_dev = jnp.asarray(paths)
        for t in range(N_FRAMES - 1):
            for i, d in enumerate(ds):
                xpos[i], xquat[i], cvel[i], com[i] = d.xpos, d.xquat, d.cvel, d.subtree_com[1]
            a, obs, clock = act(pol.tree(), pol.obs_stats, xpos, xquat, cvel, com, path_dev, clock, np.bool_(t == 0))
            label = np.clip(np.asarray(teacher_act(teacher.tree(), ts, obs)), -1, 1)
            obs_all.append(np.asarray(obs)[upright])  # a fallen humanoid's labels would teach nothing
            act_all.append(label[upright])
            a = np.asarray(a) + noise * rng.standard_normal(label.shape).astype(np.float32)
            target = env.act_mid + env.act_half * np.float32(cfg.action_scale) * np.clip(a, -1, 1)
            for i, d in enumerate(ds):
                N.control_step(env, d, backups[i], target[i])
                upright[i] &= not N._fallen(cfg, d)
        return np.concatenate(obs_all), np.concatenate(act_all), float(1 - upright.mean())

    def loss_fn(p, obs, target):
        z = LT.unit(enc.apply(p["enc"], NZ.normalize(ts, obs)))
        return jnp.mean((dec.apply(p["dec"], NZ.normalize(low_stats, LT.low_obs(obs, z))) - target) ** 2)

    opt = optax.adam(3e-4)

    @jax.jit
    def epoch(p, s, obs, target, key):
        nb = obs.shape[0] // BATCH
        perm = jax.random.permutation(key, obs.shape[0])[: nb * BATCH].reshape(nb, BATCH)

        def one(c, idx):
            p, s = c
            loss, g = jax.value_and_grad(loss_fn)(p, obs[idx], target[idx])
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), loss

        (p, s), losses = jax.lax.scan(one, (p, s), perm)
        return p, s, losses.mean()

    p = {"enc": enc.init(jax.random.PRNGKey(1), jnp.zeros(int(ts.mean.shape[0]))),
         "dec": dec.init(jax.random.PRNGKey(2), jnp.zeros(P + lat))}
    s = opt.init(p)
    obs, target, fell = collect(list(PE.heldout_paths(args.paths, 10, seed=11)), jax.random.PRNGKey(5), teacher,
                                args.noise)
    if obs.shape[0] < BATCH:
        raise SystemExit(f"only {obs.shape[0]} upright frames from the teacher: raise --paths")
    print(f"teacher rollouts: {obs.shape[0]} frames, falls {fell:.3f} ({time.time() - t0:.0f} s)", flush=True)
    rounds = []
    for r in range(args.rounds + 1):
        oj, tj = jnp.asarray(obs), jnp.asarray(target)
        epochs = 30 if r == 0 else 15
        for e in range(epochs):
            p, s, loss = epoch(p, s, oj, tj, jax.random.PRNGKey(100 * r + e))
        row = {"round": r, "samples": int(obs.shape[0]), "loss": float(loss)}
        if r < args.rounds:  # DAgger: the student's own states, the teacher's labels
            o2, t2, fell = collect(list(PE.heldout_paths(args.paths, 10, seed=20 + r)), jax.random.PRNGKey(6 + r),
                                   student(p), 0.0)
            obs, target = np.concatenate([obs, o2]), np.concatenate([target, t2])
            row["student_rollout_falls"] = fell
        rounds.append(row)
        print(row, f"({time.time() - t0:.0f} s)", flush=True)

    paths = PE.heldout_paths(args.eval_paths, 10, seed=0)
    keep = ("E_f", "E_path", "E_f_no_fall", "fall_rate")
    out = {"command": "python eval/pedestrian_distill_probe.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "latent": lat, "encoder": ENC, "decoder": DEC, "rounds": rounds}
    for name, pol in (("student", student(p)), ("teacher", teacher)):
        res, _ = PE.evaluate(pol, paths, 0, backend="native")
        out[name] = {k: PE._finite_or_null(res[k]) for k in keep}
        print(name, out[name], f"({time.time() - t0:.0f} s)", flush=True)
    out["wall_s"] = round(time.time() - t0, 1)
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
