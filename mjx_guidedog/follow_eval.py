"""Does the robot follow its human? Evaluation under feedback forces and under random pushes.

Feedback episodes (reactive model, PerturbConfig.feedback_model="reactive"): the robot walks for
1 s, then the person applies one feedback intent (pull back / push forward / twist left / right)
for 4 s through the handle spring-damper. Per episode:
  force            mean |F| at the handle while the feedback acts (N): what the person feels; a
                   robot that follows the hand's intended motion drives it to zero
  along_command    pull/push: mean over the feedback of (v - v_onset) . u, u the unit intended
                   velocity change (m/s; > 0 = it slowed down / sped up as asked)
                   twist: mean over the feedback of the heading change since the onset, signed so
                   that > 0 = it turned the way it was pulled (rad); the onset values are the
                   person's arm-filtered ones (FeedbackState.ref_velocity / ref_yaw)
  followed         along_command > 0 (moved in the commanded direction)
  fall_cause       index into FALL_CAUSES of what ended the episode before its time limit (the
                   env's fail/* flags, first set one), -1 if it did not end early
  correction_feedback / correction_free   (controllers with a base_action, the residual) mean
                   over the 12 joints of |a - a_base| while the feedback acts / outside it, in
                   normalised action units (the training log's residual_size, but of the
                   deterministic policy, without the exploration noise)
  start_clip_t     the clip time the episode's reference started at (s; EnvExtras.t_ref0), so the
                   gait phase at the feedback's onset can be read off
  intent_decoded   (a residual with an intent decoder) the fraction of the feedback steps in which
                   the decoder's most probable class is the acting intent: whether the residual's
                   input names the way, apart from whether its correction goes that way
Net of the unaided motion (evaluate_controller, follow_summary's `unaided`): the same episodes
again with the force capped at 0 N (same key: the same start phases, intents and hand path, and the
same first second, so the pair differs only by the force), and per intent the mean of along_command
minus the twin's (`<intent>_net_along`) and `net_followed_rate`, the fraction of episodes whose net
is > 0 (per intent `<intent>_net_followed`, to show which intents the misses are in). Why: a base
that speeds up by itself after the first second (the two-anchor H200 base, +0.29 m/s with no
force, experiments/results/command_oracle/mirror_yaw_anchors2_cap0001_mirror/)
scores every push forward as followed and every pull back as not, whatever the force did. Each
controller's own twin: for a deployable one (base, fine-tuned, residual reading the classifier or
its decoder) the twin is the same robot with no hand. A diagnostic that reads the intent from the
simulator (the residual's intent_oracle) still acts on it in its twin, so its net is the force's
part alone; experiments/command_oracle.py --net nets every row against the base's twin instead.
Random-push episodes (600 steps, pushes as in training): the imitation return and the fall rate,
which the follow behaviour must not cost.
"""

from __future__ import annotations

import copy
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from . import quat as Q
from .controllers import correction_size
from .env import EnvConfig, GuideDogEnv
from .env.perturbations import TWIST_LEFT, TWIST_RIGHT
from .evaluation import eval_env_config, summarize


FALL_CAUSES = ("contact", "root_pos", "root_rot", "joint_limit", "unstable")  # GuideDogEnv's fail/* metrics
# follow_summary's per-intent key prefixes, in the order of env.perturbations' intent ids
INTENT_NAMES = ("pull_back", "push_forward", "twist_left", "twist_right")


def follow_env_config(cfg: EnvConfig, steps: int = 165, dr: bool = False) -> EnvConfig:
    """cfg with one 4 s reactive feedback interval after 1 s of walking, no pushes, no DR (the
    protocol of every follow table; `dr` turns domain randomisation on, a robustness check)."""
    cfg = eval_env_config(cfg, steps, "feedback", dr=dr)
    return dataclasses.replace(cfg, perturb=dataclasses.replace(
        cfg.perturb, feedback_model="reactive", feedback_off_s=(1.0, 1.0), feedback_on_s=(4.0, 4.0)))


