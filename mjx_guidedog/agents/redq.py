"""REDQ: randomised ensembled double Q-learning (Chen et al. 2021; REFERENCE §8), pure JAX.

N critics live in ONE stacked parameter tree (leading axis N) and are applied with vmap. Per
minibatch a random subset of M distinct heads (jax.random.choice, replace=False) forms the target
    y = r + gamma * discount * ( min_{i in M} Q_targ_i(s', a') - alpha * log pi(a'|s') ),
with a' ~ pi(.|s') (discount = 0 after a failure, 1 after a time limit: time limits bootstrap).
Every critic is regressed on y; G critic updates run per actor update inside one lax.scan.

Two actor variants (config `variant`):
  "redq"  REDQ proper: SAC tanh-Gaussian actor with automatic temperature; the actor maximises the
          MEAN over all N critics of Q(s, a~pi) - alpha log pi.
  "ft"    FT's variant: deterministic actor tanh(mean) with a fixed exploration std, a Polyak target
          actor gives a' = mu_targ(s'), no entropy terms; the actor maximises the mean over critics.

Anchor (config `anchor_weight`, both variants): the actor loss may add
    anchor_weight * mean_B || tanh(mean_theta(s)) - tanh(mean_anchor(s)) ||^2,
the anchor being the actor the run started from (REDQState.actor_anchor, frozen). It is for runs
that start from a pre-trained actor with fresh critics: the gradient of a barely trained critic
moves a walking actor anywhere, the anchor keeps it near the walk until the critics know better.

Mirror symmetry (config `mirror_weight`, both variants; Yu, Turk & Liu 2018): the actor loss may add
    mirror_weight * mean_B || tanh(mean_theta(s)) - M_a tanh(mean_theta(M_o s)) ||^2,
M_o / M_a the left-right mirror of the observation / action, which the caller passes to `update`
(`mirror=(obs_fn, act_fn)`, obs_fn on normalised observations: mjx_guidedog/mirror.py and
stages/offpolicy.py). For robots whose body and task are symmetric: the gait learned without it
can be lopsided (experiments/results/mirror_probe: the walking base drifts right and cannot turn
left), one learned with it has the same authority both ways.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Literal

import flax.struct
import jax
import jax.numpy as jnp
import optax

from . import networks as nets
from .replay import Transition


CRITIC_DTYPES = ("float32", "bfloat16")  # REDQConfig.critic_dtype's choices


@dataclasses.dataclass(frozen=True)
class REDQConfig:
    variant: Literal["redq", "ft"] = "redq"
    num_critics: int = 10  # N
    subset_size: int = 2  # M, heads in the target min
    critic_hidden: tuple[int, ...] = (512, 256)
    actor_hidden: tuple[int, ...] = (512, 256)
    batch_size: int = 512
    critic_lr: float = 3e-4
    actor_lr: float = 3e-4
    alpha_lr: float = 1e-3
    gamma: float = 0.95
    tau: float = 5e-3  # Polyak rate of the target networks
    critic_updates_per_actor_update: int = 20  # G (REDQ: critic UTD 20, actor UTD 1)
    # Initial SAC temperature. The imitation reward is at most 1 per step while a 12-D policy's
    # entropy is O(10) nats, so SAC's usual 0.1-1 makes the entropy bonus outweigh the reward
    # (seen on the GPU: entropy stayed at +7 and the reward fell); 0.005 keeps it a tie-breaker.
    init_alpha: float = 0.005
    target_entropy: float | None = None  # default: -action_dim
    ft_exploration_std: float = 0.15  # normalised action units (FT)
    grad_clip: float = 0.0  # global-norm clip of each gradient; 0 = off
    # Compute dtype of the critics' hidden layers: "bfloat16" keeps float32 parameters, optimiser
    # state, Q-values and losses but stores the (N x batch x width) activations in half the bytes,
    # which is what bounds the fused ensemble update at large batch (experiments/results/
    # bench_redq_h100_precision). Not yet used in a training run.
    critic_dtype: Literal["float32", "bfloat16"] = "float32"
    # Weight of the squared distance (normalised action units, summed over the 12 joints, averaged
    # over the minibatch) between the actor's deterministic action and the anchor's, in the units
    # of Q (reward x steps). 0 = off (pre-training from scratch); the distance is logged either way.
    anchor_weight: float = 0.0
    # Weight of the symmetry loss (squared distance, normalised action units summed over the
    # joints, between the action and the mirror image of the action on the mirrored observation),
    # in the units of Q. 0 = off; > 0 needs the caller's mirror maps (update(..., mirror=...)).
    mirror_weight: float = 0.0

    def validate(self):
        if not 1 <= self.subset_size <= self.num_critics:
            return "redq.subset_size must be in [1, redq.num_critics]"
        if self.batch_size < 1 or self.critic_updates_per_actor_update < 1:
            return "redq.batch_size and redq.critic_updates_per_actor_update must be >= 1"
        if not 0 < self.gamma < 1 or not 0 < self.tau <= 1:
            return "redq.gamma must be in (0, 1) and redq.tau in (0, 1]"
        if self.critic_dtype not in CRITIC_DTYPES:
            return f"redq.critic_dtype must be one of {', '.join(CRITIC_DTYPES)}"
        if not self.anchor_weight >= 0:
            return "redq.anchor_weight must be >= 0"
        if not self.mirror_weight >= 0:
            return "redq.mirror_weight must be >= 0"
        return None


@flax.struct.dataclass
class REDQState:
    actor: dict
    actor_target: dict
    critic: dict  # stacked: every leaf has a leading axis N
    critic_target: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    log_alpha: jax.Array
    alpha_opt: optax.OptState
    actor_anchor: dict  # the actor the run started from (frozen; REDQConfig.anchor_weight)


class REDQ:
    """Static parts (networks, optimisers, sizes) + pure functions of REDQState."""

    def __init__(self, cfg: REDQConfig, obs_dim: int, action_dim: int, axis_name: str | None = None):
        """axis_name: inside shard_map over a device mesh, the mesh axis whose devices each hold a
        slice of the minibatch; gradients (and logged losses) are averaged over it, so every
        device applies the same update to its replicated parameters (data parallelism)."""
        self.cfg = cfg
        self.axis_name = axis_name
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self.actor_net = nets.Actor(tuple(cfg.actor_hidden), action_dim)
        self.critic_net = nets.Critic(tuple(cfg.critic_hidden), cfg.critic_dtype)
        clip = [optax.clip_by_global_norm(cfg.grad_clip)] if cfg.grad_clip > 0 else []
        self.actor_tx = optax.chain(*clip, optax.adam(cfg.actor_lr))
        self.critic_tx = optax.chain(*clip, optax.adam(cfg.critic_lr))
        self.alpha_tx = optax.adam(cfg.alpha_lr)
        self.target_entropy = -float(action_dim) if cfg.target_entropy is None else cfg.target_entropy

    # ------------------------------------------------------------------------------- creation
    def init(self, key) -> REDQState:
        ka, kc = jax.random.split(key)
        actor = self.actor_net.init(ka, jnp.zeros((1, self.obs_dim)))
        critic = nets.init_ensemble(self.critic_net, kc, self.cfg.num_critics, self.obs_dim, self.action_dim)
        log_alpha = jnp.log(jnp.asarray(self.cfg.init_alpha, jnp.float32))
        return REDQState(actor=actor, actor_target=actor, critic=critic, critic_target=critic,
                         actor_opt=self.actor_tx.init(actor), critic_opt=self.critic_tx.init(critic),
                         log_alpha=log_alpha, alpha_opt=self.alpha_tx.init(log_alpha), actor_anchor=actor)

    # ---------------------------------------------------------------------------------- acting
    def act(self, actor_params, obs_norm):
        """Deterministic action tanh(mean) (evaluation and deployment)."""
        return nets.deterministic_action(self.actor_net, actor_params, obs_norm)

    def _mean(self, tree):
        """Average over the data-parallel devices (identity on one device)."""
        if self.axis_name is None:
            return tree
        return jax.lax.pmean(tree, self.axis_name)

    def _noise(self, key, batch: int) -> jax.Array:
        """(batch, action_dim) standard-normal noise of the policy samples in the losses. Sharded,
        every device draws the noise of the whole minibatch and keeps its own rows, so the update
        equals the single-device one on the same minibatch (a (B, 12) draw: negligible)."""
        if self.axis_name is None:
            return jax.random.normal(key, (batch, self.action_dim))
        n = jax.lax.psum(1, self.axis_name)
        full = jax.random.normal(key, (batch * n, self.action_dim))
        return jax.lax.dynamic_slice_in_dim(full, jax.lax.axis_index(self.axis_name) * batch, batch)

    def explore_per_env(self, actor_params, obs_norm, keys):
        """explore with one key per row (B, 2): the noise of an env depends on its own key only,
        whichever device holds it (sharded and single-device runs draw the same actions)."""
        return jax.vmap(lambda o, k: self.explore(actor_params, o[None], k)[0])(obs_norm, keys)

    def explore(self, actor_params, obs_norm, key):
        if self.cfg.variant == "ft":
            a = self.act(actor_params, obs_norm)
            return jnp.clip(a + self.cfg.ft_exploration_std * jax.random.normal(key, a.shape), -1.0, 1.0)
        return nets.sample_action(self.actor_net, actor_params, obs_norm, key)[0]

    # --------------------------------------------------------------------------------- critics
    def q_all(self, critic_params, obs, action):
        """(N, B) Q-values of every head, one vmapped computation."""
        return nets.ensemble_apply(self.critic_net, critic_params, obs, action)

    def subset(self, key) -> jax.Array:
        """M distinct head indices."""
        return jax.random.choice(key, self.cfg.num_critics, (self.cfg.subset_size,), replace=False)

    def target(self, st: REDQState, batch: Transition, key) -> tuple[jax.Array, jax.Array]:
        """(y (B,), subset indices (M,)). batch observations are already normalised."""
        k_a, k_s = jax.random.split(key)
        alpha = jnp.exp(st.log_alpha)
        if self.cfg.variant == "ft":
            a_next = self.act(st.actor_target, batch.next_obs)
            ent = 0.0
        else:
            a_next, logp = nets.sample_action(self.actor_net, st.actor, batch.next_obs, k_a,
                                              self._noise(k_a, batch.next_obs.shape[0]))
            ent = -alpha * logp
        idx = self.subset(k_s)
        sub = jax.tree_util.tree_map(lambda x: x[idx], st.critic_target)
        q_next = jnp.min(self.q_all(sub, batch.next_obs, a_next), axis=0)
        y = batch.reward + self.cfg.gamma * batch.discount * (q_next + ent)
        return jax.lax.stop_gradient(y), idx

    def critic_loss(self, critic_params, batch: Transition, y):
        q = self.q_all(critic_params, batch.obs, batch.action)  # (N, B)
        loss = jnp.mean(jnp.square(q - y[None]))
        return loss, q

    def critic_step(self, st: REDQState, batch: Transition, key) -> tuple[REDQState, dict]:
        y, _ = self.target(st, batch, key)
        (loss, q), grads = jax.value_and_grad(self.critic_loss, has_aux=True)(st.critic, batch, y)
        grads = self._mean(grads)
        upd, opt = self.critic_tx.update(grads, st.critic_opt, st.critic)
        critic = optax.apply_updates(st.critic, upd)
        tgt = optax.incremental_update(critic, st.critic_target, self.cfg.tau)
        metrics = self._mean({"critic_loss": loss, "q_mean": jnp.mean(q), "q_head_std": jnp.mean(jnp.std(q, 0)),
                              "target_mean": jnp.mean(y)})
        return st.replace(critic=critic, critic_target=tgt, critic_opt=opt), metrics

    # ----------------------------------------------------------------------------------- actor
    def actor_loss(self, actor_params, critic_params, log_alpha, obs, key, anchor_params=None, mirror=None):
        """(loss, (log pi (B,), anchor distance (B,), mirror distance (B,))); the anchor term only
        with anchor_params, the symmetry term only with mirror = (mirrored normalised obs (B, D),
        action mirror map) and mirror_weight > 0."""
        if self.cfg.variant == "ft":
            a = self.act(actor_params, obs)
            logp = jnp.zeros(obs.shape[0])
            alpha = 0.0
        else:
            a, logp = nets.sample_action(self.actor_net, actor_params, obs, key, self._noise(key, obs.shape[0]))
            alpha = jnp.exp(log_alpha)
        q = jnp.mean(self.q_all(critic_params, obs, a), axis=0)  # mean over ALL heads (REDQ)
        loss = jnp.mean(alpha * logp - q)
        zero = jnp.zeros(obs.shape[0])
        mean_a = self.act(actor_params, obs)
        dist = zero
        if anchor_params is not None:
            dist = jnp.sum(jnp.square(mean_a - self.act(anchor_params, obs)), -1)
            loss = loss + self.cfg.anchor_weight * jnp.mean(dist)
        mdist = zero
        if mirror is not None and self.cfg.mirror_weight > 0:
            obs_m, act_mirror = mirror
            mdist = jnp.sum(jnp.square(mean_a - act_mirror(self.act(actor_params, obs_m))), -1)
            loss = loss + self.cfg.mirror_weight * jnp.mean(mdist)
        return loss, (logp, dist, mdist)

    def actor_step(self, st: REDQState, obs, key, mirror=None) -> tuple[REDQState, dict]:
        """mirror: None or (normalised-obs mirror, action mirror) (REDQConfig.mirror_weight)."""
        m = None if mirror is None else (mirror[0](obs), mirror[1])
        (loss, (logp, dist, mdist)), grads = jax.value_and_grad(self.actor_loss, has_aux=True)(
            st.actor, st.critic, st.log_alpha, obs, key, st.actor_anchor, m)
        grads = self._mean(grads)
        upd, opt = self.actor_tx.update(grads, st.actor_opt, st.actor)
        actor = optax.apply_updates(st.actor, upd)
        st = st.replace(actor=actor, actor_opt=opt)
        metrics = {"actor_loss": loss, "entropy": -jnp.mean(logp), "anchor_dist": jnp.mean(dist)}
        if m is not None:
            metrics["mirror_dist"] = jnp.mean(mdist)
        metrics = self._mean(metrics)
        if self.cfg.variant == "ft":
            st = st.replace(actor_target=optax.incremental_update(actor, st.actor_target, self.cfg.tau))
        else:
            lp = jax.lax.stop_gradient(logp)
            a_loss, a_grad = jax.value_and_grad(lambda la: -jnp.mean(la * (lp + self.target_entropy)))(st.log_alpha)
            a_loss, a_grad = self._mean((a_loss, a_grad))
            a_upd, a_opt = self.alpha_tx.update(a_grad, st.alpha_opt, st.log_alpha)
            st = st.replace(log_alpha=optax.apply_updates(st.log_alpha, a_upd), alpha_opt=a_opt)
            metrics["alpha_loss"] = a_loss
        metrics["alpha"] = jnp.exp(st.log_alpha)
        return st, metrics

    # ------------------------------------------------------------------------------- the scan
    def update(self, st: REDQState, sample: Callable[[jax.Array], Transition], key,
               num_actor_updates: int, update_actor=True, mirror=None) -> tuple[REDQState, dict]:
        """num_actor_updates x (G critic updates, then one actor update), all inside lax.scan.
        `sample(key)` returns a minibatch with normalised observations. update_actor (a Python or
        traced bool): False keeps the actor, its target, the temperature and their optimiser
        states as they are (critic warm-up; the actor step is still computed, its result dropped).
        mirror: (obs_fn, act_fn) for the symmetry loss (REDQConfig.mirror_weight), obs_fn mapping
        a normalised minibatch to the normalised mirror images."""
        G = self.cfg.critic_updates_per_actor_update

        def critic_body(st, k):
            k_b, k_t = jax.random.split(k)
            return self.critic_step(st, sample(k_b), k_t)

        def outer(st, k):
            kc, kb, ka = jax.random.split(k, 3)
            st, cm = jax.lax.scan(critic_body, st, jax.random.split(kc, G))
            new, am = self.actor_step(st, sample(kb).obs, ka, mirror)
            if update_actor is not True:
                keep = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.where(update_actor, x, y), a, b)
                new = new.replace(**{f: keep(getattr(new, f), getattr(st, f)) for f in
                                     ("actor", "actor_target", "actor_opt", "log_alpha", "alpha_opt")})
            return new, {**jax.tree_util.tree_map(jnp.mean, cm), **am}

        st, m = jax.lax.scan(outer, st, jax.random.split(key, num_actor_updates))
        return st, jax.tree_util.tree_map(jnp.mean, m)
