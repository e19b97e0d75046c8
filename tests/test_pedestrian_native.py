"""Native (C MuJoCo) pedestrian rollout against the MJX env and executor.

Fast tests run the native path only (no MJX compile). The slow ones compile MJX once per fixture: one
64-frame env (reset + 15 fixed-action steps, shared by the start-state and open-loop tests) and the
executor's batch-8 rollout for the closed-loop comparison.
"""

import inspect
import sys
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

from chatdyn.errors import ChatDynError, PlanError
from chatdyn.map import data_dir

HAVE_DATA = (data_dir() / "motions").exists()
pytestmark = pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))

N_FRAMES = 64
OPEN_LOOP_STEPS = 15
BOUND_15 = 0.25  # m, pelvis gap after 15 open-loop steps (measured 0.08 from frames of the recorded walk, 0.16 from
# the speed-matched start frames of session 26: random actions after a contact diverge fast; closed-loop agreement
# is the eval's, MJX against C MuJoCo)
FOLLOW_TOL = 0.03  # m, |mean following error native - MJX| over the paths up in both (measured 0.009 of 0.12)


@pytest.fixture(scope="session")
def policy():
    """The shipped (hierarchical) policy if present, else a fresh direct-PD init of the default env's layout."""
    from chatdyn.pedestrian import executor
    from chatdyn.pedestrian import humanoid as H
    from chatdyn.pedestrian.env import EnvConfig
    from chatdyn.pedestrian.native import native_env
    from chatdyn.rl import normalize
    from chatdyn.rl.networks import make_mlp

    if executor.WEIGHTS.exists():
        return executor.load_policy(executor.WEIGHTS)
    cfg = EnvConfig()
    obs_size = native_env(executor.rollout_env_config(cfg, N_FRAMES)).obs_size
    net = make_mlp((64, 64), H.NUM_JOINTS, act="relu", out_scale=0.01)
    mlp = net.init(jax.random.PRNGKey(0), np.zeros(obs_size, np.float32))
    return executor.as_policy({"policy": {"mlp": mlp, "log_std": np.zeros(H.NUM_JOINTS, np.float32)},
                               "obs_stats": normalize.init(obs_size)}, cfg)


def _env(policy, n_frames=N_FRAMES):
    from chatdyn.pedestrian import executor
    from chatdyn.pedestrian.native import native_env

    return native_env(executor.rollout_env_config(policy.env_config, n_frames))


def _paths(path_len: int) -> np.ndarray:
    """Four padded paths: straight walk, diagonal, a circle arc, standing still."""
    t = np.arange(path_len) / 30.0
    return np.stack([np.stack([1.2 * t, 0 * t], 1), np.stack([-0.8 * t, 0.5 * t], 1) + [2.0, 3.0],
                     np.stack([3 * np.cos(0.3 * t), 3 * np.sin(0.3 * t)], 1), np.zeros((path_len, 2)) + [1.0, -1.0]]
                    ).astype(np.float32)


# -- fast: native only ---------------------------------------------------------------------------------
def test_native_rollout_layout_without_mjx(policy, monkeypatch):
    from mujoco import mjx

    from chatdyn.pedestrian import native

    def forbidden(*a, **k):
        raise AssertionError("the native rollout must not touch MJX")

    for name in ("step", "forward", "kinematics", "put_model", "put_data", "make_data"):
        monkeypatch.setattr(mjx, name, forbidden)
    compile_s = []

    def on_compile(name, secs, **kw):
        if name.endswith("backend_compile_duration"):
            compile_s.append(secs)

    env = _env(policy)
    paths = _paths(env.path_len)[:3]
    jax.monitoring.register_event_duration_secs_listener(on_compile)
    try:
        rec = native.rollout_native(policy, paths, N_FRAMES, jax.random.PRNGKey(1))
    finally:
        jax.monitoring.unregister_event_duration_listener(on_compile)
    # a cold call compiles 6 small programs (key handling, array staging, the batched policy), ~1 s in all;
    # the MJX physics alone would be ~70 s
    assert len(compile_s) <= 8 and sum(compile_s) < 10.0, compile_s
    shapes = {"qpos": (35,), "qvel": (34,), "xpos": (15, 3), "xquat": (15, 4), "fell": ()}
    assert set(rec) == set(shapes)
    for k, tail in shapes.items():
        assert rec[k].shape == (3, N_FRAMES, *tail), k
        assert rec[k].dtype == (bool if k == "fell" else np.float32), k
        assert np.isfinite(rec[k]).all(), k
    assert not rec["fell"][:, 0].any()
    np.testing.assert_allclose(rec["xpos"][:, 0, 0, :2], paths[:, 0], atol=1e-5)  # starts on the path
    np.testing.assert_allclose(rec["qpos"][:, :, :3], rec["xpos"][:, :, 0], atol=0.2)  # root qpos ~ pelvis body
    assert rec["xpos"][:, 0, :, 2].min() > -0.01  # standing on, not in, the floor
    np.testing.assert_allclose(np.linalg.norm(rec["xquat"], axis=-1), 1.0, atol=1e-4)
    # deterministic, and per-pedestrian keys as executor.rollout splits them give the same starts
    keys = jax.random.split(jax.random.PRNGKey(1), 4)[:3]
    again = native.rollout_native(policy, paths, N_FRAMES, keys)
    for k in rec:
        np.testing.assert_array_equal(again[k], rec[k], err_msg=k)