def unaided_config(cfg: EnvConfig) -> EnvConfig:
    """A follow config's force-free twin: the same intents and hand path, the force capped at 0 N."""
    return dataclasses.replace(cfg, perturb=dataclasses.replace(cfg.perturb, feedback_force_n=(0.0, 0.0)))


def with_feedback_force(env: GuideDogEnv, force_n) -> GuideDogEnv:
    """A shallow copy of env whose perturber draws the feedback magnitude from U(force_n[0],
    force_n[1]) and caps the reactive force at force_n[1] (N; traced values allowed), so rollouts
    that differ only in the force (a follow run and its force-free twin, a sweep of caps) share
    one compile. Nothing shared is mutated. The env's own config still holds its force: only the
    force-cap curriculum reads that, and evaluation configs have it off (eval_env_config)."""
    pert = copy.copy(env.perturber)
    pert.cfg = dataclasses.replace(env.perturber.cfg, feedback_force_n=(force_n[0], force_n[1]))
    out = copy.copy(env)
    out.perturber = pert
    return out


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def make_follow_eval(env: GuideDogEnv, controller, episodes: int, steps: int):
    """jitted run(key) -> dict of (episodes,) arrays (see module doc)."""
    return jax.jit(lambda key: follow_rollout(env, controller, episodes, steps, key))


def make_params_follow_eval(env: GuideDogEnv, make_controller, episodes: int, steps: int):
    """jitted run(params, key) -> make_follow_eval's dict for make_controller(params): one compile
    for every parameter set of one controller family (params: a pytree of arrays, or None)."""
    return jax.jit(lambda params, key: follow_rollout(env, make_controller(params), episodes, steps, key))


def follow_rollout(env: GuideDogEnv, controller, episodes: int, steps: int, key) -> dict:
    """make_follow_eval's rollout, unjitted: to trace inside a caller's jit whose controller is
    built from traced parameters (evaluate_controllers: one compile for many parameter sets)."""
    k_reset, k_act = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))
    carry = controller.init(episodes)
    z = jnp.zeros(episodes)
    acc0 = dict(alive=jnp.ones(episodes, bool), n=z, force=z, along=z, intent=jnp.zeros(episodes, jnp.int32),
                length=z, ret=z, cause=jnp.full(episodes, -1, jnp.int32), corr_on=z, corr_off=z, n_off=z,
                decoded=z)
    measure = hasattr(controller, "base_action")
    decoder = getattr(controller, "intent_params", None) is not None

    def body(c, k):
        state, carry, acc = c
        fb = state.info["env"].perturb.feedback
        active = fb.interval.active & acc["alive"]
        a = controller.act(carry, state, k)
        corr = correction_size(a, controller.base_action(carry, state)) if measure else z
        # the decoder's class of the window the action was chosen from (class 1 + intent)
        hit = (jnp.argmax(controller.intent_probs(carry, state), -1) == fb.intent + 1) if decoder else z
        nxt = jax.vmap(env.step)(state, a)
        carry, nxt = controller.observe(carry, nxt)
        # along-command motion, from the state the step ends in (before any auto-reset: the
        # episode's own values; ended episodes stop accumulating)
        v = nxt.pipeline_state.qvel[:, 0:2]
        yaw = Q.yaw(nxt.pipeline_state.qpos[:, 3:7])
        dv_cmd = fb.hand_vel - fb.ref_velocity
        u = dv_cmd / jnp.maximum(jnp.linalg.norm(dv_cmd, axis=-1, keepdims=True), 1e-6)
        lin = jnp.sum((v - fb.ref_velocity) * u, -1)
        twist = (fb.intent == TWIST_LEFT) | (fb.intent == TWIST_RIGHT)
        sign = jnp.where(fb.intent == TWIST_LEFT, 1.0, -1.0)
        ang = sign * _wrap(yaw - fb.ref_yaw)
        along = jnp.where(twist, ang, lin)
        ok = active & (nxt.done == 0)  # the auto-reset state is another episode's
        f = ok.astype(jnp.float32)
        alive = acc["alive"]
        off = alive & ~fb.interval.active  # up, no feedback acting: the correction's "free" steps
        flags = jnp.stack([nxt.metrics[f"fail/{c}"] > 0 for c in FALL_CAUSES], -1)
        failed = alive & jnp.any(flags, -1)  # a time-limit ending sets no fail/* flag
        new = dict(
            cause=jnp.where(failed, jnp.argmax(flags, -1).astype(jnp.int32), acc["cause"]),
            n=acc["n"] + f, force=acc["force"] + f * nxt.metrics["handle_force"], along=acc["along"] + f * along,
            intent=jnp.where(ok, fb.intent, acc["intent"]),
            length=acc["length"] + alive, ret=acc["ret"] + alive * nxt.reward,
            alive=alive & (nxt.done == 0),
            corr_on=acc["corr_on"] + f * corr, corr_off=acc["corr_off"] + off * corr, n_off=acc["n_off"] + off,
            decoded=acc["decoded"] + f * hit,
        )
        return (nxt, carry, new), None

    (_, _, acc), _ = jax.lax.scan(body, (state, carry, acc0), jax.random.split(k_act, steps))
    n = jnp.maximum(acc["n"], 1.0)
    out = dict(force=acc["force"] / n, along_command=acc["along"] / n, followed=(acc["along"] > 0) & (acc["n"] > 0),
               feedback_steps=acc["n"], intent=acc["intent"], episode_length=acc["length"], episode_return=acc["ret"],
               fall_cause=acc["cause"], start_clip_t=state.info["env"].t_ref0)
    if measure:
        out.update(correction_feedback=acc["corr_on"] / n, correction_free=acc["corr_off"] / jnp.maximum(acc["n_off"], 1.0))
    if decoder:
        out.update(intent_decoded=acc["decoded"] / n)
    return out


