import jax
import jax.numpy as jnp
import numpy as np
import pytest

from chatdyn.rl import replay
from chatdyn.schema import Trajectory
from chatdyn.vehicle import dynamics as dyn
from chatdyn.vehicle import env as E
from chatdyn.vehicle.metrics import feasibility
from chatdyn.vehicle.references import Obstacles, pad_trajectory, reference_set, stack

LIM = dyn.Limits()


def straight(n=40, v=10.0):
    t = np.arange(n) * 0.1
    return Trajectory(t=t, x=v * t, y=0 * t, heading=0 * t, speed=np.full(n, v))


def test_bicycle_straight_and_turning():
    s = dyn.make_state(0, 0, 0, 10.0)
    s2, a = dyn.step(s, 0.0, 0.0, LIM)
    assert float(s2.x) == pytest.approx(1.0, abs=1e-5) and float(s2.y) == pytest.approx(0.0, abs=1e-6)
    s3, _ = dyn.step(s, 0.5, 0.0, LIM)  # steering is rate limited
    assert float(s3.delta) == pytest.approx(LIM.max_steer_rate * LIM.dt, abs=1e-6)
    assert float(s3.phi) > 0 and float(s3.y) > 0  # left turn
    s4, applied = dyn.step(s, 0.0, -100.0, LIM)
    assert float(applied) == pytest.approx(-LIM.max_decel, abs=1e-3)
    # slip: velocity direction differs from heading by beta
    beta = float(dyn.slip_angle(jnp.float32(0.3), jnp.asarray(dyn.CAR)))
    assert beta == pytest.approx(np.arctan(0.5 * np.tan(0.3)), abs=1e-6)


def test_params_are_state_and_vmappable():
    # 4 m/s: slow enough that grip does not cap the steering of either vehicle
    states = jax.vmap(lambda p: dyn.make_state(0, 0, 0, 4.0, 0.3, p))(jnp.asarray([dyn.CAR, dyn.TRUCK]))
    out, _ = jax.vmap(lambda s: dyn.step(s, 0.3, 0.0, LIM))(states)
    # the longer wheelbase turns less for the same steering angle
    assert float(out.phi[0]) > float(out.phi[1]) > 0


def _lat_accel(xs, ys, vs, dt=0.1):
    """Per-step lateral acceleration of tracks as vehicle_eval judges it (0 where not moving)."""
    xs, ys, vs = (np.atleast_2d(np.asarray(a, np.float64)) for a in (xs, ys, vs))
    return feasibility(xs, ys, np.zeros_like(xs), vs, dt)["lat"].ravel()


@pytest.mark.parametrize("v0,accel", [(20.0, 0.0), (12.0, 3.0), (25.0, -6.0)])
def test_grip_bounds_lateral_acceleration(v0, accel):
    """Full steering at speed: the path turns no faster than grip allows; without the bound it does."""
    def drive(lim):
        s, xs, ys, vs = dyn.make_state(0, 0, 0, v0), [0.0], [0.0], [v0]
        for _ in range(30):
            s, _ = dyn.step(s, LIM.max_steer, accel, lim)
            xs.append(float(s.x)); ys.append(float(s.y)); vs.append(float(s.v))
        return _lat_accel(xs, ys, vs, lim.dt)

    bounded = drive(LIM)
    # 5 %: the position-based measure mixes two steps' speeds (braking hard: one step's yaw is taken
    # at the boundary speed where it ran at the step's mean)
    assert bounded.max() <= LIM.max_lat_accel * 1.05
    assert bounded.max() >= 0.8 * LIM.max_lat_accel  # the bound binds, it does not forbid turning
    free = drive(dyn.Limits(max_lat_accel=0.0))
    assert free.max() > 2 * LIM.max_lat_accel


def test_grip_steer_bound_is_steady_cornering():
    for v in (5.0, 10.0, 20.0):
        d = dyn.grip_steer_bound(jnp.float32(v), jnp.asarray(dyn.CAR), LIM)
        beta = float(dyn.slip_angle(d, jnp.asarray(dyn.CAR)))
        lat = v * v * np.sin(beta) / dyn.CAR[3]
        assert lat == pytest.approx(LIM.max_lat_accel, rel=1e-3) or float(d) == pytest.approx(LIM.max_steer)


