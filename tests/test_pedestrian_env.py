"""Pedestrian MJX env: model facts, path generator, velocities, and one shared compiled reset/step."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from chatdyn.map import data_dir
from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian import humanoid as H
from chatdyn.pedestrian.env import (EnvConfig, PedestrianEnv, body_velocities, physics_model, random_path, select_data,
                                    select_state)

HAVE_DATA = (data_dir() / "motions").exists()


def test_model_layout_matches_amp_humanoid():
    m = H.model()
    assert (m.nq, m.nv, m.nu, m.nbody) == (35, 34, 28, 16)
    assert abs(m.body_subtreemass[1] - 48.9) < 0.1
    assert list(m.body_parentid[2:] - 1) == list(H.BODY_PARENTS[1:])
    # 30 Hz control over an integer number of physics steps
    assert abs(round(1 / (30 * m.opt.timestep)) * m.opt.timestep * 30 - 1) < 1e-3
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON and m.opt.iterations <= 4
    # contacts: body geoms touch the floor, never each other, except the explicit shin pair
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    for g in range(m.ngeom):
        if g != floor:
            assert not (m.geom_contype[g] & m.geom_conaffinity[g])
    assert m.npair == 1
    if HAVE_DATA:
        shared = mujoco.MjModel.from_xml_path(str(data_dir() / "humanoid/amp_humanoid_mujoco.xml"))
        np.testing.assert_allclose(m.body_pos[2:], shared.body_pos[2:], atol=1e-6)  # link offsets
        np.testing.assert_allclose(m.jnt_range[1:], shared.jnt_range[1:], atol=1e-6)


def test_physics_overrides_apply_to_a_copy():
    base = H.model()
    damp = int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    m = physics_model(EnvConfig(solver="cg", solver_iterations=5, ls_iterations=2, timestep=1 / 90, eulerdamp=False))
    assert (m.opt.iterations, m.opt.ls_iterations) == (5, 2) and abs(m.opt.timestep - 1 / 90) < 1e-9
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_CG
    assert m.opt.disableflags & damp
    # the cached model is untouched, and the defaults change nothing
    assert base.opt.iterations == 3 and not base.opt.disableflags & damp
    d = physics_model(EnvConfig())
    assert (d.opt.iterations, d.opt.ls_iterations, d.opt.timestep, d.opt.disableflags) == (
        base.opt.iterations, base.opt.ls_iterations, base.opt.timestep, base.opt.disableflags)
    from chatdyn.pedestrian.native import mj_model_for
    n = mj_model_for(EnvConfig(timestep=1 / 90))
    assert abs(n.opt.timestep - 1 / 90) < 1e-9 and n.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    # C MuJoCo's line search runs at least 4 iterations (its CG at 2 sinks the feet twice as deep as MJX's)
    cg2 = EnvConfig(solver="cg", solver_iterations=3, ls_iterations=2)
    assert (physics_model(cg2).opt.ls_iterations, mj_model_for(cg2).opt.ls_iterations) == (2, 4)
    assert mj_model_for(EnvConfig(ls_iterations=6)).opt.ls_iterations == 6
    with pytest.raises(ValueError, match="EnvConfig.solver: 'pgs'"):
        physics_model(EnvConfig(solver="pgs"))


def _foot_contact_forces(m: mujoco.MjModel, yaw: float) -> tuple[float, float]:
    """Summed tangential and normal floor force (N) on the default pose, feet 2 mm deep, sliding at 1 m/s along
    its heading `yaw`: one mj_forward, so the solver's answer itself, with no chaotic divergence."""
    d = mujoco.MjData(m)
    d.qpos[3:7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    mujoco.mj_kinematics(m, d)
    box = m.geom_type == mujoco.mjtGeom.mjGEOM_BOX
    low = min(d.geom_xpos[g, 2] - m.geom_size[g, 2 if box[g] else 0] for g in range(1, m.ngeom))
    d.qpos[2] -= low + 0.002
    d.qvel[:2] = [np.cos(yaw), np.sin(yaw)]
    d.ctrl[:] = d.qpos[7:]
    mujoco.mj_forward(m, d)
    f, tangential, normal = np.zeros(6), 0.0, 0.0
    for i in range(d.ncon):
        mujoco.mj_contactForce(m, d, i, f)
        world = d.contact[i].frame.reshape(3, 3).T @ f[:3]
        tangential, normal = tangential + np.linalg.norm(world[:2]), normal + world[2]
    assert d.ncon >= 4  # both feet on the floor
    return tangential, normal


def test_elliptic_friction_cone_grips_alike_in_every_direction():
    pyramidal, elliptic = physics_model(EnvConfig()), physics_model(EnvConfig(friction_cone="elliptic"))
    assert pyramidal.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL == H.model().opt.cone  # the model's, untouched
    assert elliptic.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert (elliptic.geom_condim != 1).all() and (elliptic.pair_dim != 1).all() and (H.model().geom_condim == 1).any()
    yaws = np.deg2rad([0.0, 30.0, 45.0, 90.0])
    ell = np.array([_foot_contact_forces(elliptic, a) for a in yaws])
    pyr = np.array([_foot_contact_forces(pyramidal, a) for a in yaws])
    np.testing.assert_allclose(ell, ell[:1].repeat(len(yaws), 0), rtol=1e-6)  # isotropic
    assert np.abs(pyr[2] / pyr[0] - 1).max() > 0.01  # the probe sees the pyramid's direction dependence
    np.testing.assert_allclose(pyr[3], pyr[0], rtol=1e-6)  # a quarter turn maps the pyramid onto itself
    mjx.put_model(elliptic)  # MJX takes it (it has no condim-1 contacts under an elliptic cone)
    explicit = physics_model(EnvConfig(friction_cone="pyramidal"))
    assert explicit.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert (explicit.geom_condim == H.model().geom_condim).all()
    with pytest.raises(ValueError, match="EnvConfig.friction_cone: 'round'"):
        physics_model(EnvConfig(friction_cone="round"))


def test_body_velocities_match_finite_differences():
    m = H.model()
    d = mujoco.MjData(m)
    d.qpos[2] = 1.5  # in the air: no contacts
    rng = np.random.default_rng(0)
    d.qvel[:] = rng.normal(0, 1, m.nv)
    mujoco.mj_forward(m, d)
    lin, ang = body_velocities(mjx.put_data(m, d))
    p0 = d.xpos[1:].copy()
    h = 1e-6
    q = d.qpos.copy()
    mujoco.mj_integratePos(m, q, d.qvel, h)
    d2 = mujoco.MjData(m)
    d2.qpos[:] = q
    mujoco.mj_kinematics(m, d2)
    np.testing.assert_allclose(np.asarray(lin), (d2.xpos[1:] - p0) / h, atol=1e-3)
    assert np.asarray(ang).shape == (15, 3)


def test_random_paths_are_smooth_with_stops_and_turns():
    cfg = EnvConfig()
    dt = 1 / 30
    pts, speeds = jax.jit(jax.vmap(lambda k: random_path(k, cfg, 400, dt)))(jax.random.split(jax.random.PRNGKey(0), 64))
    pts, speeds = np.asarray(pts), np.asarray(speeds)
    assert np.allclose(pts[:, 0], 0.0)
    step = np.linalg.norm(np.diff(pts, axis=1), axis=-1) / dt
    assert step.max() <= cfg.max_speed + 1e-3 and step.min() >= 0
    assert np.abs(np.diff(step, axis=1)).max() / dt < 5.0  # bounded acceleration (m/s^2)
    assert (step < 0.1).mean() > 0.03  # some stops
    yaw = np.unwrap(np.arctan2(np.diff(pts[..., 1], axis=1), np.diff(pts[..., 0], axis=1)), axis=1)
    moving = step[:, 1:] > 0.3
    assert np.abs(np.diff(yaw, axis=1))[moving].max() / dt < 2 * cfg.max_yaw_rate + 1e-3
    assert np.abs(yaw[:, -1] - yaw[:, 0]).max() > 1.0  # some turns


def test_random_path_can_start_at_a_given_speed():
    cfg = EnvConfig()
    dt = 1 / 30
    v0 = jnp.array([0.0, 1.2, 3.6])
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    pts, speeds = jax.jit(jax.vmap(lambda k, v: random_path(k, cfg, 90, dt, v)))(keys, v0)
    np.testing.assert_allclose(np.asarray(speeds)[:, 0], v0, atol=1e-6)
    first = np.linalg.norm(np.asarray(pts)[:, 1] - np.asarray(pts)[:, 0], axis=1) / dt
    assert np.abs(first - np.asarray(v0)).max() < cfg.max_speed * dt / 0.8 + 1e-5  # eased toward the first target
    _, s_default = random_path(jax.random.PRNGKey(1), cfg, 90, dt)
    _, s_given = random_path(jax.random.PRNGKey(1), cfg, 90, dt, s_default[0])
    np.testing.assert_allclose(s_given, s_default, atol=1e-6)  # starting at the first target is the default


def test_hold_start_speed_keeps_the_first_segment_at_the_given_speed():
    cfg, dt = EnvConfig(), 1 / 30
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    v0 = jnp.full(64, 3.4)
    run = jax.jit(jax.vmap(lambda k, v, h: random_path(k, cfg, 300, dt, v, h), in_axes=(0, 0, None)),
                  static_argnums=2)
    held, eased = np.asarray(run(keys, v0, True)[1]), np.asarray(run(keys, v0, False)[1])

    def kept(s):  # frames until the speed first leaves 3.4 m/s: the first segment (mean_segment_s = 2 s) when held
        return np.argmax(np.abs(s - 3.4) > 1e-4, axis=1)

    assert np.median(kept(held)) > 30 and np.median(kept(eased)) < 3
    assert (np.abs(held[:, -1] - 3.4) > 1e-3).any()  # later segments draw their own targets
    # NaN: no speed given, held or not, the first target as without v_start
    np.testing.assert_allclose(run(keys, jnp.full(64, jnp.nan), True)[1], run(keys, jnp.full(64, jnp.nan), False)[1])


def test_heading_frame_features():
    q = jnp.array([np.cos(0.3), 0, 0, np.sin(0.3)])  # yaw 0.6
    assert abs(float(Fe.heading(q)) - 0.6) < 1e-6
    xy = Fe.to_heading_2d(jnp.array([np.cos(0.6), np.sin(0.6)]), jnp.array(0.6))
    np.testing.assert_allclose(xy, [1.0, 0.0], atol=1e-6)
    assert Fe.rot6d(jnp.eye(3)).tolist() == [1, 0, 0, 0, 1, 0]


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
def test_init_sampling_clip_starts_every_clip_alike():
    from chatdyn.pedestrian.motion.library import load_default_library

    lib = load_default_library(clips=("motions/isaaclab_amp/humanoid_walk.npz", "motions/isaaclab_amp/humanoid_run.npz"))
    run = np.array(["run" in n for n in lib.names])[lib.clip_id]
    keys = jax.random.split(jax.random.PRNGKey(5), 1500)
    shares = {}
    for mode in ("frame", "clip"):
        env = PedestrianEnv(lib, EnvConfig(fallen_init_prob=0.0, perturb_init_prob=0.0, init_sampling=mode))
        q = np.asarray(jax.jit(jax.vmap(lambda k: env._init_pose(k)[0]))(keys))
        frame = np.abs(q[:, None, 7:] - lib.qpos[None, :, 7:]).max(-1).argmin(-1)  # joints identify the frame
        shares[mode] = run[frame].mean()
    assert abs(shares["frame"] - run.mean()) < 0.05  # the run clip's share of the frames (about a third)
    assert abs(shares["clip"] - 0.5) < 0.05  # half the clips are runs
    with pytest.raises(ValueError, match="init_sampling"):
        PedestrianEnv(lib, EnvConfig(init_sampling="speed"))


def test_init_max_speed_keeps_starts_at_the_speeds_paths_ask_for():
    from chatdyn.pedestrian.motion.library import load_default_library

    lib = load_default_library(clips=("motions/isaaclab_amp/humanoid_walk.npz", "motions/isaaclab_amp/humanoid_run.npz"))
    speed = np.linalg.norm(np.asarray(lib.qvel)[:, :2], axis=1)
    keys = jax.random.split(jax.random.PRNGKey(6), 600)
    for mode in ("frame", "clip", "mixed"):
        env = PedestrianEnv(lib, EnvConfig(fallen_init_prob=0.0, perturb_init_prob=0.0, init_sampling=mode,
                                           init_max_speed=2.5))
        frame = np.asarray(jax.jit(jax.vmap(lambda k: env._init_pose(k)[3]))(keys))
        assert (speed[frame] <= 2.5).all(), mode  # no run frame (3.5 m/s) starts an episode
        assert len(np.unique(frame)) > 0.5 * (speed <= 2.5).sum(), mode  # the walk frames all still start some
    with pytest.raises(ValueError, match="init_max_speed"):
        PedestrianEnv(lib, EnvConfig(init_max_speed=0.1))


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
def test_start_speed_ties_paths_to_start_frames():
    import dataclasses

    from chatdyn.pedestrian import native
    from chatdyn.pedestrian.env import start_speed
    from chatdyn.pedestrian.motion.library import load_default_library

    lib = load_default_library(clips=("motions/isaaclab_amp/humanoid_walk.npz", "motions/isaaclab_amp/humanoid_run.npz"))
    lib_speed = np.linalg.norm(np.asarray(lib.qvel)[:, :2], axis=1)
    keys = jax.random.split(jax.random.PRNGKey(2), 32)
    # training, "frame": a random path starts at its start frame's root speed; fallen starts at rest
    cfg = EnvConfig(episode_steps=20, traj_points=4, fallen_init_prob=0.25, perturb_init_prob=0.0, init_sampling="clip",
                    path_start_speed="frame")
    first, frame_v, fallen = {}, {}, None
    for mode in ("frame", "random", "mixed"):
        env = PedestrianEnv(lib, dataclasses.replace(cfg, path_start_speed=mode))
        s = jax.jit(jax.vmap(env.reset))(keys)
        path = np.asarray(s.info["path"])
        first[mode] = np.linalg.norm(path[:, 1] - path[:, 0], axis=1) * 30
        frame_v[mode] = np.linalg.norm(np.asarray(s.pipeline_state.qvel)[:, :2], axis=1)
        fallen = np.asarray(s.info["fallen_start"])
    # the first step eases toward the segment's target (<= max_speed) by dt / 0.8 s of the gap
    assert np.abs(first["frame"] - frame_v["frame"]).max() < 4.0 / 24
    assert fallen.any() and (first["frame"][fallen] < 0.15).all() and (frame_v["frame"][~fallen] > 3.0).any()
    assert np.abs(first["random"] - frame_v["random"]).max() > 0.5  # the default draws them apart
    # "mixed": each reset one or the other, with the same start frames (the coin has its own key)
    np.testing.assert_array_equal(frame_v["mixed"], frame_v["frame"])
    as_frame = np.isclose(first["mixed"], first["frame"], atol=1e-5)
    assert as_frame.any() and (~as_frame).any()
    np.testing.assert_allclose(first["mixed"][~as_frame], first["random"][~as_frame], atol=1e-5)
    # hold_start_speed: the same starts, and the path keeps the frame's speed instead of easing away from it
    held = jax.jit(jax.vmap(PedestrianEnv(lib, dataclasses.replace(cfg, hold_start_speed=True)).reset))(keys)
    held_path = np.asarray(held.info["path"])
    np.testing.assert_allclose(np.linalg.norm(held_path[:, 1] - held_path[:, 0], axis=1) * 30, frame_v["frame"],
                               atol=1e-3)
    with pytest.raises(ValueError, match="path_start_speed"):
        PedestrianEnv(lib, EnvConfig(path_start_speed="fast"))
    # executor, start_frame_match: the start frame by the path's start speed, the nearest frames if none is near
    env = PedestrianEnv(lib, EnvConfig(fallen_init_prob=0.0, perturb_init_prob=0.0, start_frame_match=0.3))
    t = np.arange(40)[:, None] / 30.0
    want = np.array([0.5, 1.5, 3.5, 2.5] * 8)
    paths = np.stack([np.hstack([v * t, 0 * t]) for v in want]).astype(np.float32)
    np.testing.assert_allclose(np.asarray(start_speed(jnp.asarray(paths), 30.0)), want, rtol=1e-5)
    idx = np.asarray(jax.jit(jax.vmap(lambda k, p: env._init_pose(jax.random.split(k, 3)[0],
                                                                  start_speed(p, 30.0))[3]))(keys, paths))
    got = lib_speed[idx]
    assert (np.abs(got[1::4] - 1.5) <= 0.3).all() and (np.abs(got[2::4] - 3.5) <= 0.3).all()
    np.testing.assert_allclose(got[0::4], lib_speed.min(), rtol=1e-5)  # 0.5: the slowest walk frame
    np.testing.assert_allclose(got[3::4], lib_speed[lib_speed > 2.5].min(), rtol=1e-5)  # 2.5: the slowest run frame
    assert len(set(idx[1::4].tolist())) > 3  # a draw among the near frames, not one frame
    # the native executor's start draw is the env's, frame for frame
    nat = native._matched_frame_index_fn(0.3, 30.0)(keys, np.asarray(lib.qvel, np.float32), paths)
    np.testing.assert_array_equal(np.asarray(nat), idx)


@functools.cache
def batched_step(env):
    """One jitted batched step per env, shared by the tests that step the fixture's states again."""
    return jax.jit(jax.vmap(env.step))


@pytest.fixture(scope="session")
def compiled_env():
    from chatdyn.pedestrian.motion.library import load_default_library

    lib = load_default_library(clips=("motions/isaaclab_amp/humanoid_walk.npz",))
    cfg = EnvConfig(episode_steps=20, traj_points=4, fallen_init_prob=0.25, perturb_init_prob=0.25)
    env = PedestrianEnv(lib, cfg)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    s0 = reset(jax.random.split(jax.random.PRNGKey(3), 8))
    states = [s0]
    for i in range(24):
        states.append(step(states[-1], 0.2 * jax.random.normal(jax.random.PRNGKey(i), (8, env.action_size))))
    return env, lib, states


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
def test_env_reset_and_step(compiled_env):
    env, lib, states = compiled_env
    s0, s1 = states[0], states[1]
    assert s0.obs.shape == (8, env.obs_size) and np.isfinite(np.asarray(s0.obs)).all()
    # task slots and mask are zeros for now
    assert np.all(np.asarray(s0.obs[:, -(env.cfg.task_slots + env.cfg.task_kinds):]) == 0)
    # reference-state starts are library frames moved to the origin and lifted out of the floor (the
    # IsaacLab walk puts the feet up to 8 cm into it)
    normal = ~np.asarray(s0.info["fallen_start"])
    q = np.asarray(s0.pipeline_state.qpos)[normal]
    dist = np.abs(q[:, None, 3:] - lib.qpos[None, :, 3:]).max(-1)
    best = dist.argmin(-1)
    assert np.all(dist.min(-1) < 1e-5) and np.allclose(q[:, :2], 0)
    lift = q[:, 2] - lib.qpos[best, 2]
    assert np.all(lift >= -1e-6) and np.all(lift < 0.1)
    fallen = np.asarray(s0.info["fallen_start"])
    assert fallen.any()  # some fallen starts, lying low
    assert np.all(np.asarray(s0.pipeline_state.xpos)[fallen][:, 1:, 2].min(-1) > 0.05)
    r = np.asarray(s1.reward)
    assert np.all((r > 0) & (r <= 1))
    # the reward is exp(-2 * deviation)
    np.testing.assert_allclose(r, np.exp(-2 * np.asarray(s1.metrics["deviation"])), rtol=1e-5)
    for s in states:
        assert np.isfinite(np.asarray(s.obs)).all()
    # truncation at episode_steps ends every episode
    assert np.all(np.asarray(states[20].done) == 1)
    assert np.asarray(states[5].info["t"]).tolist() == [5] * 8


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
def test_starts_clear_the_floor_and_velocities_stay_clipped(compiled_env):
    env, _, states = compiled_env
    low = np.asarray(jax.jit(jax.vmap(env._lowest_geom_z))(states[0].pipeline_state))
    fallen = np.asarray(states[0].info["fallen_start"])
    # fallen poses are dropped from just above the floor, never placed into it
    np.testing.assert_allclose(low[fallen], env.cfg.fallen_clearance, atol=1e-4)
    assert np.all(low[~fallen] > -1e-4)
    limit = np.asarray(env._qvel_limit)
    for s in states[1:]:
        qvel = np.asarray(s.pipeline_state.qvel)
        assert np.all(np.abs(qvel) <= limit + 1e-4)
        assert np.all(qvel[:, 2] <= env.cfg.max_root_up_vel + 1e-4)
        assert set(s.metrics) >= {"blown_up", "qvel_clipped", "fell", "deviation"}


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
def test_blown_up_step_is_frozen_counted_and_ends_the_episode(compiled_env):
    env, _, states = compiled_env
    step = batched_step(env)
    s = states[3]
    a = np.zeros((8, env.action_size), np.float32)
    a[0, 5] = np.nan  # a NaN PD target makes the physics of env 0 non-finite
    s2 = step(s, jnp.asarray(a))
    assert float(s2.metrics["blown_up"][0]) == 1.0 and float(s2.done[0]) == 1.0
    assert np.all(np.asarray(s2.metrics["blown_up"][1:]) == 0)
    np.testing.assert_array_equal(np.asarray(s2.pipeline_state.qpos[0]), np.asarray(s.pipeline_state.qpos[0]))
    assert np.isfinite(np.asarray(s2.obs)).all() and np.isfinite(np.asarray(s2.reward)).all()


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
def test_select_data_picks_public_fields_per_env_and_takes_internals_from_the_second(compiled_env):
    env, _, states = compiled_env
    a, b = states[0].pipeline_state, states[5].pipeline_state
    pred = jnp.asarray([True, False] * 4)
    out = select_data(pred, a, b)
    for name in ("qpos", "qvel", "xpos", "xquat", "ctrl", "qacc_warmstart", "time"):
        want = np.where(np.asarray(pred).reshape((8,) + (1,) * (getattr(a, name).ndim - 1)), getattr(a, name), getattr(b, name))
        np.testing.assert_array_equal(np.asarray(getattr(out, name)), want, err_msg=name)
    assert not np.array_equal(np.asarray(a.qpos[0]), np.asarray(b.qpos[0]))  # the check above can tell them apart
    for x, y in zip(jax.tree_util.tree_leaves(out._impl), jax.tree_util.tree_leaves(b._impl)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # select_state: the same per-env choice for every other field of the env state
    st = select_state(pred, states[0], states[5])
    np.testing.assert_array_equal(np.asarray(st.obs), np.where(np.asarray(pred)[:, None], states[0].obs, states[5].obs))
    np.testing.assert_array_equal(np.asarray(st.pipeline_state.qpos), np.asarray(out.qpos))
    # why that is safe: a step does not read the internals it is given - it recomputes them (here they are
    # another state's, every float NaN: any read would poison the result)
    step = batched_step(env)
    s = states[5]
    poisoned = jax.tree_util.tree_map(lambda x: jnp.full_like(x, jnp.nan) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                                      states[0].pipeline_state._impl)
    mixed = dataclasses.replace(s, pipeline_state=s.pipeline_state.replace(_impl=poisoned))
    act = 0.2 * jax.random.normal(jax.random.PRNGKey(11), (8, env.action_size))
    ref, got = step(s, act), step(mixed, act)
    for name in ("qpos", "qvel", "xpos", "qacc_warmstart"):
        np.testing.assert_allclose(np.asarray(getattr(got.pipeline_state, name)),
                                   np.asarray(getattr(ref.pipeline_state, name)), rtol=0, atol=1e-6, err_msg=name)
    np.testing.assert_allclose(np.asarray(got.obs), np.asarray(ref.obs), rtol=0, atol=1e-5)


def test_reference_clock_waits_for_a_humanoid_that_falls_behind():
    from chatdyn.pedestrian.env import advance_reference_clock

    path = jnp.stack([jnp.arange(10.0), jnp.zeros(10)], -1)  # 1 m per frame along x
    # next point 1 m ahead of the pelvis: on; 3 m ahead: wait; the end of the path holds
    assert int(advance_reference_clock(jnp.int32(2), path, jnp.array([2.0, 0.0]), 2.0)) == 3
    assert int(advance_reference_clock(jnp.int32(2), path, jnp.array([0.0, 0.0]), 2.0)) == 2
    batch = advance_reference_clock(jnp.array([2, 2, 9], jnp.int32), jnp.stack([path] * 3),
                                    jnp.array([[2.0, 0.0], [0.0, 0.0], [9.0, 0.0]]), 2.0)
    assert batch.tolist() == [3, 2, 10]  # clock 10 reads the last point (clipped), as the observation does


@pytest.mark.skipif(not HAVE_DATA, reason="needs the shared motion clips")
def test_bench_variants_build_the_physics_they_name():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))
    import bench_pedestrian as B

    base = H.model()
    cg = B.variant_env("cg4").mj_model
    assert cg.opt.solver == mujoco.mjtSolver.mjSOL_CG and (cg.opt.iterations, cg.opt.ls_iterations) == (4, 4)
    cg_ls = B.variant_env("cg4_ls2").mj_model
    assert cg_ls.opt.solver == mujoco.mjtSolver.mjSOL_CG and (cg_ls.opt.iterations, cg_ls.opt.ls_iterations) == (4, 2)
    dt = B.variant_env("dt90")
    assert dt.substeps == 3 and dt.mj_model.opt.iterations == base.opt.iterations
    assert B.variant_env("no_pair").mj_model.npair == 0
    lim = B.variant_env("no_limits").mj_model
    assert not lim.jnt_limited[1:].any() and lim.nu == base.nu
    model = B.variant_env("model").mj_model
    assert (model.opt.solver, model.opt.iterations, model.npair) == (base.opt.solver, base.opt.iterations, base.npair)
    with pytest.raises(SystemExit, match="unknown variant 'fast'"):
        B.check_variant("fast")


