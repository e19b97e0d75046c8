"""Kinematic bicycle with slip angle, pure JAX (one vehicle; batch with vmap).

State x, y (centre of gravity), heading phi, speed v >= 0, steering delta, plus the vehicle's
parameters (L length, W width, l_f, l_r: CG to front / rear axle), so one compiled step serves
every vehicle size. Slip angle beta = atan(l_r / (l_f + l_r) * tan delta); the velocity points
along phi + beta and the yaw rate is v / l_r * sin beta.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

# (length, width, l_f, l_r): the two reference vehicles.
CAR = (2.7, 1.8, 0.9, 0.9)
TRUCK = (6.1, 2.5, 2.3, 2.0)


@dataclass(frozen=True)
class Limits:
    """Physical limits; frozen and hashable so it can be a static argument of jitted functions."""

    dt: float = 0.1
    max_steer: float = 0.6  # rad at the road wheel
    max_steer_rate: float = 1.2  # rad/s
    max_accel: float = 4.0  # m/s^2
    max_decel: float = 8.0  # m/s^2 (braking)
    max_speed: float = 30.0  # m/s
    # m/s^2: the CG's velocity may turn at most max_lat_accel / v per second (tyre grip). Without it
    # a kinematic bicycle takes any curve at any speed (measured: 2.7 g at the 99th percentile of the
    # held-out plans' steps). 0 disables the bound (the model of the first trained policies).
    max_lat_accel: float = 8.0


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class VehicleState:
    x: jax.Array
    y: jax.Array
    phi: jax.Array
    v: jax.Array
    delta: jax.Array
    params: jax.Array  # (4,) length, width, l_f, l_r

    @property
    def xy(self) -> jax.Array:
        return jnp.stack([self.x, self.y], axis=-1)

    def as_vector(self) -> jax.Array:
        """(x, y, phi, v, delta): the state the linear controllers work on."""
        return jnp.stack([self.x, self.y, self.phi, self.v, self.delta], axis=-1)


def make_state(x, y, phi, v, delta=0.0, params=CAR) -> VehicleState:
    f = lambda a: jnp.asarray(a, jnp.float32)
    return VehicleState(f(x), f(y), f(phi), f(v), f(delta), f(params))


def slip_angle(delta, params):
    lf, lr = params[..., 2], params[..., 3]
    return jnp.arctan(lr / (lf + lr) * jnp.tan(delta))


def steer_for_slip(beta, params):
    """Inverse of `slip_angle`: the steering angle that gives slip angle beta (|beta| < pi / 2)."""
    lf, lr = params[..., 2], params[..., 3]
    return jnp.arctan((lf + lr) / lr * jnp.tan(beta))


def step_vector(s: jax.Array, steer_cmd, accel, params, limits: Limits) -> jax.Array:
    """One dt on the state vector (x, y, phi, v, delta); steering moves toward `steer_cmd` at most
    at the steering rate, acceleration is clipped, speed stays in [0, max_speed]. Differentiable
    (the linear controllers take its Jacobians)."""
    x, y, phi, v, delta = s[0], s[1], s[2], s[3], s[4]
    dt = limits.dt
    max_dd = limits.max_steer_rate * dt
    new_delta = jnp.clip(delta + jnp.clip(steer_cmd - delta, -max_dd, max_dd), -limits.max_steer, limits.max_steer)
    a = jnp.clip(accel, -limits.max_decel, limits.max_accel)
    lr = params[3]
    # The new steering acts within this step, and positions advance at the step's mean speed
    # (exact for constant acceleration, the same rule the planner's speed profile uses).
    v_new = jnp.clip(v + a * dt, 0.0, limits.max_speed)
    v_mid = 0.5 * (v + v_new)
    if limits.max_lat_accel > 0:
        new_delta = grip_limited_steer(new_delta, delta, v, v_mid, params, limits)
    beta = slip_angle(new_delta, params)
    x = x + v_mid * jnp.cos(phi + beta) * dt
    y = y + v_mid * jnp.sin(phi + beta) * dt
    phi = phi + v_mid / lr * jnp.sin(beta) * dt
    return jnp.stack([x, y, phi, v_new, new_delta])


def grip_limited_steer(new_delta, delta, v, v_mid, params, limits: Limits):
    """The steering angle nearest `new_delta` that keeps the lateral acceleration within
    max_lat_accel (tyre grip), both in steady cornering and while the steering moves.

    Positions move along phi + beta. Two bounds: (1) steady cornering at this step's speed,
    v^2 sin(beta) / l_r <= a_max; (2) from the previous step's course to this one's, the course turns
    by the previous step's yaw (v dt / l_r * sin beta, speed at the step boundary) plus the slip
    change beta' - beta, at most a_max dt / v_mid. Without (1), at speed (v dt > l_r) one step's
    slip yields a larger yaw in the next and the steering would swing side to side. Where the two
    cannot both hold (speed gained in a bend) the steering eases off: the car runs wide.
    """
    lr = params[3]
    beta = slip_angle(delta, params)
    centre = beta - v * limits.dt / lr * jnp.sin(beta)
    turn = limits.max_lat_accel * limits.dt / jnp.maximum(v_mid, 1e-3)
    to_delta = lambda b: steer_for_slip(jnp.clip(b, -1.2, 1.2), params)  # noqa: E731
    steady = grip_steer_bound(v_mid, params, limits)
    lo = jnp.maximum(to_delta(centre - turn), -steady)
    hi = jnp.minimum(to_delta(centre + turn), steady)
    return jnp.minimum(jnp.maximum(new_delta, lo), hi)


def grip_steer_bound(v, params, limits: Limits):
    """Largest steering angle of steady cornering at speed v within max_lat_accel
    (v^2 sin(beta) / l_r = a_max), capped at max_steer."""
    sin_beta = jnp.clip(limits.max_lat_accel * params[..., 3] / jnp.maximum(v * v, 1e-6), 0.0, 0.99)
    return jnp.minimum(steer_for_slip(jnp.arcsin(sin_beta), params), limits.max_steer)


def step(state: VehicleState, steer_cmd, accel, limits: Limits) -> tuple[VehicleState, jax.Array]:
    """Advance one dt; returns the new state and the acceleration actually applied."""
    s = step_vector(state.as_vector(), steer_cmd, accel, state.params, limits)
    applied = (s[3] - state.v) / limits.dt
    return VehicleState(s[0], s[1], s[2], s[3], s[4], state.params), applied


def velocity(state: VehicleState) -> jax.Array:
    """World-frame velocity of the CG (along phi + beta)."""
    beta = slip_angle(state.delta, state.params)
    return state.v[..., None] * jnp.stack([jnp.cos(state.phi + beta), jnp.sin(state.phi + beta)], axis=-1)


def steer_for_yaw_rate(yaw_rate, v, params, limits: Limits):
    """Steering angle that gives `yaw_rate` at speed v (inverse of the model; clipped to limits)."""
    sin_beta = jnp.clip(yaw_rate * params[..., 3] / jnp.maximum(v, 0.5), -0.99, 0.99)
    return jnp.clip(steer_for_slip(jnp.arcsin(sin_beta), params), -limits.max_steer, limits.max_steer)


def random_params(key, p_named: float = 0.6) -> jax.Array:
    """The two reference vehicles, mixed with random sizes (so the policy generalises over L, l_f, l_r)."""
    k1, k2, k3 = jax.random.split(key, 3)
    named = jnp.where(jax.random.uniform(k1) < 0.5, jnp.array(CAR), jnp.array(TRUCK))
    u = jax.random.uniform(k2, (3,))
    wheelbase = 1.6 + 3.4 * u[0]
    frac = 0.4 + 0.2 * u[1]
    length = wheelbase * (1.2 + 0.4 * u[2])
    width = jnp.clip(0.6 * length, 1.4, 2.6)
    rand = jnp.array([length, width, wheelbase * (1 - frac), wheelbase * frac])
    return jnp.where(jax.random.uniform(k3) < p_named, named, rand).astype(jnp.float32)
