"""A trained policy bundle as a jittable deterministic policy: normalise, MLP, tanh.

`load(path) -> Policy` reads whatever `checkpoint.load_policy` accepts (a policy.msgpack, a run
directory, an orbax step directory), checks that the actor, the observation normaliser and the
meta agree with each other, and returns a `Policy` whose `act(obs)` is exactly what the deployment
loop (mjx_guidedog/deploy, C) runs:

    a = tanh(first action_dim outputs of MLP(clip((obs - mean) / max(sqrt(var), 1e-2), -5, 5)))

(agents/networks.deterministic_action on agents/normalizer.normalize; REFERENCE §3, §8). `Policy`
is a pytree (parameters and normaliser are leaves; the network shape, the env config and the meta
are static), so it can be passed into jitted functions or closed over. `Policy.env_config` is the
EnvConfig the policy was trained with (meta["env"]), which evaluation and export reuse.

`check_bundle` is the shared validation (also used by mjx_guidedog.export): every problem raises
GuidedogInputError naming the checkpoint.
"""

from __future__ import annotations

import json
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from . import checkpoint
from . import config as config_lib
from .agents import networks
from .agents import normalizer as norm_lib
from .errors import GuidedogInputError


def observation_size(env_cfg) -> int:
    """The env's observation size for an EnvConfig, without building the env."""
    from .env import perturbations
    from .env.guidedog import BASE_OBS_DIM

    o = env_cfg.obs
    return BASE_OBS_DIM + (1 if o.classifier_input else 0) + (perturbations.NUM_INTENTS if o.command_input else 0)


def check_bundle(actor_params, normalizer: dict, meta: dict, source) -> dict:
    """Validate a loaded bundle; returns numpy views of it:

    {"layers": [(kernel (in, out) float32, bias (out,) float32), ...], "mean", "var", "count",
     "obs_dim", "action_dim", "hidden", "env_config", "meta"}
    """
    if not isinstance(meta, dict):
        raise GuidedogInputError(source, "policy meta is not a JSON object")
    env_dict = meta.get("env")
    if env_dict is None and isinstance(meta.get("config"), dict):
        env_dict = meta["config"].get("env")  # orbax run directories: the stage config's env
    if not isinstance(env_dict, dict):
        raise GuidedogInputError(source, "policy meta holds no 'env' config (the EnvConfig the policy was trained with)")
    env_cfg = config_lib.from_dict(_env_config_cls(), env_dict, f"{source} meta.env")
    try:
        layers = [(np.asarray(k, np.float32), np.asarray(b, np.float32))
                  for k, b in networks.dense_layers(actor_params)]
    except (KeyError, TypeError, IndexError) as e:
        raise GuidedogInputError(source, f"actor parameters are not an Actor MLP ({type(e).__name__}: {e})") from None
    if len(layers) < 1:
        raise GuidedogInputError(source, "actor has no dense layers")
    for i, (k, b) in enumerate(layers):
        if k.ndim != 2 or b.shape != (k.shape[1],):
            raise GuidedogInputError(source, f"actor layer {i}: kernel {k.shape} and bias {b.shape} do not fit")
        if i and k.shape[0] != layers[i - 1][0].shape[1]:
            raise GuidedogInputError(source, f"actor layer {i} takes {k.shape[0]} inputs, layer {i - 1} gives "
                                     f"{layers[i - 1][0].shape[1]}")
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(b))):
            raise GuidedogInputError(source, f"actor layer {i} holds NaN or inf")
    obs_dim = int(layers[0][0].shape[0])
    out_dim = int(layers[-1][0].shape[1])
    hidden = [int(k.shape[1]) for k, _ in layers[:-1]]
    action_dim = int(meta.get("action_dim", out_dim // 2))
    if out_dim != 2 * action_dim:
        raise GuidedogInputError(source, f"actor gives {out_dim} outputs, expected 2 x action_dim = {2 * action_dim}")
    if action_dim != 12:
        raise GuidedogInputError(source, f"action_dim is {action_dim}; the A1 has 12 joints")
    if "obs_dim" in meta and int(meta["obs_dim"]) != obs_dim:
        raise GuidedogInputError(source, f"meta obs_dim {meta['obs_dim']} but the actor takes {obs_dim} inputs")
    if "actor_hidden" in meta and [int(h) for h in meta["actor_hidden"]] != hidden:
        raise GuidedogInputError(source, f"meta actor_hidden {meta['actor_hidden']} but the actor has {hidden}")
    expected = observation_size(env_cfg)
    if obs_dim != expected:
        raise GuidedogInputError(source, f"actor takes {obs_dim} inputs but its env config gives {expected}-D observations")
    if not isinstance(normalizer, dict) or not {"mean", "var"} <= set(normalizer):
        raise GuidedogInputError(source, "normalizer must hold 'mean' and 'var'")
    mean = np.asarray(normalizer["mean"], np.float32)
    var = np.asarray(normalizer["var"], np.float32)
    if mean.shape != (obs_dim,) or var.shape != (obs_dim,):
        raise GuidedogInputError(source, f"normalizer mean {mean.shape} / var {var.shape}, expected ({obs_dim},)")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var))) or np.any(var < 0):
        raise GuidedogInputError(source, "normalizer holds NaN/inf or a negative variance")
    count = float(np.asarray(normalizer.get("count", 0.0)))
    return {"layers": layers, "mean": mean, "var": var, "count": count, "obs_dim": obs_dim,
            "action_dim": action_dim, "hidden": hidden, "env_config": env_cfg, "meta": meta}


def _env_config_cls():
    from .env.config import EnvConfig

    return EnvConfig


@flax.struct.dataclass
class Policy:
    params: dict  # actor parameters (flax variables dict), float32
    normalizer: norm_lib.NormState
    hidden: tuple = flax.struct.field(pytree_node=False)
    action_dim: int = flax.struct.field(pytree_node=False)
    env_config: object = flax.struct.field(pytree_node=False)  # EnvConfig (frozen, hashable)
    meta_json: str = flax.struct.field(pytree_node=False)
    source: str = flax.struct.field(pytree_node=False)

    @property
    def actor(self) -> networks.Actor:
        return networks.Actor(hidden=self.hidden, action_dim=self.action_dim)

    @property
    def meta(self) -> dict:
        return json.loads(self.meta_json)

    @property
    def obs_dim(self) -> int:
        return int(self.normalizer.mean.shape[-1])

    def act(self, obs: jax.Array) -> jax.Array:
        """Deterministic action in [-1, 1]^12 for obs (..., obs_dim); pure and jittable."""
        return networks.deterministic_action(self.actor, self.params, norm_lib.normalize(self.normalizer, obs))


def from_parts(actor_params, normalizer: dict, meta: dict, source="<policy>") -> Policy:
    b = check_bundle(actor_params, normalizer, meta, source)
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), actor_params)
    norm = norm_lib.NormState(mean=jnp.asarray(b["mean"]), var=jnp.asarray(b["var"]),
                              count=jnp.asarray(b["count"], jnp.float32))
    return Policy(params=params, normalizer=norm, hidden=tuple(b["hidden"]), action_dim=b["action_dim"],
                  env_config=b["env_config"], meta_json=json.dumps(meta, sort_keys=True), source=str(source))


def load(path: str | Path) -> Policy:
    """The policy of a bundle / run directory / checkpoint step (see checkpoint.load_policy)."""
    actor_params, normalizer, meta = checkpoint.load_policy(path)
    return from_parts(actor_params, normalizer, meta, path)