def test_observation_mirror_is_the_observation_of_the_mirrored_clip(compiled_env):
    env, lib, _ = compiled_env
    assert lib.names[1] == lib.names[0] + "_mirror"
    k = np.array([5, 40])  # frames of the walk, and the same frames of its mirror clip
    idx = np.concatenate([k, lib.clip_start[1] + k])
    qpos, qvel = jnp.asarray(lib.qpos[idx]), jnp.asarray(lib.qvel[idx])
    # a path ahead of each frame, in the world; the mirror's is reflected (y -> -y) like its clip
    path = np.zeros((4, env.path_len, 2), np.float32)
    steps = np.arange(env.path_len)[:, None] * np.array([0.04, 0.015], np.float32)
    for i in range(2):
        path[i] = np.asarray(lib.qpos[idx[i], :2]) + steps + 0.2 * np.sin(steps)
        path[i + 2] = path[i] * np.array([1.0, -1.0], np.float32)
    task = jnp.zeros((4, env.cfg.task_slots)).at[:, 3].set(0.7)
    mask = jnp.zeros((4, env.cfg.task_kinds)).at[:, 1].set(1.0)

    @jax.jit
    @jax.vmap
    def observe(q, v, p, tk, tm):
        d = mjx.forward(env.model, env._data0.replace(qpos=q, qvel=v))
        return env._observe(d, p, jnp.zeros((), jnp.int32), tk, tm)

    obs = np.asarray(observe(qpos, qvel, jnp.asarray(path), task, mask))
    index, sign = Fe.observation_mirror(env.cfg.traj_points, env.cfg.task_slots + env.cfg.task_kinds)
    assert obs.shape[1] == env.obs_size == len(index)
    np.testing.assert_allclose(obs[:2][:, index] * sign, obs[2:], atol=2e-4)
    assert np.abs(obs[:2] - obs[2:]).max() > 0.1  # the walk is not its own mirror
    # the PD action of the mirrored humanoid: both action maps are mirror-symmetric
    a_index, a_sign = Fe.action_mirror()
    for kind in H.PD_ACTION_MAPS:
        off, scale = H.pd_action_map(kind, *H.joint_limits())
        np.testing.assert_allclose(off[a_index] * a_sign, off, atol=1e-6)
        np.testing.assert_allclose(scale[a_index], scale, atol=1e-6)
