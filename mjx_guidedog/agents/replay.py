"""On-device ring replay buffer (a pytree of fixed-size arrays; no whole-buffer copy per insert).

Inserting a batch writes it with `lax.dynamic_update_slice` at the write pointer; inside a jitted
step whose buffer argument is donated, XLA performs the write in place. The capacity is a multiple
of the insert size, so an insert never wraps around mid-batch (checked at construction).
Observations are stored raw (unnormalised): the normaliser is applied when a batch is sampled.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp


class Transition(NamedTuple):
    obs: jax.Array  # (..., obs_dim)
    action: jax.Array  # (..., act_dim) normalised action in [-1, 1]
    reward: jax.Array  # (...)
    next_obs: jax.Array  # (..., obs_dim): the true next observation (before an auto-reset)
    discount: jax.Array  # (...) 0 after a failure (bootstrap 0), 1 otherwise (time limits bootstrap)


@flax.struct.dataclass
class Buffer:
    data: Transition  # arrays with a leading capacity axis
    ptr: jax.Array  # () int32 next write position
    size: jax.Array  # () int32 number of valid entries


def init(capacity: int, insert_size: int, obs_dim: int, act_dim: int) -> Buffer:
    if capacity % insert_size:
        raise ValueError(f"replay capacity {capacity} must be a multiple of the insert size {insert_size}")
    z = lambda *s: jnp.zeros((capacity,) + s, jnp.float32)
    return Buffer(data=Transition(z(obs_dim), z(act_dim), z(), z(obs_dim), z()),
                  ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def insert(buf: Buffer, batch: Transition) -> Buffer:
    """batch: arrays with a leading (insert_size,) axis."""
    n = batch.reward.shape[0]
    capacity = buf.data.reward.shape[0]
    data = jax.tree_util.tree_map(
        lambda d, b: jax.lax.dynamic_update_slice_in_dim(d, b.astype(d.dtype), buf.ptr, axis=0),
        buf.data, batch)
    return Buffer(data=data, ptr=(buf.ptr + n) % capacity, size=jnp.minimum(buf.size + n, capacity))


def sample(buf: Buffer, key: jax.Array, batch_size: int) -> Transition:
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return jax.tree_util.tree_map(lambda d: d[idx], buf.data)
