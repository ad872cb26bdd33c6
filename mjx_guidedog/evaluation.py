"""Vmapped evaluation rollouts: K episodes of a fixed length with a deterministic policy.

Each of the K envs runs exactly one episode (later auto-resets are ignored): the return, length,
whether it reached the time limit, mean forward speed and per-term rewards are accumulated while
the episode is alive. Used by the training stages (progress evaluation) and `mjx_guidedog.evaluate`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .env import EnvConfig, GuideDogEnv
from .env.rewards import TERMS


def eval_env_config(cfg: EnvConfig, steps: int, perturb_mode: str | None = None,
                    gait_split: str | None = None, dr: bool | None = None) -> EnvConfig:
    """The env config for evaluation: no curriculum (episode length, feedback force cap, the
    reference range ramp), a fixed episode length, the clip at its own rate and heading (unless
    the agent commands them), chosen perturbation. The range ramp goes too because it scales the
    rate and yaw range by the env's own step count, which starts at 0 in an evaluation: left on,
    an evaluation asking for a turning reference would get a straight one."""
    ep = dataclasses.replace(cfg.episode, curriculum=False, max_steps=steps, reference_range_env_steps=0)
    if not ep.reference_command:  # commanded, the ranges are the command's (episodes start at 1, 0)
        ep = dataclasses.replace(ep, reference_rate=(1.0, 1.0), reference_yaw_rate=(0.0, 0.0))
    pert = dataclasses.replace(cfg.perturb, feedback_cap_env_steps=0)
    if perturb_mode is not None:
        pert = dataclasses.replace(pert, mode=perturb_mode)
    if gait_split is not None:
        pert = dataclasses.replace(pert, gait_split=gait_split)
    dr_cfg = cfg.dr if dr is None else dataclasses.replace(cfg.dr, enabled=dr)
    return dataclasses.replace(cfg, episode=ep, perturb=pert, dr=dr_cfg)


def make_evaluator(env: GuideDogEnv, num_episodes: int, steps: int,
                   policy: Callable[[object, jax.Array, jax.Array], jax.Array]):
    """Returns jitted `evaluate(policy_params, key) -> dict of (K,) arrays`.

    policy(params, obs, key) -> action for a batch of raw observations (it normalises itself;
    deterministic policies ignore the key)."""

    def run(params, key):
        k_reset, k_act = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(k_reset, num_episodes))
        zeros = jnp.zeros(num_episodes)
        acc0 = dict(alive=jnp.ones(num_episodes, bool), ret=zeros, length=zeros, success=zeros,
                    speed=zeros, yaw=zeros, **{f"r_{k}": zeros for k in TERMS})

        def body(carry, k):
            state, acc = carry
            a = policy(params, state.obs, k)
            nxt = jax.vmap(env.step)(state, a)
            alive = acc["alive"]
            f = alive.astype(jnp.float32)
            new = dict(
                ret=acc["ret"] + f * nxt.reward,
                length=acc["length"] + f,
                speed=acc["speed"] + f * nxt.metrics["forward_speed"],
                yaw=acc["yaw"] + f * nxt.metrics["yaw_rate"],
                success=jnp.where(alive & (nxt.done > 0), nxt.info["truncation"], acc["success"]),
                alive=alive & (nxt.done == 0),
                **{f"r_{k}": acc[f"r_{k}"] + f * nxt.metrics[f"reward/{k}"] for k in TERMS},
            )
            return (nxt, new), None

        (_, acc), _ = jax.lax.scan(body, (state, acc0), jax.random.split(k_act, steps))
        n = jnp.maximum(acc["length"], 1.0)
        out = dict(episode_return=acc["ret"], episode_length=acc["length"], success=acc["success"],
                   fell=1.0 - acc["success"], forward_speed=acc["speed"] / n, yaw_rate=acc["yaw"] / n)
        out.update({f"reward/{k}": acc[f"r_{k}"] / n for k in TERMS})
        return out

    return jax.jit(run)


def summarize(per_episode: dict, clip_speed: float | None = None, speed_tol: float = 0.2,
              max_step_reward: float = 1.0, steps: int | None = None) -> dict:
    """Mean, std and 95% CI (normal approximation) of every per-episode quantity; walking rate."""
    out = {}
    for k, v in per_episode.items():
        v = np.asarray(v, np.float64)
        n = len(v)
        sd = float(v.std(ddof=1)) if n > 1 else 0.0
        out[k] = {"mean": float(v.mean()), "std": sd, "ci95": 1.96 * sd / math.sqrt(max(n, 1))}
    if clip_speed is not None:
        speed = np.asarray(per_episode["forward_speed"])
        ok = (np.asarray(per_episode["success"]) > 0) & (np.abs(speed - clip_speed) <= speed_tol * clip_speed)
        out["walking_rate"] = float(ok.mean())
    if steps:
        r = np.asarray(per_episode["episode_return"]) / (max_step_reward * steps)
        out["normalized_return"] = {"mean": float(r.mean()), "std": float(r.std(ddof=1)) if len(r) > 1 else 0.0}
    out["episodes"] = int(len(np.asarray(per_episode["episode_return"])))
    return out
