"""Classical trackers with the env's interface: pure functions of the env `State` (its observation's
source: vehicle, plan, time index) returning (steering command, acceleration), batched by vmap.

Pure pursuit and Stanley follow the *path* (nearest point, lookahead) with a separate speed loop;
LQR, the linear MPC and iLQR track the *time-indexed* plan (where the vehicle should be now).
The linear controllers work on s = (x, y, phi, v, delta), u = (steering change per step, accel),
about a reference state built from the plan (body heading = path tangent - slip angle, steering
from the plan's yaw rate).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics as dyn
from .env import EnvConfig, State, wrap


@dataclass(frozen=True)
class TrackerConfig:
    horizon: int = 20  # MPC / iLQR preview steps
    q_pos: float = 10.0
    q_heading: float = 2.0
    q_speed: float = 1.0
    q_steer: float = 0.1
    r_steer_rate: float = 30.0
    r_accel: float = 0.01
    ilqr_iters: int = 3
    q_terminal: float = 1.0  # MPC: terminal state weight multiplier
    admm_iters: int = 40  # MPC: ADMM iterations per QP
    admm_rho: float = 0.1
    sqp_iters: int = 1  # MPC: re-linearisations per step (1 = real-time iteration)
    unroll: int = 10  # MPC: unroll factor of its short inner loops (horizon, ADMM): fewer loop trips
    pp_gain: float = 0.4  # pure-pursuit lookahead = gain * v + min
    pp_min: float = 3.0
    stanley_gain: float = 1.5
    speed_gain: float = 1.5  # P gain of the speed loop (pure pursuit, Stanley)


def _window(state: State, lo: int, hi: int):
    ref = state.ref
    return jnp.clip(state.t + jnp.arange(lo, hi), 0, ref.length - 1)


def _nearest(state: State, point, lo: int = -10, hi: int = 40):
    idx = _window(state, lo, hi)
    d = jnp.linalg.norm(state.ref.xy[idx] - point, axis=-1)
    return idx, d, jnp.argmin(d)


def _speed_loop(cfg: EnvConfig, tc: TrackerConfig, state: State):
    ref = state.ref
    i0 = jnp.minimum(state.t, ref.length - 1)
    i1 = jnp.minimum(state.t + 1, ref.length - 1)
    feedforward = (ref.speed[i1] - ref.speed[i0]) / cfg.limits.dt
    return feedforward + tc.speed_gain * (ref.speed[i1] - state.vehicle.v)


def pure_pursuit(cfg: EnvConfig, tc: TrackerConfig, state: State):
    veh = state.vehicle
    wheelbase = veh.params[2] + veh.params[3]
    rear = veh.xy - veh.params[3] * jnp.stack([jnp.cos(veh.phi), jnp.sin(veh.phi)])
    idx, d, near = _nearest(state, rear)
    look = tc.pp_gain * veh.v + tc.pp_min
    ahead = (jnp.arange(idx.shape[0]) >= near) & (d >= look)
    j = jnp.where(jnp.any(ahead), jnp.argmax(ahead), idx.shape[0] - 1)
    target = state.ref.xy[idx[j]] - rear
    alpha = wrap(jnp.arctan2(target[1], target[0]) - veh.phi)
    dist = jnp.maximum(jnp.linalg.norm(target), 1e-3)
    steer = jnp.arctan2(2.0 * wheelbase * jnp.sin(alpha), dist)
    return steer, _speed_loop(cfg, tc, state)


def stanley(cfg: EnvConfig, tc: TrackerConfig, state: State):
    veh = state.vehicle
    front = veh.xy + veh.params[2] * jnp.stack([jnp.cos(veh.phi), jnp.sin(veh.phi)])
    idx, _, near = _nearest(state, front)
    i = idx[near]
    h = state.ref.heading[i]
    normal = jnp.stack([-jnp.sin(h), jnp.cos(h)])
    cross = jnp.dot(state.ref.xy[i] - front, normal)  # > 0: path lies to the vehicle's left
    steer = wrap(h - veh.phi) + jnp.arctan2(tc.stanley_gain * cross, veh.v + 1.0)
    return steer, _speed_loop(cfg, tc, state)


# ---- linear-quadratic trackers -------------------------------------------------------------

def _model(s, u, params, dt):
    """Smooth bicycle (no clipping) for linearisation; u = (steering change, acceleration)."""
    x, y, phi, v, delta = s
    delta = delta + u[0]
    beta = dyn.slip_angle(delta, params)
    v_mid = v + 0.5 * u[1] * dt
    return jnp.stack([x + v_mid * jnp.cos(phi + beta) * dt, y + v_mid * jnp.sin(phi + beta) * dt,
                      phi + v_mid / params[3] * jnp.sin(beta) * dt, v + u[1] * dt, delta])


def reference_states(cfg: EnvConfig, state: State, n: int):
    """Plan frames t .. t+n as model states and the controls between them."""
    lim = cfg.limits
    ref, params = state.ref, state.vehicle.params
    idx = _window(state, 0, n + 1)
    nxt = jnp.minimum(idx + 1, ref.length - 1)
    yaw_rate = wrap(ref.heading[nxt] - ref.heading[idx]) / lim.dt
    delta = dyn.steer_for_yaw_rate(yaw_rate, ref.speed[idx], params, lim)
    body = ref.heading[idx] - dyn.slip_angle(delta, params)
    s_ref = jnp.stack([ref.xy[idx, 0], ref.xy[idx, 1], body, ref.speed[idx], delta], axis=1)
    u_ref = jnp.stack([delta[1:] - delta[:-1], (ref.speed[idx[1:]] - ref.speed[idx[:-1]]) / lim.dt], axis=1)
    return s_ref, u_ref


def _err(s, s_ref):
    e = s - s_ref
    return e.at[..., 2].set(wrap(e[..., 2]))


def _costs(tc: TrackerConfig):
    q = jnp.diag(jnp.array([tc.q_pos, tc.q_pos, tc.q_heading, tc.q_speed, tc.q_steer]))
    r = jnp.diag(jnp.array([tc.r_steer_rate, tc.r_accel]))
    return q, r


def _clip_controls(cfg: EnvConfig, delta, du, a):
    lim = cfg.limits
    du = jnp.clip(du, -lim.max_steer_rate * lim.dt, lim.max_steer_rate * lim.dt)
    steer = jnp.clip(delta + du, -lim.max_steer, lim.max_steer)
    return steer, jnp.clip(a, -lim.max_decel, lim.max_accel)


def _lq_backward(a_mats, b_mats, c_vecs, q, r):
    """Time-varying LQ on the error e_{k+1} = A e + B du + c; returns gains K_k, k_k (du = K e + k)."""
    def back(carry, abc):
        p, pv = carry  # value: e^T P e + 2 pv^T e
        a, b, c = abc
        quu = r + b.T @ p @ b
        qux = b.T @ p @ a
        qu = b.T @ (p @ c + pv)
        inv = jnp.linalg.inv(quu)
        k_mat, k_vec = -inv @ qux, -inv @ qu
        p_new = q + a.T @ p @ (a + b @ k_mat)
        pv_new = a.T @ (p @ (b @ k_vec + c) + pv)
        return (0.5 * (p_new + p_new.T), pv_new), (k_mat, k_vec)

    n = q.shape[0]
    _, (ks, kv) = jax.lax.scan(back, (q, jnp.zeros(n)), (a_mats, b_mats, c_vecs), reverse=True)
    return ks, kv


def _linearise(cfg: EnvConfig, s_nom, u_nom, params):
    f = partial(_model, params=params, dt=cfg.limits.dt)
    a = jax.vmap(jax.jacfwd(f, argnums=0))(s_nom, u_nom)
    b = jax.vmap(jax.jacfwd(f, argnums=1))(s_nom, u_nom)
    return a, b, jax.vmap(f)(s_nom, u_nom)


def lqr(cfg: EnvConfig, tc: TrackerConfig, state: State):
    """Infinite-horizon LQR about the current plan frame (no preview beyond one step)."""
    s_ref, u_ref = reference_states(cfg, state, 1)
    params = state.vehicle.params
    a, b, _ = _linearise(cfg, s_ref[:1], u_ref[:1], params)
    q, r = _costs(tc)
    n_iter = 40
    ks, _ = _lq_backward(jnp.repeat(a, n_iter, 0), jnp.repeat(b, n_iter, 0), jnp.zeros((n_iter, 5)), q, r)
    e = _err(state.vehicle.as_vector(), s_ref[0])
    du = u_ref[0] + ks[0] @ e
    return _clip_controls(cfg, state.vehicle.delta, du[0], du[1])


# ---- linear time-varying MPC -----------------------------------------------------------------
#
# Each step: roll the nonlinear model out from the current state under the previous solution
# shifted by one step (warm start), linearise along that rollout, condense the LTV dynamics into
# one QP over the stacked controls U = (d_delta_0, a_0, ..., d_delta_{H-1}, a_{H-1}), and solve it
# with a fixed number of OSQP-style ADMM iterations under the exact input limits: steering change
# per step, acceleration / braking, the steering angle (a cumulative sum of changes) and speed
# >= 0 (a cumulative sum of accelerations). Fixed iteration counts keep it one jit-able graph.


def _mpc_constraint_matrix(h: int, dt: float) -> np.ndarray:
    """C (4h, 2h): each control (box), the steering angle and the speed after every step."""
    low = np.tril(np.ones((h, h)))
    c = np.zeros((4 * h, 2 * h))
    c[: 2 * h] = np.eye(2 * h)
    c[2 * h: 3 * h, 0::2] = low
    c[3 * h:, 1::2] = low * dt
    return c


def _mpc_bounds(cfg: EnvConfig, h: int, s0, params, u_nom):
    """Bounds of C U. The steering angle after step k also keeps to the grip limit at the nominal
    speed of that step (steady cornering, v^2 sin(beta) / l_r <= max_lat_accel), so the MPC plans
    within what the plant lets the tyres do."""
    lim = cfg.limits
    rate = lim.max_steer_rate * lim.dt
    box_lo = jnp.tile(jnp.array([-rate, -lim.max_decel]), h)
    box_hi = jnp.tile(jnp.array([rate, lim.max_accel]), h)
    steer_max = jnp.full(h, lim.max_steer)
    if lim.max_lat_accel > 0:
        v_nom = jnp.clip(s0[3] + jnp.cumsum(u_nom[:, 1]) * lim.dt, 0.0, lim.max_speed)
        steer_max = jnp.minimum(steer_max, dyn.grip_steer_bound(v_nom, params, lim))
    lo = jnp.concatenate([box_lo, -steer_max - s0[4], jnp.full(h, -s0[3])])
    hi = jnp.concatenate([box_hi, steer_max - s0[4], jnp.full(h, lim.max_speed - s0[3])])
    return lo, hi


def _shift_dual(y, h: int):
    """Dual variables of the previous step's constraints, moved one step earlier (last repeated)."""
    box, steer, speed = y[: 2 * h].reshape(h, 2), y[2 * h: 3 * h], y[3 * h:]
    sh = lambda a: jnp.concatenate([a[1:], a[-1:]], axis=0)
    return jnp.concatenate([sh(box).reshape(-1), sh(steer), sh(speed)])


