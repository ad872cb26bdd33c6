"""Actor and critic networks (REFERENCE §8: MLP [512, 256] ReLU, as FT).

Actor: obs (normalised) -> MLP -> (mean, log_std) of a tanh-squashed Gaussian over the 12
normalised actions (SAC / REDQ proper). The deterministic policy is tanh(mean); FT's variant uses
the same network with a fixed exploration std instead of log_std. The deployment loop (C) runs
exactly `deterministic_action`: dense layers with ReLU, then tanh of the first `action_dim` outputs.

Critic: (obs, action) -> MLP -> Q. The REDQ ensemble is N critics with STACKED parameters (leading
axis N) applied with `jax.vmap` (one fused computation over heads), never a Python list.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    # Compute dtype of the hidden layers (parameters stay float32): bfloat16 halves the memory
    # traffic of the (batch x width) activations; the output layer always computes in float32.
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x):
        dt = jnp.dtype(self.dtype)
        for i, h in enumerate(self.hidden):
            x = nn.relu(nn.Dense(h, dtype=dt, name=f"dense_{i}")(x))
        return nn.Dense(self.out, dtype=jnp.float32, name=f"dense_{len(self.hidden)}")(x.astype(jnp.float32))


class Actor(nn.Module):
    hidden: Sequence[int] = (512, 256)
    action_dim: int = 12

    @nn.compact
    def __call__(self, obs):
        out = MLP(self.hidden, 2 * self.action_dim, name="mlp")(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        # smooth squash of log_std into [LOG_STD_MIN, LOG_STD_MAX]
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(log_std) + 1.0)
        return mean, log_std


class Critic(nn.Module):
    hidden: Sequence[int] = (512, 256)
    dtype: str = "float32"  # hidden-layer compute dtype (REDQConfig.critic_dtype); Q is float32

    @nn.compact
    def __call__(self, obs, action):
        return MLP(self.hidden, 1, self.dtype, name="mlp")(jnp.concatenate([obs, action], -1))[..., 0]


def deterministic_action(actor: Actor, params, obs_norm):
    mean, _ = actor.apply(params, obs_norm)
    return jnp.tanh(mean)


def sample_action(actor: Actor, params, obs_norm, key, eps=None):
    """Reparameterised tanh-Gaussian sample and its log-probability (with the tanh correction).
    eps: the standard-normal noise (shape of the action batch) instead of drawing it from key."""
    mean, log_std = actor.apply(params, obs_norm)
    std = jnp.exp(log_std)
    if eps is None:
        eps = jax.random.normal(key, mean.shape)
    pre = mean + std * eps
    a = jnp.tanh(pre)
    logp = jnp.sum(-0.5 * eps**2 - log_std - 0.5 * jnp.log(2 * jnp.pi), -1)
    # log det of tanh: sum log(1 - tanh^2), numerically stable form
    logp -= jnp.sum(2.0 * (jnp.log(2.0) - pre - jax.nn.softplus(-2.0 * pre)), -1)
    return a, logp


def init_ensemble(critic: Critic, key, n: int, obs_dim: int, action_dim: int):
    """N critics' parameters stacked along a leading axis (vmap over init)."""
    keys = jax.random.split(key, n)
    return jax.vmap(lambda k: critic.init(k, jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))))(keys)


def ensemble_apply(critic: Critic, stacked_params, obs, action):
    """(N, batch) Q-values of all heads in one vmapped computation."""
    return jax.vmap(lambda p: critic.apply(p, obs, action))(stacked_params)


def dense_layers(params) -> list[tuple[jax.Array, jax.Array]]:
    """The actor's (kernel (in, out), bias (out,)) per dense layer, input to output: the export."""
    mlp = params["params"]["mlp"]
    return [(mlp[f"dense_{i}"]["kernel"], mlp[f"dense_{i}"]["bias"]) for i in range(len(mlp))]
