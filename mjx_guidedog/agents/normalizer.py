"""Running mean/std observation normaliser, frozen after a number of samples (FT: 30k).

State is a pytree (a flax dataclass) updated with batches inside the jitted training step
(parallel-variance merge, float32). Once `count >= freeze_after`, `update` leaves it unchanged,
so the statistics the policy was trained with are the ones it is exported with.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

CLIP = 5.0  # normalised observations are clipped to +-5 std
STD_EPS = 1e-2  # std floor: constant inputs (e.g. a stuck sensor) do not blow up


@flax.struct.dataclass
class NormState:
    mean: jax.Array  # (obs_dim,)
    var: jax.Array  # (obs_dim,)
    count: jax.Array  # () float32 samples seen (stops growing when frozen)


def init(obs_dim: int) -> NormState:
    return NormState(mean=jnp.zeros(obs_dim), var=jnp.ones(obs_dim), count=jnp.zeros(()))


def update(state: NormState, batch: jax.Array, freeze_after: float, axis_name: str | None = None) -> NormState:
    """Merge a (B, obs_dim) batch unless frozen (Chan et al. parallel variance). Inside shard_map,
    `axis_name` merges the batches of all devices first (the same statistics everywhere)."""
    batch = batch.reshape(-1, batch.shape[-1])
    n = jnp.asarray(batch.shape[0], jnp.float32)
    b_mean = jnp.mean(batch, 0)
    b_var = jnp.var(batch, 0)
    if axis_name is not None:
        tot_n = jax.lax.psum(n, axis_name)
        g_mean = jax.lax.psum(b_mean * n, axis_name) / tot_n
        b_var = jax.lax.psum((b_var + (b_mean - g_mean) ** 2) * n, axis_name) / tot_n
        n, b_mean = tot_n, g_mean
    tot = state.count + n
    delta = b_mean - state.mean
    mean = state.mean + delta * n / tot
    m2 = state.var * state.count + b_var * n + delta**2 * state.count * n / tot
    new = NormState(mean=mean, var=m2 / tot, count=tot)
    frozen = state.count >= freeze_after
    return jax.tree_util.tree_map(lambda o, u: jnp.where(frozen, o, u), state, new)


def std(state: NormState) -> jax.Array:
    return jnp.maximum(jnp.sqrt(state.var), STD_EPS)


def normalize(state: NormState, obs: jax.Array) -> jax.Array:
    return jnp.clip((obs - state.mean) / std(state), -CLIP, CLIP)


def denormalize(state: NormState, obs_norm: jax.Array) -> jax.Array:
    """Inverse of normalize inside the clip (a clipped entry comes back at mean +- CLIP std)."""
    return obs_norm * std(state) + state.mean
