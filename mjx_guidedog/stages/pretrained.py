"""Loading a pre-trained run for the fine-tuning stages, and widening its inputs.

`load(path)` accepts a pretrain run directory (its `agent.msgpack`: actor, critics, targets and
normaliser, plus `config.json`) or any policy bundle (`policy.msgpack` ...: actor and normaliser
only; then the critics start fresh). `widen(...)` adds observation inputs (e.g. the classifier
output) to the actor, the critics and the normaliser with ZERO weights, so the widened networks
compute exactly what the pre-trained ones did until training moves them.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp

from .. import checkpoint as ckpt
from .. import config as config_lib
from .. import policy as policy_lib
from ..agents import networks as nets
from ..agents import normalizer as nz
from ..agents.redq import REDQ, REDQConfig, REDQState
from ..errors import GuidedogInputError


@dataclasses.dataclass
class Pretrained:
    actor: dict
    norm: nz.NormState
    agent: REDQState | None  # None when only a policy bundle was given
    redq_cfg: REDQConfig | None
    env_cfg: object  # EnvConfig the policy was trained with
    obs_dim: int
    source: str


def load(path: str | Path) -> Pretrained:
    path = Path(path)
    if not str(path):
        raise GuidedogInputError("--init", "give the pre-trained run directory or policy file")
    agent_file = path / "agent.msgpack" if path.is_dir() else None
    pol = policy_lib.load(path)  # validates the bundle, names the file on errors
    norm = pol.normalizer
    if agent_file is not None and agent_file.is_file() and (path / "config.json").is_file():
        from .pretrain import PretrainConfig

        pre = config_lib.from_dict(PretrainConfig, json.loads((path / "config.json").read_text()), str(path / "config.json"))
        agent = REDQ(pre.redq, pol.obs_dim, pol.action_dim)
        fresh = agent.init(jax.random.PRNGKey(0))
        try:
            tree, _ = ckpt.load_tree(agent_file, {"agent": fresh, "norm": nz.init(pol.obs_dim)})
        except GuidedogInputError as e:
            # an agent.msgpack saved before REDQState had its actor_anchor (the last field, so
            # the other arrays keep their positions): load without it, anchor to the saved actor
            try:
                tree, _ = ckpt.load_tree(agent_file, {"agent": fresh.replace(actor_anchor=None), "norm": nz.init(pol.obs_dim)})
            except GuidedogInputError:
                raise e from None
            tree["agent"] = tree["agent"].replace(actor_anchor=tree["agent"].actor)
        return Pretrained(tree["agent"].actor, tree["norm"], tree["agent"], pre.redq, pol.env_config, pol.obs_dim, str(path))
    return Pretrained(pol.params, norm, None, None, pol.env_config, pol.obs_dim, str(path))


# How the base's reference is re-anchored to the robot (EpisodeConfig): a base trained with two
# re-anchorings per cycle and heading kept across them walks another reference under the defaults
# (turning on command -+0.07 rad/s instead of -0.35 / +0.34 with the heading kept, experiments/
# results/pretrain_gpu_h200_mirror_yaw_anchors2/reference_speed_hold03/), so the stages on top
# of it take these from the base unless a --set names them.
REFERENCE_ANCHORING = ("anchor_phase", "anchors_per_cycle", "hold_heading_max_rad", "hold_progress_max_m")
# How a commanded speed factor reaches the base's reference (clip rate and stride): a base trained
# with the stride scaled (reference_stride_share 1) falls in 39-100% of the episodes when its
# speed-ups come through the clip's rate instead (experiments/results/pretrain_gpu_h100_stride_share/
# reference_speed_clip_rate/), so a stage that commands it must split the factor the same way.
REFERENCE_FROM_BASE = REFERENCE_ANCHORING + ("reference_stride_share",)


def with_base_anchoring(env_cfg, init: str | Path):
    """env_cfg with the base policy's (at `init`) REFERENCE_FROM_BASE episode settings."""
    base = policy_lib.load(init).env_config.episode
    return dataclasses.replace(env_cfg, episode=dataclasses.replace(
        env_cfg.episode, **{k: getattr(base, k) for k in REFERENCE_FROM_BASE}))