def follow_summary(per: dict, steps: int, unaided: dict | None = None) -> dict:
    """Per-episode arrays of make_follow_eval -> summary; `steps` = the episodes' step limit;
    `unaided`: the same run's arrays in unaided_config with the same key (module doc: net rows)."""
    per = {k: np.asarray(v) for k, v in per.items()}
    has = per["feedback_steps"] > 0
    if unaided is not None:
        both = has & (np.asarray(unaided["feedback_steps"]) > 0)
        net = per["along_command"] - np.asarray(unaided["along_command"])
    out = {"episodes": int(len(has)), "episodes_with_feedback": int(has.sum())}
    for k in ("force", "along_command"):
        v = per[k][has]
        out[k] = {"mean": float(v.mean()) if len(v) else float("nan"), "std": float(v.std()) if len(v) else float("nan")}
    out["followed_rate"] = float(per["followed"][has].mean()) if has.any() else float("nan")
    if "correction_feedback" in per:
        out["correction_feedback"] = float(per["correction_feedback"][has].mean()) if has.any() else float("nan")
        out["correction_free"] = float(per["correction_free"].mean())
    # the decoder's per-episode fractions, weighted by the episodes' feedback steps, over episodes m
    decoded = lambda m: float((per["intent_decoded"] * per["feedback_steps"] * m).sum()
                              / (per["feedback_steps"] * m).sum()) if m.any() else float("nan")
    if "intent_decoded" in per:
        out["intent_decoded"] = decoded(has)
    for i, name in enumerate(INTENT_NAMES):
        m = has & (per["intent"] == i)
        out[f"{name}_along"] = float(per["along_command"][m].mean()) if m.any() else float("nan")
        out[f"{name}_force"] = float(per["force"][m].mean()) if m.any() else float("nan")
        out[f"{name}_episodes"] = int(m.sum())
        if unaided is not None:
            mine = net[m & both]  # this intent's episodes with feedback in both runs
            out[f"{name}_net_along"] = float(mine.mean()) if len(mine) else float("nan")
            # which intent the misses are in: net_followed_rate over this intent's episodes
            out[f"{name}_net_followed"] = float((mine > 0).mean()) if len(mine) else float("nan")
        if "intent_decoded" in per:
            out[f"{name}_decoded"] = decoded(m)
        out[f"{name}_falls"] = {c: int((m & (per["fall_cause"] == j)).sum()) for j, c in enumerate(FALL_CAUSES)}
    if unaided is not None:
        out["net_followed_rate"] = float((net[both] > 0).mean()) if both.any() else float("nan")
    out["fell_rate"] = float((per["episode_length"] < steps).mean())  # ended before the time limit
    out["fall_causes"] = {c: int((per["fall_cause"] == j).sum()) for j, c in enumerate(FALL_CAUSES)}
    return out