def mpc_init(cfg: EnvConfig, tc: TrackerConfig, state: State):
    """Warm start: the plan's own controls (clipped) and zero duals."""
    _, u_ref = reference_states(cfg, state, tc.horizon)
    lim = cfg.limits
    rate = lim.max_steer_rate * lim.dt
    u = jnp.stack([jnp.clip(u_ref[:, 0], -rate, rate), jnp.clip(u_ref[:, 1], -lim.max_decel, lim.max_accel)], 1)
    return {"u": u, "y": jnp.zeros(4 * tc.horizon)}


def _mpc_qp(cfg: EnvConfig, tc: TrackerConfig, state: State, u_nom, s_ref, u_ref, weight):
    """Condensed QP about the rollout of `u_nom`: returns (P, q) for the control change dU."""
    h = tc.horizon
    params = state.vehicle.params
    f = partial(_model, params=params, dt=cfg.limits.dt)
    s0 = state.vehicle.as_vector()

    def roll(s, u):
        return f(s, u), s

    s_last, s_nom = jax.lax.scan(roll, s0, u_nom, unroll=tc.unroll)  # s_nom[k] = x_k, k < H
    a_mats = jax.vmap(jax.jacfwd(f, argnums=0))(s_nom, u_nom)
    b_mats = jax.vmap(jax.jacfwd(f, argnums=1))(s_nom, u_nom)
    x_next = jnp.concatenate([s_nom[1:], s_last[None]], 0)  # x_1 .. x_H
    e_nom = _err(x_next, s_ref[1:])

    # Phi[k] = d x_{k+1} / dU: Phi_{k+1} = A_k Phi_k + B_k [selects u_k]
    select = jnp.eye(2 * h).reshape(h, 2, 2 * h)

    def sens(phi, abs_):
        a, b, sel = abs_
        phi = a @ phi + b @ sel
        return phi, phi

    _, phi = jax.lax.scan(sens, jnp.zeros((5, 2 * h)), (a_mats, b_mats, select), unroll=tc.unroll)
    q_diag = jnp.array([tc.q_pos, tc.q_pos, tc.q_heading, tc.q_speed, tc.q_steer])
    qw = weight[:, None] * q_diag[None]  # (H, 5), zero past the plan's end
    qw = qw.at[-1].multiply(tc.q_terminal)
    r_diag = jnp.tile(jnp.array([tc.r_steer_rate, tc.r_accel]), h)
    phi_w = (phi * qw[..., None]).reshape(5 * h, 2 * h)
    p_mat = phi_w.T @ phi.reshape(5 * h, 2 * h) + jnp.diag(r_diag)
    q_vec = phi_w.T @ e_nom.reshape(-1) + r_diag * (u_nom - u_ref).reshape(-1)
    return p_mat, q_vec


