"""Run by tests/test_sharding.py in a subprocess with 4 forced host (CPU) devices: one sharded
iteration against the single-device iteration on the same data. Prints a JSON report."""

import os

os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
os.environ["JAX_PLATFORMS"] = "cpu"

import dataclasses  # noqa: E402
import json  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mjx_guidedog.agents.redq import REDQ, REDQConfig  # noqa: E402
from mjx_guidedog.agents.replay import Transition  # noqa: E402
from mjx_guidedog.env import EnvConfig  # noqa: E402
from mjx_guidedog.stages.offpolicy import LoopConfig, OffPolicyTrainer  # noqa: E402

P = jax.sharding.PartitionSpec


def maxdiff(a, b):
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))) if np.size(x) else 0.0
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def main():
    assert jax.local_device_count() == 4, jax.devices()
    redq = REDQConfig(variant="ft", num_critics=3, critic_hidden=(16, 16), actor_hidden=(16, 16), batch_size=16,
                      critic_updates_per_actor_update=2)
    # capacity == one insert: the buffer rows line up between layouts
    loop = LoopConfig(total_env_steps=64, num_envs=8, steps_per_iter=2, critic_updates_per_iter=2, initial_random_steps=0,
                      replay_capacity=16, normalizer_freeze=10**9, eval_episodes=2, eval_steps=10)
    single = OffPolicyTrainer(EnvConfig(), redq, dataclasses.replace(loop, devices=1))
    multi = OffPolicyTrainer(EnvConfig(), redq, dataclasses.replace(loop, devices=4))
    key = jax.random.PRNGKey(0)
    ts1, ts4 = single.init(key), multi.init(key)
    out = {"devices": jax.local_device_count(),
           "env_sharding": str(jax.tree_util.tree_leaves(ts4.env)[0].sharding)}
    # 1. collection (policy actions with per-env noise), normaliser and buffer insert
    ts1, m1 = single.iterate(ts1)
    ts4, m4 = multi.iterate(ts4)
    out["buffer_obs"] = maxdiff(ts1.buffer.data.obs, ts4.buffer.data.obs)
    out["buffer_reward"] = maxdiff(ts1.buffer.data.reward, ts4.buffer.data.reward)
    out["normalizer"] = maxdiff((ts1.norm.mean, ts1.norm.var), (ts4.norm.mean, ts4.norm.var))
    out["env_qpos"] = maxdiff(ts1.env.pipeline_state.qpos, ts4.env.pipeline_state.qpos)
    out["metric_reward"] = abs(float(m1["reward"]) - float(m4["reward"]))
    out["env_steps"] = [int(ts1.env_steps), int(ts4.env_steps)]
    # 2. the REDQ update on the same minibatch (split over the 4 devices vs whole on one), for FT's
    # variant and for REDQ proper (SAC: sampled actions in the target and the actor loss)
    k = jax.random.PRNGKey(1)
    B = redq.batch_size
    batch = Transition(obs=jax.random.normal(k, (B, single.obs_dim)), action=jax.random.uniform(k, (B, 12), minval=-1, maxval=1),
                       reward=jax.random.uniform(k, (B,)), next_obs=jax.random.normal(jax.random.fold_in(k, 1), (B, single.obs_dim)),
                       discount=(jnp.arange(B) % 3 > 0).astype(jnp.float32))
    for variant in ("ft", "redq"):
        cfg = dataclasses.replace(redq, variant=variant)
        one, four = REDQ(cfg, single.obs_dim, 12), REDQ(cfg, single.obs_dim, 12, axis_name="d")
        st0 = one.init(jax.random.PRNGKey(2))
        st_single, m_single = jax.jit(lambda st: one.update(st, lambda _: batch, k, 3))(st0)
        f = jax.jit(jax.shard_map(lambda st, b: four.update(st, lambda _: b, k, 3), mesh=multi.mesh,
                                  in_specs=(P(), P("d")), out_specs=(P(), P()), check_vma=False))
        st_multi, m_multi = f(st0, batch)
        sfx = "" if variant == "ft" else "_sac"
        out["update_actor" + sfx] = maxdiff(st_single.actor, st_multi.actor)
        out["update_critic" + sfx] = maxdiff(st_single.critic, st_multi.critic)
        out["update_alpha" + sfx] = abs(float(st_single.log_alpha) - float(st_multi.log_alpha))
        out["update_loss" + sfx] = abs(float(m_single["critic_loss"]) - float(m_multi["critic_loss"]))
        out["update_moved" + sfx] = maxdiff(st0.critic, st_single.critic)
    residual_checks(out)
    print("RESULT " + json.dumps(out))