def test_reference_padding():
    r = pad_trajectory(straight(30), 64)
    assert r["xy"].shape == (64, 2) and int(r["length"]) == 30
    np.testing.assert_allclose(r["xy"][40], r["xy"][29])
    refs = reference_set(3, 4, 64)
    assert refs.xy.shape == (4, 64, 2) and np.all(np.asarray(refs.length) <= 64)
    assert np.all(np.asarray(refs.speed) >= 0) and np.all(np.asarray(refs.speed) <= 25.5)


def test_references_slow_for_bends_unless_uncapped():
    """Held-out references are timed the planner's way (curve speed cap); an uncapped share is not."""
    from chatdyn.plan.curves import VEHICLE_LATERAL_ACCEL

    def lat(refs):
        out = []
        for i in range(refs.xy.shape[0]):
            n = int(refs.length[i])
            xy, v = np.asarray(refs.xy[i, :n], np.float64), np.asarray(refs.speed[i, :n], np.float64)
            out.append(_lat_accel(xy[:, 0], xy[:, 1], v))
        return np.concatenate(out)

    capped = lat(reference_set(11, 24, 100, v0=15.0))
    uncapped = lat(reference_set(11, 24, 100, v0=15.0, uncapped_share=1.0))
    assert np.percentile(capped, 99) < 3 * VEHICLE_LATERAL_ACCEL  # kinks remain, curves do not
    assert np.percentile(uncapped, 99) > 2 * np.percentile(capped, 99)


@pytest.fixture(scope="module")
def env_fns():
    cfg = E.EnvConfig()
    step = jax.jit(jax.vmap(lambda s, a: E.step(cfg, s, a)))
    reset = jax.jit(jax.vmap(lambda k, r, o: E.reset(cfg, k, r, o, jnp.asarray(dyn.CAR))))
    return cfg, reset, step


def test_env_reset_step_shapes_reward_done(env_fns):
    cfg, reset, step = env_fns
    ref = stack([pad_trajectory(straight(40), 64)] * 3)
    k = cfg.n_obstacles
    obst = Obstacles(jnp.tile(jnp.array([[20.0, 2.5]]), (3, k, 1)), jnp.full((3, k), 0.5),
                     jnp.tile(jnp.arange(k) < 1, (3, 1)))
    s = reset(jax.random.split(jax.random.PRNGKey(0), 3), ref, obst)
    assert s.obs.shape == (3, E.obs_size(cfg))
    assert np.all(np.isfinite(np.asarray(s.obs)))
    # holding speed on a straight plan at the plan's speed: no error, small negative reward
    s1 = step(s, jnp.zeros((3, 2)))
    assert float(jnp.max(s1.metrics["pos_err"])) < 1e-4 and float(jnp.max(s1.done)) == 0.0
    # full braking falls behind the plan: error grows, reward drops, and eventually termination
    sb = s
    for _ in range(12):
        sb = step(sb, jnp.tile(jnp.array([[0.0, -1.0]]), (3, 1)))
    assert float(sb.metrics["pos_err"][0]) > 3.0
    assert float(sb.reward[0]) < float(s1.reward[0])
    for _ in range(10):
        sb = step(sb, jnp.tile(jnp.array([[0.0, -1.0]]), (3, 1)))
    assert float(sb.done[0]) == 1.0 and float(sb.info["truncated"][0]) == 0.0
    # the obstacle is seen (within 10 m) and its clearance is W/2-corrected
    assert float(s.metrics["clearance"][0]) == pytest.approx(np.hypot(20, 2.5) - 0.5 - 0.9, abs=1e-3)


def test_action_filter(env_fns):
    cfg, reset, step = env_fns
    ref = stack([pad_trajectory(straight(40), 64)])
    s = reset(jax.random.split(jax.random.PRNGKey(0), 1), ref, jax.tree.map(lambda a: a[None], E.no_obstacles(cfg.n_obstacles)))
    s1 = step(s, jnp.array([[1.0, 0.0]]))
    np.testing.assert_allclose(np.asarray(s1.action[0]), [(1 - cfg.alpha) * 1.0, 0.0], atol=1e-6)
    assert float(s1.vehicle.delta[0]) == pytest.approx((1 - cfg.alpha) * LIM.max_steer_rate * LIM.dt, abs=1e-6)