def _admm(tc: TrackerConfig, p_mat, q_vec, c_mat, lo, hi, y0):
    """OSQP-style ADMM for min 1/2 x'Px + q'x s.t. lo <= Cx <= hi, a fixed number of iterations,
    on a problem scaled to a unit Hessian diagonal and unit constraint rows. Returns (x, y)."""
    d = 1.0 / jnp.sqrt(jnp.maximum(jnp.diag(p_mat), 1e-8))
    p_s = d[:, None] * p_mat * d[None, :]
    q_s = d * q_vec
    c_d = c_mat * d[None, :]
    e = 1.0 / jnp.maximum(jnp.linalg.norm(c_d, axis=1), 1e-8)
    c_s = e[:, None] * c_d
    lo_s, hi_s = e * lo, e * hi
    rho, sigma, alpha = tc.admm_rho, 1e-6, 1.6
    n = p_mat.shape[0]
    k_inv = jnp.linalg.inv(p_s + sigma * jnp.eye(n) + rho * c_s.T @ c_s)
    y = y0 / e  # warm-started duals in the scaled problem
    x = jnp.zeros(n)
    z = jnp.clip(jnp.zeros_like(lo_s), lo_s, hi_s)

    def it(carry, _):
        x, z, y = carry
        x_t = k_inv @ (sigma * x - q_s + c_s.T @ (rho * z - y))
        z_t = c_s @ x_t
        x = alpha * x_t + (1 - alpha) * x
        z_r = alpha * z_t + (1 - alpha) * z
        z_new = jnp.clip(z_r + y / rho, lo_s, hi_s)
        y = y + rho * (z_r - z_new)
        return (x, z_new, y), None

    # Unrolled: a few dozen tiny iterations run faster as one straight-line program.
    (x, z, y), _ = jax.lax.scan(it, (x, z, y), None, length=tc.admm_iters, unroll=tc.unroll)
    return d * x, e * y


