"""REDQ: target and losses by hand on a tiny ensemble, vmap == loop over heads, distinct subsets,
a probe problem whose Q is known, the replay ring and the normaliser."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_guidedog.agents import networks as nets
from mjx_guidedog.agents import normalizer as nz
from mjx_guidedog.agents import replay
from mjx_guidedog.agents.redq import REDQ, REDQConfig

OBS, ACT = 5, 3


def _constant_heads(agent: REDQ, st, values):
    """Critic heads whose output is the constant values[i] (zero kernels, last bias = value)."""
    def set_head(params, v):
        p = jax.tree_util.tree_map(jnp.zeros_like, params)
        last = f"dense_{len(agent.cfg.critic_hidden)}"
        return jax.tree_util.tree_map_with_path(
            lambda path, x: jnp.full_like(x, v) if (last in str(path) and "bias" in str(path)) else x, p)
    heads = [set_head(jax.tree_util.tree_map(lambda x: x[i], st.critic), v) for i, v in enumerate(values)]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *heads)


def _constant_actor(st, raw_log_std: float):
    """Actor with mean 0 and a fixed pre-squash log-std parameter."""
    p = jax.tree_util.tree_map(jnp.zeros_like, st.actor)
    return jax.tree_util.tree_map_with_path(
        lambda path, x: (x.at[ACT:].set(raw_log_std) if ("dense_2" in str(path) and "bias" in str(path)) else x), p)


@pytest.fixture(scope="module")
def tiny():
    agent = REDQ(REDQConfig(num_critics=4, subset_size=2, critic_hidden=(8, 8), actor_hidden=(8, 8),
                            batch_size=6, gamma=0.9, init_alpha=0.2, critic_updates_per_actor_update=2), OBS, ACT)
    st = agent.init(jax.random.PRNGKey(0))
    values = [1.0, 2.0, 3.0, 4.0]
    st = st.replace(critic=_constant_heads(agent, st, values), critic_target=_constant_heads(agent, st, [5.0, 6.0, 7.0, 8.0]),
                    actor=_constant_actor(st, 0.0))
    k = jax.random.PRNGKey(1)
    batch = replay.Transition(obs=jax.random.normal(k, (6, OBS)), action=jax.random.uniform(k, (6, ACT), minval=-1, maxval=1),
                              reward=jnp.arange(6.0), next_obs=jax.random.normal(jax.random.fold_in(k, 1), (6, OBS)),
                              discount=jnp.array([1.0, 1.0, 0.0, 1.0, 0.0, 1.0]))
    return agent, st, batch, values


def _logp_by_hand(a, log_std):
    pre = np.arctanh(np.clip(np.asarray(a, np.float64), -1 + 1e-7, 1 - 1e-7))
    std = math.exp(log_std)
    return np.sum(-0.5 * (pre / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi) - np.log(1 - np.tanh(pre) ** 2), -1)


def test_target_by_hand(tiny):
    agent, st, batch, _ = tiny
    key = jax.random.PRNGKey(7)
    y, idx = agent.target(st, batch, key)
    idx = np.asarray(idx)
    assert len(set(idx.tolist())) == 2
    q_min = min(5.0 + i for i in idx)  # target heads are the constants 5, 6, 7, 8
    # the next action and its log-prob, recomputed by hand from the same key
    k_a, _ = jax.random.split(key)
    a_next, _ = nets.sample_action(agent.actor_net, st.actor, batch.next_obs, k_a)
    log_std = nets.LOG_STD_MIN + 0.5 * (nets.LOG_STD_MAX - nets.LOG_STD_MIN) * (math.tanh(0.0) + 1)
    logp = _logp_by_hand(a_next, log_std)
    alpha = 0.2
    expect = np.arange(6.0) + 0.9 * np.asarray(batch.discount) * (q_min - alpha * logp)
    np.testing.assert_allclose(y, expect, rtol=1e-4, atol=1e-4)
    # failures (discount 0) bootstrap nothing
    np.testing.assert_allclose(np.asarray(y)[[2, 4]], [2.0, 4.0], atol=1e-6)


def test_critic_and_actor_losses_by_hand(tiny):
    agent, st, batch, values = tiny
    y = jnp.linspace(0.0, 5.0, 6)
    loss, q = agent.critic_loss(st.critic, batch, y)
    expect = np.mean([(v - np.asarray(y)) ** 2 for v in values])
    assert float(loss) == pytest.approx(expect, rel=1e-5)
    key = jax.random.PRNGKey(3)
    a_loss, (logp, _, _) = agent.actor_loss(st.actor, st.critic, st.log_alpha, batch.obs, key)
    a, _ = nets.sample_action(agent.actor_net, st.actor, batch.obs, key)
    log_std = nets.LOG_STD_MIN + 0.5 * (nets.LOG_STD_MAX - nets.LOG_STD_MIN)
    lp = _logp_by_hand(a, log_std)
    np.testing.assert_allclose(logp, lp, rtol=1e-4, atol=1e-4)
    # REDQ proper: alpha log pi minus the MEAN over all heads (2.5 here)
    assert float(a_loss) == pytest.approx(np.mean(0.2 * lp - 2.5), rel=1e-4, abs=1e-4)


def test_anchor_term_by_hand_and_the_anchor_stays_frozen(tiny):
    """anchor_weight w adds w * mean_B ||tanh(mu) - tanh(mu_anchor)||^2 to the actor loss; an update
    moves the actor, never the anchor, and logs the distance it pulled against."""
    agent, st, batch, _ = tiny
    w = 3.0
    anch = REDQ(REDQConfig(**{**agent.cfg.__dict__, "anchor_weight": w}), OBS, ACT)
    other = agent.init(jax.random.PRNGKey(11)).actor  # an anchor whose actions differ from tanh(0)
    key = jax.random.PRNGKey(3)
    plain, _ = agent.actor_loss(st.actor, st.critic, st.log_alpha, batch.obs, key, other)
    with_w, (_, dist, _) = anch.actor_loss(st.actor, st.critic, st.log_alpha, batch.obs, key, other)
    a_anchor = np.tanh(np.asarray(nets.Actor((8, 8), ACT).apply(other, batch.obs)[0], np.float64))
    by_hand = np.sum(a_anchor ** 2, -1)  # the actor's own action is tanh(0) = 0
    np.testing.assert_allclose(dist, by_hand, rtol=1e-5, atol=1e-7)
    assert float(with_w) == pytest.approx(float(plain) + w * by_hand.mean(), rel=1e-5, abs=1e-6)
    assert by_hand.mean() > 1e-4  # the check above is not 0 = 0
    # the initial state anchors to its own actor; an update leaves the anchor where it was
    fresh = anch.init(jax.random.PRNGKey(5))
    leaves = lambda t: jax.tree_util.tree_leaves(t)
    assert all(np.array_equal(a, b) for a, b in zip(leaves(fresh.actor_anchor), leaves(fresh.actor)))
    new, m = jax.jit(lambda s: anch.update(s, lambda k: batch, jax.random.PRNGKey(4), 2))(fresh)
    assert all(np.array_equal(a, b) for a, b in zip(leaves(new.actor_anchor), leaves(fresh.actor_anchor)))
    assert not all(np.array_equal(a, b) for a, b in zip(leaves(new.actor), leaves(fresh.actor)))
    assert float(m["anchor_dist"]) >= 0.0


def test_anchor_pulls_the_actor_back(tiny):
    """With flat critics (every head constant) the only actor gradient besides the entropy term is
    the anchor's: FT's actor (no entropy) started away from its anchor moves towards it."""
    agent, st, batch, _ = tiny
    ft = REDQ(REDQConfig(**{**agent.cfg.__dict__, "variant": "ft", "anchor_weight": 1.0, "actor_lr": 1e-2}), OBS, ACT)
    start = st.replace(actor=agent.init(jax.random.PRNGKey(12)).actor, actor_anchor=st.actor)
    d0 = float(jnp.mean(jnp.sum(jnp.square(ft.act(start.actor, batch.obs) - ft.act(start.actor_anchor, batch.obs)), -1)))
    new, _ = jax.jit(lambda s: ft.update(s, lambda k: batch, jax.random.PRNGKey(4), 20))(start)
    d1 = float(jnp.mean(jnp.sum(jnp.square(ft.act(new.actor, batch.obs) - ft.act(new.actor_anchor, batch.obs)), -1)))
    assert d0 > 1e-3 and d1 < 0.5 * d0


def test_mirror_term_by_hand_and_it_symmetrises_the_actor(tiny):
    """mirror_weight w adds w * mean_B ||tanh(mu(s)) - M_a tanh(mu(M_o s))||^2 (here M_o s = -s,
    M_a a = -a: a symmetric actor is odd); with flat critics FT's actor trained on it becomes
    more symmetric, and the update logs the distance."""
    agent, st, batch, _ = tiny
    w = 2.0
    sym = REDQ(REDQConfig(**{**agent.cfg.__dict__, "mirror_weight": w}), OBS, ACT)
    actor = agent.init(jax.random.PRNGKey(13)).actor  # not odd: its biases are random
    neg = lambda x: -x
    key = jax.random.PRNGKey(3)
    plain, _ = agent.actor_loss(actor, st.critic, st.log_alpha, batch.obs, key, None, (-batch.obs, neg))
    with_w, (_, _, mdist) = sym.actor_loss(actor, st.critic, st.log_alpha, batch.obs, key, None, (-batch.obs, neg))
    mu = lambda x: np.tanh(np.asarray(nets.Actor((8, 8), ACT).apply(actor, x)[0], np.float64))
    by_hand = np.sum((mu(batch.obs) + mu(-batch.obs)) ** 2, -1)
    np.testing.assert_allclose(mdist, by_hand, rtol=1e-4, atol=1e-6)
    assert by_hand.mean() > 1e-4
    assert float(with_w) == pytest.approx(float(plain) + w * by_hand.mean(), rel=1e-5, abs=1e-6)
    ft = REDQ(REDQConfig(**{**agent.cfg.__dict__, "variant": "ft", "mirror_weight": 1.0, "actor_lr": 1e-2}), OBS, ACT)
    start = st.replace(actor=actor)
    new, m = jax.jit(lambda s: ft.update(s, lambda k: batch, jax.random.PRNGKey(4), 20, mirror=(neg, neg)))(start)
    d1 = np.sum((np.asarray(ft.act(new.actor, batch.obs))
                 + np.asarray(ft.act(new.actor, -batch.obs))) ** 2, -1).mean()
    assert d1 < 0.5 * by_hand.mean() and float(m["mirror_dist"]) > 0
    # without the mirror maps (or at weight 0) there is no term and no metric
    _, m0 = jax.jit(lambda s: agent.update(s, lambda k: batch, jax.random.PRNGKey(4), 1))(start)
    assert "mirror_dist" not in m0


def test_ft_variant_target_uses_target_actor_and_no_entropy(tiny):
    agent, st, batch, _ = tiny
    ft = REDQ(REDQConfig(**{**agent.cfg.__dict__, "variant": "ft"}), OBS, ACT)
    y, idx = ft.target(st, batch, jax.random.PRNGKey(7))
    q_min = min(5.0 + i for i in np.asarray(idx))
    np.testing.assert_allclose(y, np.arange(6.0) + 0.9 * np.asarray(batch.discount) * q_min, rtol=1e-5)
    # exploration: deterministic action + N(0, 0.15), clipped
    a = ft.explore(st.actor, batch.obs, jax.random.PRNGKey(0))
    assert np.all(np.abs(np.asarray(a)) <= 1.0)
    assert 0.05 < float(jnp.std(a - ft.act(st.actor, batch.obs))) < 0.3


def test_update_without_actor_keeps_the_actor_and_trains_the_critics(tiny):
    """update_actor=False (critic warm-up, traced): actor, its target, temperature and their
    optimiser states unchanged, critics moved; True moves the actor. Same compiled function."""
    agent, st, batch, _ = tiny
    st = st.replace(actor=agent.init(jax.random.PRNGKey(9)).actor)  # a non-degenerate actor
    upd = jax.jit(lambda st, flag, n: agent.update(st, lambda k: batch, jax.random.PRNGKey(4), n, flag)[0],
                  static_argnums=2)
    frozen, moved = upd(st, jnp.asarray(False), 2), upd(st, jnp.asarray(True), 2)
    leaves = lambda t: jax.tree_util.tree_leaves(t)
    for f in ("actor", "actor_target", "actor_opt", "log_alpha", "alpha_opt"):
        assert all(np.array_equal(a, b) for a, b in zip(leaves(getattr(frozen, f)), leaves(getattr(st, f)))), f
    assert not all(np.array_equal(a, b) for a, b in zip(leaves(frozen.critic), leaves(st.critic)))
    # one round (G critic steps, then the actor step): the critics do not depend on the flag
    one_frozen, one_moved = upd(st, jnp.asarray(False), 1), upd(st, jnp.asarray(True), 1)
    assert all(np.array_equal(a, b) for a, b in zip(leaves(one_frozen.critic), leaves(one_moved.critic)))
    assert not all(np.array_equal(a, b) for a, b in zip(leaves(moved.actor), leaves(st.actor)))


def test_vmapped_ensemble_equals_loop_over_heads():
    agent = REDQ(REDQConfig(num_critics=5, critic_hidden=(16, 16)), OBS, ACT)
    st = agent.init(jax.random.PRNGKey(2))
    obs, act = jax.random.normal(jax.random.PRNGKey(3), (7, OBS)), jax.random.uniform(jax.random.PRNGKey(4), (7, ACT))
    q = agent.q_all(st.critic, obs, act)
    loop = jnp.stack([agent.critic_net.apply(jax.tree_util.tree_map(lambda x: x[i], st.critic), obs, act) for i in range(5)])
    np.testing.assert_allclose(q, loop, rtol=1e-5, atol=1e-6)
    # and the heads really differ (independent initialisations)
    assert float(jnp.std(q[:, 0])) > 1e-3


def test_bfloat16_critics_keep_float32_state_and_match_float32():
    """redq.critic_dtype=bfloat16: the same parameters (float32, same tree), Q-values, losses and
    gradients in float32, Q within bfloat16 rounding of the float32 critics', and a critic step
    that changes every head."""
    cfg = REDQConfig(num_critics=3, critic_hidden=(64, 64), batch_size=32)
    f32 = REDQ(cfg, OBS, ACT)
    bf16 = REDQ(REDQConfig(**{**cfg.__dict__, "critic_dtype": "bfloat16"}), OBS, ACT)
    st = f32.init(jax.random.PRNGKey(5))
    assert jax.tree_util.tree_structure(bf16.init(jax.random.PRNGKey(5))) == jax.tree_util.tree_structure(st)
    k = jax.random.PRNGKey(6)
    obs, act = jax.random.normal(k, (32, OBS)), jax.random.uniform(k, (32, ACT), minval=-1, maxval=1)
    q32, q16 = f32.q_all(st.critic, obs, act), bf16.q_all(st.critic, obs, act)
    assert q16.dtype == jnp.float32 and q16.shape == (3, 32)
    scale = float(jnp.max(jnp.abs(q32)))
    assert 0 < float(jnp.max(jnp.abs(q16 - q32))) < 0.05 * scale  # bfloat16 rounding, not another function
    batch = replay.Transition(obs=obs, action=act, reward=jnp.ones(32), next_obs=obs[::-1], discount=jnp.ones(32))
    new, m = jax.jit(bf16.critic_step)(st, batch, k)
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(new.critic))
    assert np.isfinite(float(m["critic_loss"]))
    moved = jax.tree_util.tree_map(lambda a, b: jnp.max(jnp.abs(a - b), axis=tuple(range(1, a.ndim))), new.critic, st.critic)
    assert all(bool(jnp.all(x > 0)) for x in jax.tree_util.tree_leaves(moved))


def test_subsets_are_m_distinct_heads():
    agent = REDQ(REDQConfig(num_critics=10, subset_size=3), OBS, ACT)
    subs = np.asarray(jax.vmap(agent.subset)(jax.random.split(jax.random.PRNGKey(0), 2000)))
    assert subs.shape == (2000, 3)
    assert all(len(set(s)) == 3 for s in subs)
    counts = np.bincount(subs.ravel(), minlength=10)
    assert counts.min() > 0.8 * 600 and counts.max() < 1.2 * 600  # every head drawn about equally


@pytest.mark.parametrize("variant", ["ft", "redq"])
def test_probe_q_converges_to_known_value(variant):
    """Reward 1 every step, never terminating, gamma 0.5: Q = 1 / (1 - 0.5) = 2 for every (s, a)
    (the FT variant has no entropy term; for REDQ proper alpha is made negligible). Terminal
    transitions (discount 0) of reward 1 would give Q = 1: half of the buffer is such, on a
    distinguishable observation, so both values must be learned."""
    cfg = REDQConfig(variant=variant, num_critics=4, subset_size=2, critic_hidden=(32, 32), actor_hidden=(16, 16),
                     batch_size=64, gamma=0.5, critic_lr=3e-3, tau=0.05, init_alpha=1e-6, alpha_lr=0.0,
                     critic_updates_per_actor_update=5)
    agent = REDQ(cfg, 2, ACT)
    st = agent.init(jax.random.PRNGKey(0))
    n = 256
    k = jax.random.PRNGKey(1)
    term = (jnp.arange(n) % 2).astype(jnp.float32)  # 1 = terminal transition
    obs = jnp.stack([term, jnp.ones(n)], -1)
    data = replay.Transition(obs=obs, action=jax.random.uniform(k, (n, ACT), minval=-1, maxval=1),
                             reward=jnp.ones(n), next_obs=obs, discount=1.0 - term)
    buf = replay.init(n, n, 2, ACT)
    buf = replay.insert(buf, data)
    st, _ = jax.jit(lambda st: agent.update(st, lambda kk: replay.sample(buf, kk, 64), jax.random.PRNGKey(2), 300))(st)
    q_live = agent.q_all(st.critic, jnp.array([[0.0, 1.0]] * 8), jax.random.uniform(k, (8, ACT), minval=-1, maxval=1))
    q_term = agent.q_all(st.critic, jnp.array([[1.0, 1.0]] * 8), jax.random.uniform(k, (8, ACT), minval=-1, maxval=1))
    assert float(jnp.mean(q_live)) == pytest.approx(2.0, abs=0.1)
    assert float(jnp.mean(q_term)) == pytest.approx(1.0, abs=0.1)


def test_replay_ring_buffer_wraps_without_copy():
    buf = replay.init(8, 4, 2, 1)
    mk = lambda v: replay.Transition(obs=jnp.full((4, 2), v), action=jnp.full((4, 1), v), reward=jnp.full((4,), v),
                                     next_obs=jnp.full((4, 2), v), discount=jnp.ones(4))
    ins = jax.jit(replay.insert, donate_argnums=0)
    for v in (1.0, 2.0, 3.0):
        buf = ins(buf, mk(v))
    assert int(buf.size) == 8 and int(buf.ptr) == 4
    np.testing.assert_allclose(buf.data.reward, [3, 3, 3, 3, 2, 2, 2, 2])
    s = replay.sample(buf, jax.random.PRNGKey(0), 100)
    assert set(np.asarray(s.reward).tolist()) <= {2.0, 3.0}
    with pytest.raises(ValueError):
        replay.init(10, 4, 2, 1)


def test_normalizer_statistics_and_freeze():
    x = jax.random.normal(jax.random.PRNGKey(0), (1000, 3)) * jnp.array([1.0, 2.0, 0.5]) + jnp.array([0.0, 5.0, -1.0])
    s = nz.init(3)
    for chunk in jnp.split(x, 10):
        s = nz.update(s, chunk, freeze_after=600.0)
    # frozen after the 600th sample: statistics of the first 600 only
    np.testing.assert_allclose(s.mean, x[:600].mean(0), atol=1e-4)
    np.testing.assert_allclose(s.var, x[:600].var(0), rtol=1e-3)
    assert float(s.count) == 600
    n = nz.normalize(s, jnp.array([[0.0, 5.0, -1.0], [100.0, 5.0, -1.0]]))
    assert float(n[1, 0]) == nz.CLIP