def residual_checks(out):
    """The residual stage on the mesh: collection equals one device; a learning iteration keeps the
    replicated networks identical on every device; the classifier's weighted loss over the devices'
    draws equals the single-device loss (windows all alike, so any draw is the same batch)."""
    import tempfile
    from pathlib import Path

    from mjx_guidedog import checkpoint, config as config_lib
    from mjx_guidedog.agents import networks as nets
    from mjx_guidedog.stages import pretrained, residual

    actor = nets.Actor((16, 16), 12)
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 160)))
    norm = {"mean": np.zeros(160, np.float32), "var": np.ones(160, np.float32), "count": np.float32(1e5)}
    path = Path(tempfile.mkdtemp()) / "policy.msgpack"
    checkpoint.save_policy(path, params, norm, {"stage": "pretrain", "obs_dim": 160, "action_dim": 12,
                                                "actor_hidden": [16, 16], "env": config_lib.to_dict(EnvConfig())})
    base = residual.PRESETS["smoke"]
    # capacities == one insert (8 envs x 1 step; 8 windows): rows line up between layouts. One env
    # step: a falling robot's contacts turn float-level differences (other matmul shapes per
    # device) into visible ones within a few steps.
    loop = dataclasses.replace(base.train, num_envs=8, steps_per_iter=1, replay_capacity=8, initial_random_steps=0)
    cfg = dataclasses.replace(base, init=str(path), redq=dataclasses.replace(base.redq, batch_size=16), train=loop,
                              window_capacity=8, classifier_batch=16)
    pre = pretrained.load(path)
    one = residual.ResidualTrainer(dataclasses.replace(cfg, train=dataclasses.replace(loop, devices=1)), pre, None)
    four = residual.ResidualTrainer(dataclasses.replace(cfg, train=dataclasses.replace(loop, devices=4)), pre, None)
    key = jax.random.PRNGKey(5)
    t1, m1 = one.iterate(one.init(key))
    t4, m4 = four.iterate(four.init(key))
    out["res_env_qpos"] = maxdiff(t1.env.pipeline_state.qpos, t4.env.pipeline_state.qpos)
    out["res_buffer"] = maxdiff((t1.buffer.data.obs, t1.buffer.data.reward), (t4.buffer.data.obs, t4.buffer.data.reward))
    out["res_windows"] = maxdiff((t1.windows.x, t1.windows.label, t1.windows.weight),
                                 (t4.windows.x, t4.windows.label, t4.windows.weight))
    out["res_normalizer"] = maxdiff((t1.norm.mean, t1.norm.var), (t4.norm.mean, t4.norm.var))
    out["res_metric_force"] = abs(float(m1["handle_force"]) - float(m4["handle_force"]))
    out["res_env_sharding"] = str(jax.tree_util.tree_leaves(t4.env)[0].sharding)
    # replicated networks: every device's copy the same after the sharded update
    leaves = jax.tree_util.tree_leaves((t4.agent.actor, t4.agent.critic, t4.cls.params))
    out["res_replicas"] = max(float(np.max(np.abs(np.asarray(s.data) - np.asarray(x.addressable_shards[0].data))))
                              for x in leaves for s in x.addressable_shards)
    # classifier update: psum-weighted loss over the devices' draws == one device's
    win = t1.windows
    same = win.replace(x=jnp.broadcast_to(win.x[:1], win.x.shape), label=jnp.ones_like(win.label),
                       weight=jnp.ones_like(win.weight))
    k = jax.random.PRNGKey(7)
    c1, cm1 = jax.jit(lambda c, w: residual.classifier_updates(c, w, k, 2, 16))(t1.cls, same)
    f = jax.jit(jax.shard_map(lambda c, w: residual.classifier_updates(c, w, k, 2, 4, "d"), mesh=four.mesh,
                              in_specs=(P(), residual.Windows(x=P("d"), label=P("d"), weight=P("d"), intent=P("d"),
                                                              intent_weight=P("d"), ptr=P())),
                              out_specs=(P(), P()), check_vma=False))
    c4, cm4 = f(t1.cls, same)
    out["res_cls_loss"] = abs(float(cm1["classifier_loss"]) - float(cm4["classifier_loss"]))
    out["res_cls_params"] = maxdiff(c1.params, c4.params)
    out["res_cls_moved"] = maxdiff(t1.cls.params, c1.params)


if __name__ == "__main__":
    main()