def test_blow_up_keeps_the_last_good_state(policy):
    import dataclasses

    from chatdyn.pedestrian import native

    env = _env(policy)
    qpos, qvel = native.start_states(env, _paths(env.path_len)[:1], jax.random.split(jax.random.PRNGKey(0), 1))
    m = env.mj_model
    d, backup = mujoco.MjData(m), mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.ctrl[:] = qpos[0], qvel[0], qpos[0, 7:]
    mujoco.mj_forward(m, d)
    # a NaN velocity: C MuJoCo would reset to the model's default pose; the env's rule keeps the last state
    d.qvel[10] = np.nan
    before = d.qpos.copy()
    assert native.control_step(env, d, backup, env.act_mid) is True
    np.testing.assert_array_equal(d.qpos, before)
    assert np.isnan(d.qvel[10])
    d.qvel[10] = 0.0
    # |qvel| above blowup_qvel counts as blown up too; a sane step does not
    tight = dataclasses.replace(env, cfg=dataclasses.replace(env.cfg, blowup_qvel=1e-3))
    assert native.control_step(tight, d, backup, env.act_mid) is True
    np.testing.assert_array_equal(d.qpos, before)
    assert native.control_step(env, d, backup, env.act_mid) is False
    assert not np.array_equal(d.qpos, before)
    # the per-physics-step clip: an upward launch is capped at max_root_up_vel, hinges at max_joint_vel
    d.qvel[2], d.qvel[20] = 50.0, -300.0
    native.control_step(env, d, backup, env.act_mid)
    assert d.qvel[2] <= env.cfg.max_root_up_vel + 1e-9 and abs(d.qvel[20]) <= env.cfg.max_joint_vel + 1e-6


def test_bad_input_is_a_clear_error(policy):
    import dataclasses

    from chatdyn.pedestrian import native
    from chatdyn.pedestrian.env import EnvConfig

    env = _env(policy)
    with pytest.raises(PlanError, match=rf"expected finite paths \(N, {env.path_len}, 2\)"):
        native.rollout_native(policy, np.zeros((2, 10, 2)), N_FRAMES, jax.random.PRNGKey(0))
    bad = _paths(env.path_len)[:1].copy()
    bad[0, 5, 0] = np.nan
    with pytest.raises(PlanError, match="finite"):
        native.rollout_native(policy, bad, N_FRAMES, jax.random.PRNGKey(0))
    other = dataclasses.replace(policy, env_config=dataclasses.replace(EnvConfig(), traj_points=3))
    with pytest.raises(ChatDynError, match="trained with another EnvConfig"):
        native.rollout_native(other, _paths(_env(other).path_len)[:1], N_FRAMES, jax.random.PRNGKey(0))
    with pytest.raises(ChatDynError, match="key must be"):
        native.rollout_native(policy, _paths(env.path_len)[:2], N_FRAMES, jax.random.split(jax.random.PRNGKey(0), 3))