def mpc_act(cfg: EnvConfig, tc: TrackerConfig, state: State, carry):
    """One LTV-MPC step (see above); returns (steering command, acceleration, carry)."""
    h = tc.horizon
    lim = cfg.limits
    s_ref, u_ref = reference_states(cfg, state, h)
    weight = ((state.t + 1 + jnp.arange(h)) <= state.ref.length - 1).astype(jnp.float32)
    u = jnp.concatenate([carry["u"][1:], carry["u"][-1:]], 0)  # previous solution, shifted
    y = _shift_dual(carry["y"], h)
    c_mat = jnp.asarray(_mpc_constraint_matrix(h, lim.dt), jnp.float32)
    s0 = state.vehicle.as_vector()
    lo, hi = _mpc_bounds(cfg, h, s0, state.vehicle.params, u)
    for _ in range(tc.sqp_iters):
        p_mat, q_vec = _mpc_qp(cfg, tc, state, u, s_ref, u_ref, weight)
        cu = c_mat @ u.reshape(-1)
        du, y = _admm(tc, p_mat, q_vec, c_mat, lo - cu, hi - cu, y)
        u = u + du.reshape(h, 2)
    steer, accel = _clip_controls(cfg, state.vehicle.delta, u[0, 0], u[0, 1])
    return steer, accel, {"u": u, "y": y}