def _pad_rows(kernel, at: int, extra: int):
    """Insert `extra` zero rows at row `at` of a (..., in, out) kernel."""
    pad = jnp.zeros(kernel.shape[:-2] + (extra, kernel.shape[-1]), kernel.dtype)
    return jnp.concatenate([kernel[..., :at, :], pad, kernel[..., at:, :]], axis=-2)


def _widen_first(params, old_in: int, extra: int):
    p = jax.tree_util.tree_map(lambda x: x, params)  # shallow structural copy
    mlp = dict(p["params"]["mlp"])
    first = dict(mlp["dense_0"])
    first["kernel"] = _pad_rows(first["kernel"], old_in, extra)
    mlp["dense_0"] = first
    return {"params": {**p["params"], "mlp": mlp}}


def hidden_widths(actor_params) -> list[int]:
    """Hidden layer widths of an actor parameter tree (every Dense layer but the output's)."""
    return [int(kernel.shape[1]) for kernel, _ in nets.dense_layers(actor_params)[:-1]]


def check_actor_sizes(pre: Pretrained, actor_hidden) -> None:
    """The fine-tuned actor starts as the pre-trained one, so their hidden layers must match."""
    have = hidden_widths(pre.actor)
    if have != list(actor_hidden):
        raise GuidedogInputError(pre.source, f"the pre-trained actor's hidden layers {have} differ from "
                                 f"redq.actor_hidden {list(actor_hidden)} (add --set redq.actor_hidden="
                                 f"[{','.join(map(str, have))}])")


def widen(pre: Pretrained, new_obs_dim: int, agent: REDQ, key) -> tuple[REDQState, nz.NormState]:
    """A REDQState for `agent` (new obs size) starting from the pre-trained networks; fresh
    optimiser states (a new learning rate) and, without pre-trained critics, fresh critics."""
    extra = new_obs_dim - pre.obs_dim
    if extra < 0:
        raise GuidedogInputError(pre.source, f"the policy reads {pre.obs_dim} observations, more than the env's {new_obs_dim}")
    fresh = agent.init(key)
    actor = _widen_first(pre.actor, pre.obs_dim, extra)
    if jax.tree_util.tree_structure(actor) != jax.tree_util.tree_structure(fresh.actor) or any(
            a.shape != b.shape for a, b in zip(jax.tree_util.tree_leaves(actor), jax.tree_util.tree_leaves(fresh.actor))):
        check_actor_sizes(pre, agent.cfg.actor_hidden)
        raise GuidedogInputError(pre.source, "the pre-trained actor's layers differ from the fine-tuning actor's")
    if pre.agent is not None:
        critic = _widen_first(pre.agent.critic, pre.obs_dim, extra)  # critic input = [obs, action]
        critic_t = _widen_first(pre.agent.critic_target, pre.obs_dim, extra)
        if any(a.shape != b.shape for a, b in zip(jax.tree_util.tree_leaves(critic), jax.tree_util.tree_leaves(fresh.critic))):
            raise GuidedogInputError(pre.source, "the pre-trained critics' sizes differ from redq.critic_hidden/num_critics")
        log_alpha = pre.agent.log_alpha
    else:
        critic, critic_t, log_alpha = fresh.critic, fresh.critic_target, fresh.log_alpha
    st = REDQState(actor=actor, actor_target=actor, critic=critic, critic_target=critic_t,
                   actor_opt=agent.actor_tx.init(actor), critic_opt=agent.critic_tx.init(critic),
                   log_alpha=log_alpha, alpha_opt=agent.alpha_tx.init(log_alpha), actor_anchor=actor)
    norm = nz.NormState(mean=jnp.concatenate([pre.norm.mean, jnp.zeros(extra)]),
                        var=jnp.concatenate([pre.norm.var, jnp.ones(extra)]), count=pre.norm.count)
    return st, norm


def start_state(pre: Pretrained, trainer, seed: int):
    """The train loop's init_state for an OffPolicyTrainer that starts from `pre` (widened to the
    trainer's observations; fresh parts drawn from seed + 1)."""
    agent_state, norm = widen(pre, trainer.obs_dim, trainer.agent, jax.random.PRNGKey(seed + 1))
    return lambda key: trainer.init(key, agent_state, norm)