def test_start_velocities_follow_the_path_start_speed(policy):
    import dataclasses

    from chatdyn.pedestrian import executor, native

    env = _env(policy)
    assert env.cfg.rest_start_vel_scale == executor.REST_START_VEL_SCALE < 1  # the executor's rollouts scale
    lo, hi = executor.START_VEL_SCALE
    assert (env.cfg.start_vel_scale_min, env.cfg.start_vel_scale_max) == (lo, hi) and lo <= 1 < hi
    full = native.native_env(dataclasses.replace(env.cfg, rest_start_vel_scale=1.0, start_vel_scale_min=1.0,
                                                 start_vel_scale_max=1.0))
    paths = _paths(env.path_len)
    t = np.arange(env.path_len) / 30.0
    paths = np.concatenate([paths, np.stack([3.0 * t, 0 * t], 1)[None], np.stack([0.2 * t, 0 * t], 1)[None]])
    keys = jax.random.split(jax.random.PRNGKey(3), len(paths))
    (q, v), (q1, v1) = native.start_states(env, paths, keys), native.start_states(full, paths, keys)
    np.testing.assert_array_equal(q, q1)  # poses are untouched
    for i in (3, 5):  # standing still, and 0.2 m/s: both start at rest
        np.testing.assert_allclose(v[i], executor.REST_START_VEL_SCALE * v1[i])
    frame_speed = np.linalg.norm(v1[:, :2], axis=1)
    assert (frame_speed > 0.7).all()  # the start frames are walks (the slowest: the walk played at 0.8x)
    path_speed = np.linalg.norm(paths[:, 10] - paths[:, 0], axis=1) * 3  # over the first third of a second
    for i in (0, 1, 2, 4):  # moving starts: scaled toward the path's speed, within [lo, hi]
        want = np.clip(path_speed[i] / frame_speed[i], lo, hi)
        np.testing.assert_allclose(v[i], want * v1[i], rtol=1e-6, atol=1e-9)
    assert np.linalg.norm(v[4, :2]) == pytest.approx(hi * frame_speed[4])  # 3 m/s: clipped at hi, still slower


# -- slow: against MJX ---------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def mjx_open_loop(policy):
    """MJX env.reset on four paths, then OPEN_LOOP_STEPS env.steps with fixed random actions (one compile)."""
    import jax.numpy as jnp

    from chatdyn.pedestrian import executor
    from chatdyn.pedestrian.env import PedestrianEnv

    env = PedestrianEnv(executor.start_library(), executor.rollout_env_config(policy.env_config, N_FRAMES))
    paths = _paths(env.path_len)
    keys = jax.random.split(jax.random.PRNGKey(7), len(paths))
    actions = np.clip(np.random.default_rng(0).normal(size=(OPEN_LOOP_STEPS, len(paths), env.action_size)) * 0.3,
                      -1, 1).astype(np.float32)

    @jax.jit
    def run(keys, paths, actions):
        s0 = jax.vmap(env.reset)(keys, paths)

        def one(s, a):
            s = jax.vmap(env.step)(s, a)
            d = s.pipeline_state
            return s, {"qpos": d.qpos, "pelvis": d.xpos[:, 1], "blown_up": s.metrics["blown_up"]}

        _, steps = jax.lax.scan(one, s0, actions)
        d0 = s0.pipeline_state
        return {"qpos": d0.qpos, "qvel": d0.qvel, "obs": s0.obs}, steps

    start, steps = jax.device_get(run(keys, jnp.asarray(paths), actions))
    return paths, keys, actions, start, steps


@pytest.mark.slow
def test_start_state_and_observation_match_env_reset(policy, mjx_open_loop):
    from chatdyn.pedestrian import native

    paths, keys, _, start, _ = mjx_open_loop
    env = _env(policy)
    qpos, qvel = native.start_states(env, paths, keys)
    np.testing.assert_allclose(qpos, start["qpos"], atol=1e-5)
    np.testing.assert_allclose(qvel, start["qvel"], atol=1e-5)
    # the batched native observation on the forward-ed MjData equals the env's _observe
    m = env.mj_model
    ds = [mujoco.MjData(m) for _ in paths]
    for d, q, v in zip(ds, qpos, qvel):
        d.qpos[:], d.qvel[:], d.ctrl[:] = q, v, q[7:]
        mujoco.mj_forward(m, d)
    cfg = env.cfg
    act = native._act_fn(policy.hidden, env.action_size, cfg.traj_points, cfg.traj_stride,
                         cfg.task_slots + cfg.task_kinds, policy.low_key, activation=policy.activation)
    stack = lambda f: np.stack([f(d) for d in ds]).astype(np.float32)  # noqa: E731
    _, obs, clock = act(policy.tree(), policy.obs_stats, stack(lambda d: d.xpos), stack(lambda d: d.xquat),
                        stack(lambda d: d.cvel), stack(lambda d: d.subtree_com[1]), paths,
                        np.zeros(len(paths), np.int32), np.bool_(True))
    assert np.asarray(clock).tolist() == [0] * len(paths)  # frame 0 is observed at the path's start
    np.testing.assert_allclose(np.asarray(obs), start["obs"], atol=2e-4)