def ilqr(cfg: EnvConfig, tc: TrackerConfig, state: State):
    """iLQR on the nonlinear bicycle over the horizon, controls clipped in every forward pass."""
    h = tc.horizon
    s_ref, u_ref = reference_states(cfg, state, h)
    params = state.vehicle.params
    q, r = _costs(tc)
    lim = cfg.limits
    f = partial(_model, params=params, dt=lim.dt)

    def clip_u(s, u):
        du = jnp.clip(u[0], -lim.max_steer_rate * lim.dt, lim.max_steer_rate * lim.dt)
        du = jnp.clip(s[4] + du, -lim.max_steer, lim.max_steer) - s[4]
        return jnp.stack([du, jnp.clip(u[1], -lim.max_decel, lim.max_accel)])

    def forward(s0, u_nom, s_nom, ks, kv):
        def fwd(s, xs):
            un, sn, k_mat, k_vec = xs
            u = clip_u(s, un + k_mat @ _err(s, sn) + k_vec)
            return f(s, u), (s, u)
        _, (ss, us) = jax.lax.scan(fwd, s0, (u_nom, s_nom, ks, kv))
        return ss, us

    def iteration(carry, _):
        s_nom, u_nom = carry
        a, b, s_next = _linearise(cfg, s_nom, u_nom, params)
        e_states = _err(s_nom, s_ref[:-1])  # e_k, k = 0..H-1 (e_0's cost is a constant)
        e_end = _err(s_next[-1], s_ref[-1])

        # Gauss-Newton backward pass; (P, g) is the value-to-go from k+1 including its state cost.
        def back(carry, xs):
            p, g = carry
            a_k, b_k, e_k, du_nom = xs
            quu = r + b_k.T @ p @ b_k
            qux = b_k.T @ p @ a_k
            qu = r @ du_nom + b_k.T @ g
            inv = jnp.linalg.inv(quu)
            k_mat, k_vec = -inv @ qux, -inv @ qu
            p_new = q + a_k.T @ p @ (a_k + b_k @ k_mat)
            g_new = q @ e_k + a_k.T @ (g + p @ (b_k @ k_vec))
            return (0.5 * (p_new + p_new.T), g_new), (k_mat, k_vec)

        _, (ks, kv) = jax.lax.scan(back, (q, q @ e_end), (a, b, e_states, u_nom - u_ref), reverse=True)
        ss, us = forward(s_nom[0], u_nom, s_nom, ks, kv)
        return (ss, us), None

    s0 = state.vehicle.as_vector()
    # Initial nominal: the LQ-MPC policy's feedback about the plan, rolled through the true model.
    a0, b0, f0 = _linearise(cfg, s_ref[:-1], u_ref, params)
    ks0, kv0 = _lq_backward(a0, b0, _err(f0, s_ref[1:]), q, r)
    s_nom, u_nom = forward(s0, u_ref, s_ref[:-1], ks0, kv0)
    (s_nom, u_nom), _ = jax.lax.scan(iteration, (s_nom, u_nom), None, length=tc.ilqr_iters)
    du = u_nom[0]
    return _clip_controls(cfg, state.vehicle.delta, du[0], du[1])


class Controller(NamedTuple):
    """`init(cfg, tc, state) -> carry` once per track, then `act(cfg, tc, state, carry) ->
    (steering command, acceleration, carry)` every step (the carry holds warm starts)."""

    init: Callable
    act: Callable


def stateless(fn) -> Controller:
    return Controller(lambda cfg, tc, state: (), lambda cfg, tc, state, carry: (*fn(cfg, tc, state), carry))


CONTROLLERS = {"pure_pursuit": stateless(pure_pursuit), "stanley": stateless(stanley), "lqr": stateless(lqr),
               "mpc": Controller(mpc_init, mpc_act), "ilqr": stateless(ilqr)}

# Weights tuned on a separate seeded set (seeds 80_000 + v0; eval/vehicle_eval.py uses 90_000 + v0):
# the one-step LQR needs a much heavier steering-rate weight than the previewing MPC / iLQR.
# The MPC's weights come from a small grid on that set (eval/results/vehicle_runs.md): a light
# steering-rate weight is best once the input limits are enforced as constraints.
TUNED = {"lqr": TrackerConfig(r_steer_rate=300.0, r_accel=0.2), "mpc": TrackerConfig(r_steer_rate=1.0)}


def tuned(name: str) -> TrackerConfig:
    return TUNED.get(name, TrackerConfig())


def rollout_controller(cfg: EnvConfig, controller: Controller, state0: State, n_steps: int,
                       tc: TrackerConfig | None = None):
    """Run a classical controller for n_steps from one env state; per-step frames."""
    from .env import frame, step_controls

    tc = TrackerConfig() if tc is None else tc

    def body(carry, _):
        state, memory = carry
        steer, accel, memory = controller.act(cfg, tc, state, memory)
        nxt = step_controls(cfg, state, steer, accel, jnp.zeros(2))
        return (nxt, memory), frame(nxt, (nxt.vehicle.v - state.vehicle.v) / cfg.limits.dt)

    return jax.lax.scan(body, (state0, controller.init(cfg, tc, state0)), None, length=n_steps)[1]
