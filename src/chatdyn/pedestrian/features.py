"""Pure JAX functions of a humanoid pose: heading frames, 6-D rotations, observations, AMP features.

The same `amp_features` runs on simulated states and on reference frames (qpos, qvel, body
positions), so the discriminator compares like with like.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from chatdyn.pedestrian import humanoid as H


def quat_to_mat(q: jnp.ndarray) -> jnp.ndarray:
    """wxyz quaternion(s) (..., 4) -> rotation matrices (..., 3, 3)."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def heading(root_quat: jnp.ndarray) -> jnp.ndarray:
    """Yaw of the pelvis x axis projected on the ground (radians)."""
    m = quat_to_mat(root_quat)
    return jnp.arctan2(m[..., 1, 0], m[..., 0, 0])


def yaw_mat_inv(yaw: jnp.ndarray) -> jnp.ndarray:
    """(..., 3, 3) rotation by -yaw about z: world -> heading frame."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, s, z], -1), jnp.stack([-s, c, z], -1), jnp.stack([z, z, o], -1)], -2)


def to_heading_2d(xy: jnp.ndarray, yaw: jnp.ndarray) -> jnp.ndarray:
    """World xy offsets (..., 2) into the heading frame; yaw broadcasts against xy[..., 0]."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]], -1)


def rot6d(mats: jnp.ndarray) -> jnp.ndarray:
    """First two columns of rotation matrices, flattened: (..., 3, 3) -> (..., 6)."""
    return jnp.concatenate([mats[..., :, 0], mats[..., :, 1]], axis=-1)


def proprioception(xpos, xquat, body_lin_vel, body_ang_vel) -> jnp.ndarray:
    """Body positions, 6-D rotations and velocities in the root's heading frame: (223,)."""
    root = xpos[0]
    yaw = heading(xquat[0])
    Rh = yaw_mat_inv(yaw)
    rel = (xpos[1:] - root) @ Rh.T
    rots = rot6d(Rh @ quat_to_mat(xquat)).reshape(-1)
    lin = (body_lin_vel @ Rh.T).reshape(-1)
    ang = (body_ang_vel @ Rh.T).reshape(-1)
    return jnp.concatenate([root[2:3], rel.reshape(-1), rots, lin, ang])


PROPRIO_SIZE = 1 + 3 * (H.NUM_BODIES - 1) + 6 * H.NUM_BODIES + 6 * H.NUM_BODIES


def observation_mirror(traj_points: int, extra: int) -> tuple[np.ndarray, np.ndarray]:
    """(index, sign) with `obs[..., index] * sign` the observation of the humanoid reflected through its heading
    frame's x-z plane (y -> -y, left and right bodies swapped): proprioception, then `traj_points` path points,
    then `extra` task values kept as they are (part 1's task slots are zeros; a task that fills them must
    define its own mirror). In the heading frame a reflection is M = diag(1, -1, 1): positions and linear
    velocities take M, rotations M R M (6-D: columns M c0 and -M c1), angular velocities (pseudo-vectors) -M."""
    perm = H.MIRROR_BODY_PERM
    vec = np.array([1.0, -1.0, 1.0])
    idx, sign = [np.array([0])], [np.array([1.0])]  # root height

    def block(start, bodies, width, s):
        i = start + (np.asarray(bodies)[:, None] * width + np.arange(width)[None, :])
        idx.append(i.reshape(-1))
        sign.append(np.tile(s, len(bodies)))
        return start + len(bodies) * width

    at = block(1, perm[1:] - 1, 3, vec)  # the 14 bodies after the pelvis, relative to it
    at = block(at, perm, 6, np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0]))
    at = block(at, perm, 3, vec)
    at = block(at, perm, 3, -vec)
    assert at == PROPRIO_SIZE
    idx.append(at + np.arange(2 * traj_points))
    sign.append(np.tile([1.0, -1.0], traj_points))
    at += 2 * traj_points
    idx.append(at + np.arange(extra))
    sign.append(np.ones(extra))
    return np.concatenate(idx).astype(np.int32), np.concatenate(sign).astype(np.float32)


def action_mirror() -> tuple[np.ndarray, np.ndarray]:
    """(index, sign): `a[..., index] * sign` is the reflected humanoid's PD action, for action maps that are
    themselves mirror-symmetric (both of humanoid.pd_action_map's)."""
    return H.MIRROR_JOINT_PERM.astype(np.int32), H.MIRROR_JOINT_SIGN.astype(np.float32)


def amp_features(qpos: jnp.ndarray, qvel: jnp.ndarray, xpos: jnp.ndarray) -> jnp.ndarray:
    """One frame's AMP features (84,): root height, root 6-D rotation, root velocities in the heading
    frame, hinge angles and velocities, key-body positions relative to the root (heading frame)."""
    root_quat = qpos[3:7]
    Rroot = quat_to_mat(root_quat)
    Rh = yaw_mat_inv(heading(root_quat))
    lin = Rh @ qvel[0:3]
    ang = Rh @ (Rroot @ qvel[3:6])  # MuJoCo's free-joint angular velocity is in the pelvis frame
    keys = (xpos[jnp.array(H.KEY_BODY_IDS)] - xpos[0]) @ Rh.T
    return jnp.concatenate([qpos[2:3], rot6d(Rh @ Rroot), lin, ang, qpos[7:], qvel[6:], keys.reshape(-1)])


AMP_FEATURE_SIZE = 1 + 6 + 3 + 3 + 2 * H.NUM_JOINTS + 3 * len(H.KEY_BODY_IDS)