@pytest.mark.slow
def test_open_loop_physics_tracks_mjx(policy, mjx_open_loop):
    from chatdyn.pedestrian import native

    paths, keys, actions, _, steps = mjx_open_loop
    env = _env(policy)
    qpos, qvel = native.start_states(env, paths, keys)
    m = env.mj_model
    ds, backups = [mujoco.MjData(m) for _ in paths], [mujoco.MjData(m) for _ in paths]
    for d, q, v in zip(ds, qpos, qvel):
        d.qpos[:], d.qvel[:], d.ctrl[:] = q, v, q[7:]
        mujoco.mj_forward(m, d)
    err = np.zeros((len(actions), len(paths)))
    touched = np.zeros((len(actions), len(paths)), bool)  # C MuJoCo had a contact at the end of the step
    for t, a in enumerate(actions):
        target = env.act_mid + env.act_half * env.cfg.action_scale * np.clip(a, -1, 1)
        for i, d in enumerate(ds):
            assert not native.control_step(env, d, backups[i], target[i])
            err[t, i] = np.linalg.norm(d.xpos[1] - steps["pelvis"][t, i])
            touched[t, i] = d.ncon > 0
    assert not steps["blown_up"].any()
    print("pelvis distance native vs MJX (mm), step x path:\n", np.round(1000 * err, 2))
    # Until a foot touches the floor both integrate the same smooth dynamics: float32 noise only.
    airborne = np.cumsum(touched, axis=0) == 0
    assert airborne[0].any() and err[airborne].max() < 1e-4, err[airborne]
    # With contacts the two differ by construction (native.py's module doc: MJX keeps only box corners within
    # 1 mm of the deepest one, C MuJoCo all penetrating corners), so the gap grows from the first foot
    # contact; measured up to 80-160 mm after 15 steps (0.5 s) of these random actions.
    assert err.max() < BOUND_15, err.max(axis=1)


@pytest.fixture(scope="session")
def closed_loop(policy):
    """Mean following error per path of MJX and native rollouts over 8 held-out 10 s paths."""
    import pedestrian_eval

    from chatdyn.pedestrian import executor, native

    raw = pedestrian_eval.heldout_paths(8, 10.0, seed=11)
    key = jax.random.PRNGKey(3)
    kw = {"backend": "mjx"} if "backend" in inspect.signature(executor.rollout).parameters else {}
    mjx_rec = executor.rollout(policy, list(raw), key, lead=0, **kw)  # no run-up: both start from the same state
    n_frames = mjx_rec["xpos"].shape[1]
    env = _env(policy, n_frames)
    padded = np.stack([executor.extend_path(np.asarray(p, np.float32), env.path_len) for p in raw])  # as rollout pads
    nat_rec = native.rollout_native(policy, padded, n_frames, key)
    m = raw.shape[1]
    err = lambda r: np.linalg.norm(r["xpos"][:, :m, 0, :2] - raw, axis=-1).mean(axis=1)  # noqa: E731
    return mjx_rec, nat_rec, err(mjx_rec), err(nat_rec)


@pytest.mark.slow
def test_closed_loop_follow_error_matches_mjx(closed_loop):
    mjx_rec, nat_rec, e_mjx, e_nat = closed_loop
    assert set(nat_rec) == set(mjx_rec)
    for k in mjx_rec:
        assert nat_rec[k].shape == mjx_rec[k].shape and nat_rec[k].dtype == mjx_rec[k].dtype, k
        assert np.isfinite(nat_rec[k]).all(), k
    np.testing.assert_allclose(nat_rec["qpos"][:, 0], mjx_rec["qpos"][:, 0], atol=1e-5)  # same starts
    print(f"mean follow error: MJX {e_mjx.mean():.4f} m, native {e_nat.mean():.4f} m; per path", e_mjx, e_nat)
    # contacts differ (native.py's module doc), so paths differ in detail; the policy must follow as well
    # where it stays up in both (a fall is chaotic: one path falling in one engine and not the other
    # moves an 8-path mean by ~0.25 m), and fall about as often
    up = ~nat_rec["fell"].any(axis=1) & ~mjx_rec["fell"].any(axis=1)
    assert up.sum() >= 5, (nat_rec["fell"].any(axis=1), mjx_rec["fell"].any(axis=1))
    assert abs(e_nat[up].mean() - e_mjx[up].mean()) < FOLLOW_TOL, (e_mjx, e_nat, up)
    assert nat_rec["fell"].any(axis=1).sum() <= mjx_rec["fell"].any(axis=1).sum() + 1