def test_replay_wraps_and_samples():
    buf = replay.init(5, {"a": jnp.zeros(2), "r": jnp.zeros(())})
    buf = replay.insert(buf, {"a": jnp.ones((3, 2)), "r": jnp.arange(3.0)})
    buf = replay.insert(buf, {"a": 2 * jnp.ones((3, 2)), "r": jnp.arange(3.0, 6.0)})
    assert int(buf.size) == 5 and int(buf.ptr) == 1
    np.testing.assert_allclose(np.asarray(buf.data["r"]), [5, 1, 2, 3, 4])
    batch = replay.sample(buf, jax.random.PRNGKey(0), 64)
    assert set(np.asarray(batch["r"]).tolist()) <= {1.0, 2.0, 3.0, 4.0, 5.0}
    with pytest.raises(ValueError):
        replay.init(0, {"a": jnp.zeros(1)})


def test_relative_speed_and_padded_history_layouts():
    ref = stack([pad_trajectory(straight(40, v=10.0), 64)])
    obst = jax.tree.map(lambda a: a[None], E.no_obstacles(4))
    key = jax.random.split(jax.random.PRNGKey(0), 1)
    params = jnp.asarray(dyn.CAR)

    def first_obs(cfg, v_offset=0.0):
        s = jax.vmap(lambda k, r, o: E.reset(cfg, k, r, o, params))(key, ref, obst)
        veh = s.vehicle
        veh = dyn.VehicleState(veh.x, veh.y, veh.phi, veh.v + v_offset, veh.delta, veh.params)
        obs = jax.vmap(lambda v, r, o: E.observe(cfg, v, r, o, jnp.int32(0), jnp.zeros(2), jnp.zeros((5, 2))))
        return np.asarray(obs(veh, ref, obst))[0]

    absolute = first_obs(E.EnvConfig(), v_offset=-2.0)
    relative = first_obs(E.EnvConfig(relative_speed=True), v_offset=-2.0)
    frames_abs, frames_rel = absolute[:64].reshape(16, 4), relative[:64].reshape(16, 4)
    np.testing.assert_allclose(frames_abs[:, 3], 10.0, atol=1e-5)  # the plan's speed ...
    np.testing.assert_allclose(frames_rel[:, 3], 2.0, atol=1e-5)  # ... minus the own 8 m/s
    np.testing.assert_allclose(frames_abs[:, :3], frames_rel[:, :3])
    # no history: dropped (66 floats) or kept as zeroed slots (98, same features elsewhere)
    dropped = first_obs(E.EnvConfig(history=False))
    padded = first_obs(E.EnvConfig(history=False, pad_history=True))
    assert dropped.shape == (66,) and padded.shape == (98,) == (E.obs_size(E.EnvConfig()),)
    keep = E._history_mask(E.EnvConfig(history=False, pad_history=True)) > 0
    np.testing.assert_allclose(padded[keep], dropped)
    assert np.all(padded[~keep] == 0.0)


def test_wrap_stays_in_range():
    a = jnp.linspace(-20.0, 20.0, 1001)
    w = np.asarray(E.wrap(a))
    assert np.all(np.abs(w) <= np.pi + 1e-6)
    np.testing.assert_allclose(np.cos(w), np.cos(np.asarray(a)), atol=1e-5)
    np.testing.assert_allclose(np.sin(w), np.sin(np.asarray(a)), atol=1e-5)


def test_window_slice_matches_the_clipped_gather():
    refs = reference_set(11, 6, 48)  # lengths differ; frames past each plan's end are padding
    for hist in (True, False):
        cfg = E.EnvConfig(history=hist)
        ref = jax.tree.map(lambda a: a[0], refs)
        for i in range(6):
            ref = jax.tree.map(lambda a: a[i], refs)
            rows = E.plan_rows(cfg, ref)
            ts = jnp.arange(48)
            a = jax.vmap(lambda t: E._window(cfg, ref, t))(ts)
            b = jax.vmap(lambda t: E._window_from_rows(cfg, rows, ref, t))(ts)
            for x, y in zip(a, b):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
