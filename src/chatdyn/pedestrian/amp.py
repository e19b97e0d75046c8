"""AMP discriminator on short windows of body features, with a gradient penalty on expert windows.

D sees `window` consecutive frames of `features.amp_features`, normalised with fixed statistics of
the reference clips. Two losses (TrainConfig.disc_loss):
* "lsgan" (AMP, Peng et al. 2021): expert windows score +1, policy windows -1; the style reward is
  max(0, 1 - 0.25 (D - 1)^2). It is flat (0) wherever D <= -1: windows the discriminator is sure of
  tell the policy nothing.
* "logistic" (the AMP implementations of IsaacGymEnvs, ASE and PACER): binary cross-entropy on the
  logit; the style reward is -log(1 - sigmoid(D)) = softplus(D), capped at -log(1e-4), whose slope
  sigmoid(D) stays positive however sure D is.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from chatdyn.errors import ChatDynError
from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian.motion.library import MotionLibrary
from chatdyn.rl.networks import make_mlp


def make_discriminator(hidden=(1024, 512), outputs: int = 1):
    """Output 0 is the discriminator logit; outputs 1.. (skill pretraining) the encoder's latent."""
    return make_mlp(hidden, outputs, act="relu", out_scale=1.0)


def expert_features(library: MotionLibrary) -> np.ndarray:
    """AMP features of every library frame (N, F)."""
    f = jax.jit(jax.vmap(Fe.amp_features))(jnp.asarray(library.qpos), jnp.asarray(library.qvel),
                                           jnp.asarray(library.body_pos))
    return np.asarray(f)


def windows(feats: jnp.ndarray, starts: jnp.ndarray, window: int) -> jnp.ndarray:
    """Flattened windows (len(starts), window * F) starting at `starts`."""
    idx = starts[:, None] + jnp.arange(window)[None, :]
    return feats[idx].reshape(starts.shape[0], -1)


DISC_LOSSES = ("lsgan", "logistic")
LOGISTIC_REWARD_CAP = float(-np.log(1e-4))  # IsaacGymEnvs' floor on 1 - D


def check_disc_loss(kind: str) -> None:
    if kind not in DISC_LOSSES:
        raise ChatDynError(f"disc_loss {kind!r}: expected one of {', '.join(DISC_LOSSES)}")


def style_reward(disc, params, x: jnp.ndarray, kind: str = "lsgan") -> jnp.ndarray:
    check_disc_loss(kind)
    d = disc.apply(params, x)[..., 0]
    if kind == "logistic":
        return jnp.minimum(jax.nn.softplus(d), LOGISTIC_REWARD_CAP)
    return jnp.maximum(0.0, 1.0 - 0.25 * (d - 1.0) ** 2)


# Regularisation as in the AMP reference implementation (logit 0.05, weight decay 1e-4): with the
# earlier 0.01 / none, a 23-minute GPU run ended with D(policy) ~ -0.96, i.e. a style reward of ~0.05
# that had saturated and no longer told the policy which way the reference motion lies.
LOGIT_REG = 0.05
WEIGHT_DECAY = 1e-4


def disc_loss(disc, params, expert: jnp.ndarray, policy: jnp.ndarray, grad_penalty: float = 5.0,
              logit_reg: float = LOGIT_REG, policy_weight: jnp.ndarray | None = None,
              weight_decay: float = WEIGHT_DECAY, kind: str = "lsgan") -> tuple[jnp.ndarray, dict]:
    """LSGAN or logistic loss (`kind`, see the module doc) + gradient penalty on expert windows + logit
    and weight regularisation; `policy_weight` (0/1) drops masked samples."""
    check_disc_loss(kind)
    d_exp = disc.apply(params, expert)[..., 0]
    d_pol = disc.apply(params, policy)[..., 0]
    w = jnp.ones_like(d_pol) if policy_weight is None else policy_weight
    if kind == "logistic":  # -log sigmoid(D) on expert windows, -log(1 - sigmoid(D)) on policy ones
        exp_term, pol_each = jnp.mean(jax.nn.softplus(-d_exp)), jax.nn.softplus(d_pol)
    else:
        exp_term, pol_each = jnp.mean((d_exp - 1.0) ** 2), (d_pol + 1.0) ** 2
    pol_term = jnp.sum(w * pol_each) / jnp.maximum(jnp.sum(w), 1.0)
    ls = 0.5 * (exp_term + pol_term)
    grad = jax.vmap(jax.grad(lambda x: disc.apply(params, x[None])[0, 0]))(expert)
    gp = jnp.mean(jnp.sum(grad**2, axis=-1))
    # keep the last layer small so the least-squares targets do not saturate the reward
    kernels = [v for k, v in jax.tree_util.tree_leaves_with_path(params) if "kernel" in jax.tree_util.keystr(k)]
    last = kernels[-1][..., :1]  # the logit column (an encoder head beside it is not a logit)
    wd = sum(jnp.sum(k**2) for k in kernels)
    loss = ls + 0.5 * grad_penalty * gp + logit_reg * jnp.sum(last**2) + weight_decay * wd
    return loss, {"disc_loss": ls, "disc_gp": gp, "d_expert": jnp.mean(d_exp),
                  "d_policy": jnp.sum(w * d_pol) / jnp.maximum(jnp.sum(w), 1.0)}


def _encoded(disc, params, x: jnp.ndarray) -> jnp.ndarray:
    """The encoder head's unit latent for windows x (skill pretraining: outputs 1.. of the disc net)."""
    from chatdyn.pedestrian.latent import unit

    return unit(disc.apply(params, x)[..., 1:])


def encoder_reward(disc, params, x: jnp.ndarray, z: jnp.ndarray) -> jnp.ndarray:
    """ASE's skill reward: how well the window x reveals the latent z that produced it, max(0, z . q(x))."""
    return jnp.maximum(0.0, jnp.sum(z * _encoded(disc, params, x), axis=-1))


def encoder_loss(disc, params, x: jnp.ndarray, z: jnp.ndarray, weight: jnp.ndarray) -> jnp.ndarray:
    """Negative mean cosine between the encoded windows and their latents (von Mises-Fisher log-likelihood)."""
    cos = jnp.sum(z * _encoded(disc, params, x), axis=-1)
    return -jnp.sum(weight * cos) / jnp.maximum(jnp.sum(weight), 1.0)