def evaluate_controller(env_cfg: EnvConfig, make_controller, episodes: int = 100, follow_steps: int = 165,
                        push_steps: int = 600, seed: int = 0) -> dict:
    """Both evaluations for one controller. make_controller(env) -> controller."""
    return evaluate_controllers(env_cfg, lambda env, _: make_controller(env), [None], episodes, follow_steps,
                                push_steps, seed)[0]


def evaluate_controllers(env_cfg: EnvConfig, make_controller, params_list, episodes: int = 100, follow_steps: int = 165,
                         push_steps: int = 600, seed: int = 0, on_done=None) -> list[dict]:
    """Both evaluations (follow with its force-free twin, then random pushes) for one controller
    family at each parameter set in params_list: make_controller(env, params) -> controller, where
    params is a pytree of arrays (traced: the follow rollout, which its force-free twin shares,
    and the push rollout each compile once for the whole list, e.g. a run's snapshots) or None.
    Every entry sees the same episodes (the same keys). push_steps 0 skips the push episodes (their entry is then None). on_done(i, result) is called
    after each entry (a progress bar)."""
    import time

    t0 = time.time()
    print(f"follow evaluation: {episodes} feedback episodes x {follow_steps} steps and their force-free twins"
          + (f", then {episodes} push episodes x {push_steps} steps" if push_steps else "")
          + f" (the twins share the follow compile; minutes on a CPU){f' for {len(params_list)} parameter sets' if len(params_list) > 1 else ''}",
          flush=True)

    f_cfg = follow_env_config(env_cfg, follow_steps)
    f_env = GuideDogEnv(f_cfg, num_envs=episodes)

    @jax.jit
    def run_follow(params, key, force_n):  # the force and its twin (unaided_config's 0 N): one compile
        env = with_feedback_force(f_env, force_n)
        return follow_rollout(env, make_controller(env, params), episodes, follow_steps, key)

    force, free = jnp.asarray(f_cfg.perturb.feedback_force_n, jnp.float32), jnp.zeros(2, jnp.float32)
    run_push = None
    if push_steps:
        p_env = GuideDogEnv(eval_env_config(env_cfg, push_steps, "random", dr=False), num_envs=episodes)
        run_push = make_params_follow_eval(p_env, lambda params: make_controller(p_env, params), episodes, push_steps)
    out = []
    for i, params in enumerate(params_list):
        key = jax.random.PRNGKey(seed)  # the same key for the force and its twin: paired episodes
        follow = follow_summary(jax.device_get(run_follow(params, key, force)), follow_steps,
                                unaided=jax.device_get(run_follow(params, key, free)))
        push = None
        if run_push is not None:  # no feedback: returns/lengths only
            per = jax.device_get(run_push(params, jax.random.PRNGKey(seed + 1)))
            push = summarize({"episode_return": per["episode_return"], "episode_length": per["episode_length"]})
            push["fell_rate"] = float((np.asarray(per["episode_length"]) < push_steps).mean())
            if "correction_free" in per:  # no feedback in these episodes: every step counts as "free"
                push["correction"] = float(np.asarray(per["correction_free"]).mean())
        out.append({"follow": follow, "random_push": push})
        if on_done is not None:
            on_done(i, out[-1])
    print(f"follow evaluation done in {time.time() - t0:.0f} s", flush=True)
    return out


def finite(tree):
    """NaN/inf -> None, so the result is valid JSON."""
    if isinstance(tree, dict):
        return {k: finite(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [finite(v) for v in tree]
    if isinstance(tree, float) and not np.isfinite(tree):
        return None
    return tree
