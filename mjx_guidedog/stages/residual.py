"""Residual fine-tuning (PAPER Fig. 5): a separate policy on top of the frozen pre-trained one.

    python -m mjx_guidedog.train --stage residual --init runs/pretrain-random-s0 [--classifier C.msgpack]

The pre-trained actor is FROZEN (it is a constant of the jitted step, never an optimiser
argument). Per control step:
    a_base, f = base actor (tanh mean, last hidden layer) of the 160-D observation
    p         = the LSTM classifier's streaming P(human force) over the joint torques
    delta     = residual actor([a_base, f, p (, w)])                (REDQ, tanh-Gaussian; w: with
                                                                     obs_window K, the last K steps of
                                                                     the classifier's sensor features)
    action    = clip(a_base + residual_scale * p * delta, -1, 1)    (gated by p: a push, p ~ 0,
                                                                     leaves the base policy alone;
                                                                     with reference_command 2 more
                                                                     entries, clip(p * (command_scale
                                                                     * delta_c + intent_command
                                                                     prior)))
Reward: the fine-tune terms of the paper (r_f torque, r_h torso height, weights 0.05 / 0.01 with
the imitation terms at 0.45 / 0.04 / 0.2 / 0.15 / 0.1) plus a follow term r_follow =
exp(-(|F_handle| / follow_scale_n)^2) (weight w_follow): the person's force at the handle, which
the reactive feedback model makes vanish exactly when the robot moves as the person intends (the
paper's r_f only sees the force through the joint torques, and rewards resisting it as much as
yielding). Optionally (reward.w_follow_vel, 0 by default) a follow-velocity term: the trunk's
velocity against the hand's intended one while the person acts, the part of the force that does
not saturate at a low force cap; and (correction_weight, 0 by default) a cost on the size of the
applied correction. Training runs under reactive feedback forces and random pushes.

ONE jitted step per iteration updates both parameter sets: it scans the env steps (collecting the
residual's transitions and, per env, a ring of the last `window` torques and labels), inserts the
labelled windows (label 1 when a human force acted for the last `label_steps` steps, 0 when none
did; mixed or too-young windows get weight 0) into a window ring, then runs the residual's REDQ
update scan and `classifier_updates_per_iter` Adam steps of the classifier's weighted
cross-entropy on windows from the same rollouts.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from .. import checkpoint as ckpt
from .. import config as config_lib
from .. import distributed, follow_eval
from ..agents import classifier as clf
from ..agents import intent as intent_lib
from ..agents import normalizer as nz
from ..agents import replay
from ..agents.redq import REDQ, REDQConfig, REDQState
from ..controllers import (ClassifierHook, PolicyController, ResidualController, correction_cost, correction_size,
                           intent_input, push_window, residual_action, residual_observation)
from ..env import FINETUNE_PERTURB, BatchedEnv, EnvConfig, EpisodeConfig, GuideDogEnv, RandomizationConfig, RewardConfig
from ..env.guidedog import BASE_OBS_DIM, COMMAND_DIM
from ..errors import GuidedogInputError
from ..evaluation import eval_env_config, summarize
from . import backend_is_accelerator, pretrained
from .offpolicy import LoopConfig, MeshParallel, train


@dataclasses.dataclass(frozen=True)
class ResidualConfig:
    seed: int = 0
    init: str = ""  # the frozen pre-trained run / policy (required)
    classifier: str = ""  # a classifier.msgpack to start from; "" = a fresh LSTM
    residual_scale: float = 0.3  # largest correction, normalised action units; 0 = none (command only)
    # the residual's reference-command entries (env.episode.reference_command) are command_scale x
    # its actor's, in the env's command units ([-1, 1] spans each command range), added to the
    # intent_command prior. 1 = the whole range. Why smaller: with the prior already going the
    # commanded way (controllers.DecoderCommandController: 90% / 93% net, 102-103% of the push
    # return, experiments/results/intent_decoder/), the residual then refines it instead of
    # replacing it, and its exploration noise moves the command by at most this much.
    command_scale: float = 1.0
    # reward cost of the applied joint correction: correction_weight * mean_j ((a - a_base) /
    # residual_scale)^2, in [0, correction_weight] per step (the imitation terms sum to <= 0.94).
    # Residual RL keeps corrections small this way; at a low force cap the follow terms give
    # little, and unpenalised corrections grew and cost the walk (experiments/results/STAGE3_LOG.md).
    # The reference command entries are not charged. The env's episode_return leaves it out.
    # At 0.5 it did not shrink the deterministic corrections in a 500 k-step CPU run (0.152 during
    # feedback vs 0.147 without it, follow_eval), where residual_scale 0.1 did (STAGE3_LOG).
    correction_weight: float = 0.0
    gate_by_classifier: bool = True
    classifier_window: int = 32  # control steps (a fresh classifier; a loaded one keeps its own)
    classifier_hidden: int = 64
    classifier_lr: float = 1e-3
    classifier_updates_per_iter: int = 4
    classifier_batch: int = 256
    window_capacity: int = 16_384  # labelled windows kept (a multiple of num_envs)
    label_steps: int = 8
    follow_episodes: int = 100
    # control steps of the classifier's sensor features (its `features`: torque, joint velocity,
    # IMU) the residual also reads, flattened after [a_base, f, p]; 0 = the paper's input only.
    # Which way the person pulls is clearer in the recent sensors than in the base's features
    # (experiments/intent_probe.py: a probe names the intent in 90% of the feedback steps from a
    # 16-step window, 78% from [a_base, f]). At most the classifier's window.
    obs_window: int = 0
    # hidden units of an intent decoder (agents/intent.py) trained beside the classifier in the
    # same jitted step (its lr, updates per iteration and batch) on the same obs_window steps; its
    # 5 probabilities (none, pull back, push forward, twist left, twist right) go after the
    # window in the residual's input. 0 = none. The raw window alone taught one correction for
    # every intent (STAGE3_LOG, follow-velocity weight 2.0).
    intent_hidden: int = 0
    # diagnostic: the residual's 5 intent inputs are the one-hot of the simulator's true intent
    # instead of the decoder's probabilities (the decoder still trains and is scored): whether a
    # residual that KNOWS the way learns to go that way. No deployed robot has this input.
    intent_oracle: bool = False
    # an intent decoder fitted off-line (experiments/intent_decoder.py's decoder.msgpack) to start
    # the decoder from, instead of fresh weights; its window must be obs_window, its hidden units
    # intent_hidden and its features the classifier's. Why: trained from scratch in the
    # residual's own episodes the decoder named the acting intent in 35% of the follow
    # evaluation's feedback steps, the off-line one 81-83% (experiments/results/intent_decoder/).
    intent_init: str = ""
    # the decoder's learning rate in the shared step; < 0: classifier_lr; 0: frozen (its loss and
    # accuracy are still computed and logged in the same jitted step)
    intent_lr: float = -1.0
    # gain of a reference-command prior from the intent decoder (env.episode.reference_command; 0 =
    # none): the command the decoder's probabilities ask for (controllers.intent_command: the
    # expected pull back -> slowest rate, push forward -> fastest, twist -> largest yaw rate that
    # way) is added to the residual's own command entries, so the residual learns a correction to
    # it instead of the whole mapping. Why: with the true intent this command alone goes the
    # commanded way in 81-89% of the follow episodes on the GPU bases (command_oracle.py), while
    # residuals that had the intent in their input and learned the command turned one way for
    # every twist (57-65%, experiments/results/STAGE3_LOG.md). Measured so far: no gain (CPU,
    # 300 k env steps: 60% net against 79% without it, the residual learned the one-way turn again;
    # results/residual_cpu_mirror_yaw_anchors2_hold015_intent_command; its snapshots every 25.6 k
    # env steps swing between 64% and 86% against the base's 85%,
    # results/residual_cpu_intent_command_snapshots; one H100, 7.5 M env steps: 87% against 85%).
    intent_command: float = 0.0
    env: EnvConfig = EnvConfig()
    redq: REDQConfig = REDQConfig()
    train: LoopConfig = LoopConfig()

    def validate(self):
        if self.env.perturb.mode not in ("feedback", "feedback+random"):
            return "residual trains under feedback forces: env.perturb.mode = feedback or feedback+random"
        if self.env.obs.classifier_input or self.env.obs.command_input:
            return "residual: the base policy reads the 160-D pre-training observation (env.obs extras off)"
        if self.train.critic_updates_per_iter % self.redq.critic_updates_per_actor_update:
            return "train.critic_updates_per_iter must be a multiple of redq.critic_updates_per_actor_update"
        if self.window_capacity % self.train.num_envs:
            return "window_capacity must be a multiple of train.num_envs"
        if not 1 <= self.label_steps <= self.classifier_window:
            return "label_steps must be in [1, classifier_window]"
        if self.obs_window < 0:
            return "obs_window must be >= 0"
        if self.intent_hidden < 0 or (self.intent_hidden and not self.obs_window):
            return "intent_hidden must be >= 0, and > 0 only with obs_window > 0 (the steps it reads)"
        if self.intent_init and not self.intent_hidden:
            return "intent_init starts the intent decoder from a file: set intent_hidden > 0 (its hidden units) too"
        if self.intent_oracle and not self.intent_hidden:
            return "intent_oracle replaces the intent decoder's input: set intent_hidden > 0 too"
        if self.intent_command < 0 or (self.intent_command and not (self.intent_hidden and self.env.episode.reference_command)):
            return "intent_command must be >= 0, and > 0 only with intent_hidden > 0 and env.episode.reference_command"
        if self.redq.mirror_weight > 0:
            return "redq.mirror_weight is for the pretrain and finetune stages (the residual's input has no mirror image)"
        if not self.residual_scale >= 0 or not self.command_scale > 0:
            return "residual_scale must be >= 0 and command_scale > 0"
        if self.residual_scale == 0 and not self.env.episode.reference_command:
            return "residual_scale 0 leaves the residual nothing to act on: set env.episode.reference_command (its command entries)"
        if self.correction_weight < 0 or (self.correction_weight and self.residual_scale == 0):
            return "correction_weight must be >= 0, and 0 with residual_scale 0 (no joint correction to charge)"
        if not self.classifier and self.obs_window > self.classifier_window:
            return "obs_window must be at most classifier_window (the fresh classifier's window)"
        return None


RESIDUAL_REWARD = RewardConfig(w_pose=0.45, w_joint_vel=0.04, w_end_effector=0.2, w_root_pose=0.15, w_root_vel=0.1,
                               w_force=0.05, w_height=0.01, w_follow=0.3)


def residual_env(dr: bool = True) -> EnvConfig:
    return EnvConfig(reward=RESIDUAL_REWARD, episode=EpisodeConfig(max_steps=600),
                     perturb=FINETUNE_PERTURB,
                     dr=RandomizationConfig(enabled=dr))


PRESETS = {
    "cpu": ResidualConfig(env=residual_env(), redq=REDQConfig(critic_hidden=(256, 256), actor_hidden=(256, 256), batch_size=256,
                                                              critic_updates_per_actor_update=4),
                          train=LoopConfig(total_env_steps=100_000, num_envs=32, steps_per_iter=16, critic_updates_per_iter=8,
                                           initial_random_steps=5_000, replay_capacity=100_000, log_every=5, eval_every=0,
                                           checkpoint_every=50), window_capacity=8192, follow_episodes=32),
    "gpu": ResidualConfig(env=residual_env(), redq=REDQConfig(critic_hidden=(256, 256), actor_hidden=(256, 256), batch_size=4096,
                                                              critic_updates_per_actor_update=4),
                          train=LoopConfig(total_env_steps=30_000_000, num_envs=2048, steps_per_iter=8, critic_updates_per_iter=32,
                                           initial_random_steps=200_000, replay_capacity=2_000_000, log_every=10, eval_every=0,
                                           checkpoint_every=200), window_capacity=131_072, classifier_batch=1024),
    "smoke": ResidualConfig(env=residual_env(dr=False), redq=REDQConfig(num_critics=3, critic_hidden=(32, 32), actor_hidden=(32, 32),
                                                                        batch_size=32, critic_updates_per_actor_update=2),
                            train=LoopConfig(total_env_steps=256, num_envs=4, steps_per_iter=8, critic_updates_per_iter=2,
                                             initial_random_steps=32, replay_capacity=512, log_every=2, eval_every=0,
                                             eval_episodes=2, eval_steps=20, checkpoint_every=4),
                            classifier_window=8, label_steps=4, classifier_hidden=8, classifier_batch=16,
                            classifier_updates_per_iter=2, window_capacity=64, follow_episodes=0),
}


@flax.struct.dataclass
class Windows:
    x: jax.Array  # (C, T, F) raw classifier features
    label: jax.Array  # (C,) float 0/1
    weight: jax.Array  # (C,) 1 = a usable window
    intent: jax.Array  # (C,) int32 intent class at the window's last step (intent.intent_class)
    intent_weight: jax.Array  # (C,) 1 = its newest obs_window steps all belong to one episode
    ptr: jax.Array  # () int32


@flax.struct.dataclass
class ResidualState:
    agent: REDQState  # the residual actor and its critics
    norm: nz.NormState  # running normaliser of the residual observation
    cls: clf.TrainState  # the classifier, trained in the same step
    intent: clf.TrainState | None  # the intent decoder (intent_hidden > 0), trained in the same step
    env: object
    buffer: replay.Buffer
    windows: Windows
    feat_ring: jax.Array  # (E, T, F) the last T steps' classifier features, oldest first
    label_ring: jax.Array  # (E, T) their labels
    age: jax.Array  # (E,) control steps since the env's episode began
    cls_carry: clf.StreamCarry
    key: jax.Array
    env_steps: jax.Array
    updates: jax.Array


class ResidualTrainer(MeshParallel):
    """Same interface as OffPolicyTrainer for stages/offpolicy.train, and the same data parallelism
    (`train.devices`, several processes): envs, replay buffer, the per-env torque rings and the
    labelled-window ring are split over the mesh; REDQ and classifier gradients are averaged."""

    def __init__(self, cfg: ResidualConfig, pre: pretrained.Pretrained, cls_init: tuple | None,
                 intent_init: dict | None = None):
        """intent_init: the parameters of cfg.intent_init (load_intent_init's), or None: fresh."""
        self.cfg, self.loop, self.env_cfg, self.redq_cfg = cfg, cfg.train, cfg.env, cfg.redq
        l = cfg.train
        if pre.obs_dim != BASE_OBS_DIM:
            raise GuidedogInputError(pre.source, f"the base policy must read the {BASE_OBS_DIM}-D pre-training observation")
        self.pre = pre
        self._init_mesh(l.devices, l.num_envs, {"redq.batch_size": cfg.redq.batch_size,
                                                "classifier_batch": cfg.classifier_batch,
                                                "window_capacity": cfg.window_capacity})
        self.local_batch = cfg.redq.batch_size // self.n_dev
        self.local_cls_batch = cfg.classifier_batch // self.n_dev
        self.env = GuideDogEnv(cfg.env, num_envs=l.num_envs)
        self.batched = BatchedEnv(self.env, l.num_envs)
        self.base_actor, self.base_norm = pre.actor, pre.norm
        self.cls_params0, meta = cls_init if cls_init else (None, {})
        self.window = int(meta.get("window") or cfg.classifier_window)
        self.features = tuple(meta.get("features", ("torque",)))
        self.feat_dim = clf.features_width(self.features)
        check_obs_window(cfg, self.window)
        self.intent_params0 = intent_init
        base_feat = pretrained.hidden_widths(pre.actor)[-1]  # the base's feature vector: its last hidden layer
        self.res_obs_dim = (12 + base_feat + 1 + cfg.obs_window * self.feat_dim
                            + (intent_lib.NUM_CLASSES if cfg.intent_hidden else 0))
        # env.episode.reference_command: the residual also commands the base's reference (clip
        # rate and yaw rate, 2 more action entries gated like the correction), so speed and heading
        # changes can come from a base pre-trained over those ranges instead of a new gait
        self.act_dim = 12 + (COMMAND_DIM if cfg.env.episode.reference_command else 0)
        self.agent = REDQ(cfg.redq, self.res_obs_dim, self.act_dim, axis_name=self.axis)
        self.num_actor_updates = l.critic_updates_per_iter // cfg.redq.critic_updates_per_actor_update
        self.sample_reuse = l.critic_updates_per_iter * cfg.redq.batch_size / l.insert_size
        self.collect_random = self._compile(lambda ts: self._iterate(ts, random=True, learn=False))
        self.iterate = self._compile(lambda ts: self._iterate(ts, random=False, learn=True))

    def specs(self, ts: ResidualState):
        """Per-env / per-transition / per-window arrays split over the devices, the rest replicated."""
        P = jax.sharding.PartitionSpec
        rep = lambda t: jax.tree_util.tree_map(lambda _: P(), t)
        split = lambda t: jax.tree_util.tree_map(lambda _: P("d"), t)
        return ResidualState(agent=rep(ts.agent), norm=rep(ts.norm), cls=rep(ts.cls), intent=rep(ts.intent),
                             env=split(ts.env), buffer=replay.Buffer(data=split(ts.buffer.data), ptr=P(), size=P()),
                             windows=Windows(x=P("d"), label=P("d"), weight=P("d"), intent=P("d"),
                                             intent_weight=P("d"), ptr=P()),
                             feat_ring=P("d"), label_ring=P("d"), age=P("d"), cls_carry=split(ts.cls_carry),
                             key=P(), env_steps=P(), updates=P())

    # ------------------------------------------------------------------------------ state
    def init(self, key) -> ResidualState:
        l, c = self.loop, self.cfg
        k_a, k_c, k_e, k_r, k_i = jax.random.split(key, 5)
        if self.cls_params0 is not None:
            cls = clf.train_state(self.cls_params0, clf.make_optimizer(c.classifier_lr))
        else:  # fresh LSTM; features normalised by the settled stance torques and ~5 N m
            mean = np.zeros(self.feat_dim, np.float32)
            mean[:12] = self.env.init_torque
            cls = clf.init(k_c, self.feat_dim, c.classifier_hidden, mean=mean, std=np.full(self.feat_dim, 5.0, np.float32),
                           lr=c.classifier_lr)
        E, T = l.num_envs, self.window
        intent = None
        lr = c.classifier_lr if c.intent_lr < 0 else c.intent_lr
        if self.intent_params0 is not None:  # a decoder fitted off-line, with its own normalisation
            intent = clf.train_state(self.intent_params0, clf.make_optimizer(lr))
        elif c.intent_hidden:  # normalised as the classifier normalises its features
            n = cls.params["norm"]
            intent = intent_lib.init(k_i, c.obs_window, self.feat_dim, c.intent_hidden, n["mean"], n["std"], lr=lr)
        C = c.window_capacity
        ts = ResidualState(
            agent=self.agent.init(k_a), norm=nz.init(self.res_obs_dim), cls=cls, intent=intent,
            env=self.batched.reset(k_e),
            buffer=replay.init(l.capacity, l.insert_size, self.res_obs_dim, self.act_dim),
            windows=Windows(x=jnp.zeros((C, T, self.feat_dim)), label=jnp.zeros(C), weight=jnp.zeros(C),
                            intent=jnp.zeros(C, jnp.int32), intent_weight=jnp.zeros(C), ptr=jnp.zeros((), jnp.int32)),
            feat_ring=jnp.zeros((E, T, self.feat_dim)), label_ring=jnp.zeros((E, T)), age=jnp.zeros(E, jnp.int32),
            cls_carry=clf.stream_init(cls.params, window=T, batch_shape=(E,)), key=k_r,
            env_steps=jnp.zeros((), jnp.int32), updates=jnp.zeros((), jnp.int32))
        return self.place(jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), ts))

    # -------------------------------------------------------------------------- iteration
    def _iterate(self, ts: ResidualState, random: bool, learn: bool):
        env, agent, l, c = self.env, self.agent, self.loop, self.cfg
        key, k_collect, k_update, k_cls = jax.random.split(ts.key, 4)
        cls_params = ts.cls.params
        intent_params = ts.intent.params if ts.intent is not None else None
        # (shapes below are this device's share: E = its envs, W = its windows)

        def env_step(carry, k):
            state, cls_carry, fring, lring, age = carry
            prob = state.info["env"].classifier
            K = c.obs_window
            win_now = fring[:, -K:] if K else None
            intent_now = intent_input(intent_params, win_now, state, c.intent_oracle)
            res_obs, a_base = residual_observation(self.base_actor, self.base_norm, state.obs, prob, win_now, intent_now)
            keys = self._env_keys(k)
            if random:
                delta = self._uniform_actions(keys, self.act_dim)
            else:
                delta = agent.explore_per_env(ts.agent.actor, nz.normalize(ts.norm, res_obs), keys)
            a = residual_action(a_base, delta, prob, intent_now, c.residual_scale, c.gate_by_classifier,
                                c.intent_command, c.command_scale)
            nxt = jax.vmap(env.step)(state, a)
            cls_carry, p_next = clf.env_stream_step(cls_params, cls_carry, env, nxt, self.features)
            nxt = clf.write_classifier(env, nxt, p_next)
            done = nxt.done > 0
            p_for_next = jnp.where(done, prob, p_next)  # an ended episode's next obs: its last p
            # the ring the next step reads (zeroed where an episode ended: the new one starts blank,
            # as in ResidualController.observe); an ended episode's next obs keeps its last window
            new_ring = push_window(fring, clf.step_features(env, nxt, self.features), nxt.done)
            next_win = jnp.where(done[:, None, None], fring[:, -K:], new_ring[:, -K:]) if K else None
            intent_next = intent_input(intent_params, next_win, nxt, c.intent_oracle)
            if intent_next is not None:  # an ended episode's next obs: its last intent input
                intent_next = jnp.where(done[:, None], intent_now, intent_next)
            next_res, _ = residual_observation(self.base_actor, self.base_norm, nxt.info["last_obs"], p_for_next, next_win,
                                               intent_next)
            failure = nxt.done * (1.0 - nxt.info["truncation"])
            # (0 without a cost: correction_cost divides by residual_scale, which may be 0)
            cost = (c.correction_weight * correction_cost(a, a_base, c.residual_scale) if c.correction_weight
                    else jnp.zeros(a.shape[:-1]))
            reward = nxt.reward - cost  # what the residual learns from (the env's episode_return omits the cost)
            tr = replay.Transition(obs=res_obs, action=delta, reward=reward, next_obs=next_res, discount=1.0 - failure)
            fring = new_ring  # (a zeroed ring is never a labelled window: age restarts at 0)
            lring = jnp.concatenate([lring[:, 1:], nxt.metrics["label"][:, None]], 1)
            age = jnp.where(done, 0, age + 1)
            lab = nxt.metrics["label"]
            m = {"reward": reward, "correction_cost": cost, "done": nxt.done, "fell": nxt.metrics["fell"],
                 "ep_return_sum": nxt.metrics["episode_return"], "ep_length_sum": nxt.metrics["episode_length"],
                 "forward_speed": nxt.metrics["forward_speed"], "unstable": nxt.metrics["unstable"],
                 "handle_force": nxt.metrics["handle_force"], "residual": correction_size(a, a_base),
                 # the reference's speed factor (x the clip's; the playback rate unless stride-scaled)
                 "ref_rate": nxt.info["env"].ref_rate * nxt.info["env"].ref_stride, "ref_yaw_rate": jnp.abs(nxt.info["env"].ref_yaw_rate),
                 "p_human_sum": p_next * lab, "p_other_sum": p_next * (1 - lab), "human_steps": lab}
            return (nxt, cls_carry, fring, lring, age), (tr, m)

        carry0 = (ts.env, ts.cls_carry, ts.feat_ring, ts.label_ring, ts.age)
        (env_state, cls_carry, fring, lring, age), (trs, ms) = jax.lax.scan(
            env_step, carry0, jax.random.split(k_collect, l.steps_per_iter))
        flat = self._env_major(trs)
        norm = nz.update(ts.norm, flat.obs, float(l.normalizer_freeze), self.axis)
        buffer = replay.insert(ts.buffer, flat)
        # labelled windows from the same rollouts (the last T steps of every env)
        last = lring[:, -c.label_steps:]
        human, none = jnp.all(last > 0.5, -1), jnp.all(last < 0.5, -1)
        weight = ((age >= self.window) & (human | none)).astype(jnp.float32)
        W, E = ts.windows.label.shape[0], self.local_envs
        put = lambda ring, new: jax.lax.dynamic_update_slice_in_dim(ring, new, ts.windows.ptr, 0)
        win = Windows(x=put(ts.windows.x, fring), label=put(ts.windows.label, human.astype(jnp.float32)),
                      weight=put(ts.windows.weight, weight), intent=put(ts.windows.intent, intent_lib.intent_class(env_state.info["env"].perturb.feedback)),
                      intent_weight=put(ts.windows.intent_weight, (age >= max(c.obs_window, 1)).astype(jnp.float32)),
                      ptr=(ts.windows.ptr + E) % W)
        s = lambda k: self._tot(jnp.sum(ms[k]))  # sums and means over all devices' envs
        mean = lambda x: self._avg(jnp.mean(x))
        n_steps = self._tot(ms["human_steps"].size)
        metrics = {"reward": mean(ms["reward"]), "episodes": s("done"), "falls": s("fell"),
                   "ep_return_sum": s("ep_return_sum"), "ep_length_sum": s("ep_length_sum"),
                   "forward_speed": mean(ms["forward_speed"]), "unstable": s("unstable"),
                   "handle_force": mean(ms["handle_force"]), "residual_size": mean(ms["residual"]),
                   "correction_cost": mean(ms["correction_cost"]),
                   "reference_rate": mean(ms["ref_rate"]), "reference_abs_yaw_rate": mean(ms["ref_yaw_rate"]),
                   "p_when_human": s("p_human_sum") / jnp.maximum(s("human_steps"), 1.0),
                   "p_when_not": s("p_other_sum") / jnp.maximum(n_steps - s("human_steps"), 1.0),
                   "window_usable": mean(weight)}
        agent_state, cls_state, intent_state, updates = ts.agent, ts.cls, ts.intent, ts.updates
        if learn:
            def sample(k):
                b = replay.sample(buffer, self._device_key(k), self.local_batch)  # this device's slice
                return b._replace(obs=nz.normalize(norm, b.obs), next_obs=nz.normalize(norm, b.next_obs))

            agent_state, um = agent.update(ts.agent, sample, k_update, self.num_actor_updates,
                                           l.actor_learns(ts.env_steps))
            metrics.update(um)
            updates = updates + l.critic_updates_per_iter
            cls_state, cm = classifier_updates(cls_state, win, k_cls, c.classifier_updates_per_iter, self.local_cls_batch,
                                               self.axis)
            metrics.update(cm)
            if intent_state is not None:
                intent_state, im = intent_updates(intent_state, win, jax.random.fold_in(k_cls, 1),
                                                  c.classifier_updates_per_iter, self.local_cls_batch, c.obs_window,
                                                  self.axis)
                metrics.update(im)
        ts = ResidualState(agent=agent_state, norm=norm, cls=cls_state, intent=intent_state, env=env_state,
                           buffer=buffer, windows=win, feat_ring=fring, label_ring=lring, age=age, cls_carry=cls_carry, key=key,
                           env_steps=ts.env_steps + l.insert_size, updates=updates)
        return ts, metrics

    # ------------------------------------------------------------------------- evaluation
    def controller(self, ts: ResidualState, env, use_residual: bool = True) -> ResidualController:
        # this process's copy of the (replicated) networks: the evaluation runs on one device
        cls_params, actor, norm, intent = distributed.local_copy(
            (ts.cls.params, ts.agent.actor, ts.norm, ts.intent.params if ts.intent is not None else None))
        tree = {"actor": actor, "norm": norm} | ({"intent": intent} if intent is not None else {})
        return trained_controller(self, env, tree, cls_params, use_residual)

    def evaluate(self, ts: ResidualState, key) -> dict:
        """Imitation evaluation of base + residual under the training perturbation."""
        l = self.loop
        env = GuideDogEnv(eval_env_config(self.env_cfg, l.eval_steps), num_envs=l.eval_episodes)
        run = follow_eval.make_follow_eval(env, self.controller(ts, env), l.eval_episodes, l.eval_steps)
        per = jax.device_get(run(key))
        out = summarize({"episode_return": per["episode_return"], "episode_length": per["episode_length"],
                         "fell": (np.asarray(per["episode_length"]) < l.eval_steps).astype(np.float32),
                         "forward_speed": np.zeros(l.eval_episodes)})
        out["walking_rate"] = float("nan")
        return out

    def evaluate_random(self, key) -> dict:
        """The frozen base policy alone (zero correction) under the training perturbation."""
        ts = self.init(jax.random.fold_in(key, 1))
        l = self.loop
        env = GuideDogEnv(eval_env_config(self.env_cfg, l.eval_steps), num_envs=l.eval_episodes)
        per = jax.device_get(follow_eval.make_follow_eval(env, self.controller(ts, env, use_residual=False),
                                                          l.eval_episodes, l.eval_steps)(key))
        return summarize({"episode_return": per["episode_return"], "episode_length": per["episode_length"]})

    # ------------------------------------------------------------------------ what is saved
    def checkpoint_extras(self, ts: ResidualState) -> dict:
        return {"residual_actor": ts.agent.actor, "classifier": ts.cls.params}

    def final_tree(self, ts: ResidualState) -> dict:
        """What residual.msgpack holds: the actor, its normaliser and (intent_hidden > 0) the intent
        decoder's parameters."""
        tree = {"actor": ts.agent.actor, "norm": ts.norm}
        if ts.intent is not None:
            tree["intent"] = ts.intent.params
        return tree

    def save_final(self, ts: ResidualState, run_dir: Path, meta: dict) -> None:
        ckpt.save_tree(run_dir / "residual.msgpack", self.final_tree(ts), meta)
        clf.save_classifier(run_dir / "classifier.msgpack", ts.cls.params,
                            {"window": self.window, "features": list(self.features), "label_steps": self.cfg.label_steps,
                             "source": "residual stage (trained jointly)"})


def classifier_updates(cls: clf.TrainState, win: Windows, key, n: int, batch: int, axis: str | None = None):
    """n Adam steps of the weighted cross-entropy on uniformly drawn windows (weight 0 = unusable).
    With `axis` (inside shard_map) each device draws `batch` windows from its share of the ring and
    the loss is the weighted mean over all devices' draws (weights and gradients summed)."""
    import optax

    def loss_fn(params, x, y, w, wsum):
        logits = clf.classifier_logits(params, x)
        l = optax.sigmoid_binary_cross_entropy(logits, y)
        acc = jnp.sum(w * ((logits > 0) == (y > 0.5))) / wsum
        return jnp.sum(w * l) / wsum, acc

    cls, loss, acc = supervised_updates(cls, win.x, win.label, win.weight, key, n, batch, loss_fn, axis)
    return cls, {"classifier_loss": jnp.mean(loss), "classifier_accuracy": jnp.mean(acc)}


def intent_updates(ts: clf.TrainState, win: Windows, key, n: int, batch: int, steps: int, axis: str | None = None):
    """n Adam steps of the intent decoder's cross-entropy on the newest `steps` control steps of
    uniformly drawn windows (the ones the residual reads), as classifier_updates."""
    ts, loss, (acc, fb_hit, fb_n) = supervised_updates(ts, win.x, win.intent, win.intent_weight, key, n, batch,
                                                       intent_lib.loss_fn, axis, last_steps=steps)
    return ts, {"intent_loss": jnp.mean(loss), "intent_accuracy": jnp.mean(acc),
                "intent_accuracy_feedback": jnp.sum(fb_hit) / jnp.maximum(jnp.sum(fb_n), 1.0)}


def supervised_updates(ts: clf.TrainState, x, y, w, key, n: int, batch: int, loss_fn, axis: str | None = None,
                       last_steps: int | None = None):
    """n Adam steps of loss_fn(params, x, y, w, wsum) -> (loss, aux) on `batch` rows of (x, y, w)
    drawn uniformly per step (x cut to its last `last_steps` steps); returns (ts, losses, aux), one
    entry per step. With `axis` (inside shard_map) each device draws from its share and wsum, loss,
    aux and gradients are summed over the devices (the loss: a weighted mean over all draws)."""
    import optax

    C = y.shape[0]
    tot = (lambda t: jax.tree_util.tree_map(lambda v: jax.lax.psum(v, axis), t)) if axis else (lambda t: t)

    def body(ts, k):
        if axis:
            k = jax.random.fold_in(k, jax.lax.axis_index(axis))
        idx = jax.random.randint(k, (batch,), 0, C)
        xb = x[idx] if last_steps is None else x[idx][:, -last_steps:]
        wb = w[idx]
        wsum = jnp.maximum(tot(jnp.sum(wb)), 1.0)
        (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(ts.params, xb, y[idx], wb, wsum)
        loss, aux, g = tot((loss, aux, g))  # this device's part of the global weighted mean
        upd, opt = ts.tx.update(g, ts.opt_state, ts.params)
        return ts.replace(step=ts.step + 1, params=optax.apply_updates(ts.params, upd), opt_state=opt), (loss, aux)

    ts, (loss, aux) = jax.lax.scan(body, ts, jax.random.split(key, n))
    return ts, loss, aux


def default_preset() -> str:
    return "gpu" if backend_is_accelerator() else "cpu"


def apply_cli(cfg, args):
    from .finetune import apply_cli as ft_apply

    return ft_apply(cfg, args)


def default_run_name(cfg) -> str:
    return f"residual-s{cfg.seed}"


def check_inputs(cfg) -> None:
    pretrained.load(cfg.init)
    meta = clf.load_classifier(cfg.classifier)[1] if cfg.classifier else {}
    if cfg.classifier:
        check_obs_window(cfg, int(meta.get("window") or cfg.classifier_window))
    load_intent_init(cfg, meta)


def load_intent_init(cfg, cls_meta: dict) -> dict | None:
    """The parameters of cfg.intent_init (None when unset), checked against the run: its window
    is obs_window, its hidden units intent_hidden, its features the classifier's (cls_meta: the
    loaded classifier's meta, {} for a fresh one)."""
    if not cfg.intent_init:
        return None
    params, meta = intent_lib.load_decoder(cfg.intent_init)
    features = list(cls_meta.get("features", ("torque",)))
    got = (int(meta["window"]), intent_lib.hidden_size(params), list(meta["features"]))
    want = (cfg.obs_window, cfg.intent_hidden, features)
    if got != want:
        raise GuidedogInputError(cfg.intent_init, f"a decoder of window {got[0]}, {got[1]} hidden units and features "
                                 f"{got[2]}; this run needs window {want[0]} (obs_window), {want[1]} (intent_hidden) "
                                 f"and the classifier's {want[2]}")
    return params


def check_obs_window(cfg, window: int) -> None:
    """obs_window reads the newest steps of the classifier's window ring, so it cannot be longer."""
    if cfg.obs_window > window:
        raise GuidedogInputError(cfg.classifier or "--set obs_window",
                                 f"obs_window {cfg.obs_window} is longer than the classifier's window of {window} steps")


def run(cfg: ResidualConfig, run_dir: Path) -> int:
    pre = pretrained.load(cfg.init)
    cls_init = clf.load_classifier(cfg.classifier) if cfg.classifier else None
    trainer = ResidualTrainer(cfg, pre, cls_init, load_intent_init(cfg, cls_init[1] if cls_init else {}))
    meta = {"stage": "residual", "config": config_lib.to_dict(cfg), "base": pre.source}
    rc = train(trainer, run_dir, cfg.seed, meta, init_state=trainer.init, desc="residual")
    if rc == 0 and cfg.follow_episodes > 0 and distributed.is_primary():  # process 0 of several writes it
        write_follow_report(cfg, run_dir, trainer)
    return rc


def run_config(run_dir: str | Path) -> ResidualConfig:
    """The config of a residual run directory, or of one of its snapshots (snapshots/<iteration>/,
    LoopConfig.snapshot_every), read from the run's config.json."""
    run_dir = Path(run_dir)
    for d in (run_dir, run_dir.parent.parent):
        if (d / "config.json").is_file():
            return config_lib.from_dict(ResidualConfig, json.loads((d / "config.json").read_text()))
    raise GuidedogInputError(run_dir / "config.json", "not found (neither a residual run directory nor one of its snapshots)")


def run_trainer(run_dir: str | Path, cfg: ResidualConfig | None = None) -> tuple[ResidualTrainer, dict]:
    """(ResidualTrainer, classifier params) of a finished residual run directory or snapshot: its
    config (cfg: run_config's, when the caller has it), its base policy (the config's init) and its
    classifier.msgpack, read once. The trainer gives the networks' shapes and the frozen base."""
    cfg = run_config(run_dir) if cfg is None else cfg
    cls_init = clf.load_classifier(Path(run_dir) / "classifier.msgpack")
    return ResidualTrainer(cfg, pretrained.load(cfg.init), cls_init), cls_init[0]


def load_trained(run_dir: str | Path, trainer: ResidualTrainer, cls_params=None) -> tuple[dict, dict, dict]:
    """(tree, classifier params, meta) of a finished residual run directory or snapshot: the
    residual.msgpack tree (actor, norm, intent) in the trainer's shapes and the jointly trained
    classifier.msgpack's parameters (cls_params: those, when the caller has already read them)."""
    run_dir = Path(run_dir)
    cfg = trainer.cfg
    k = jax.random.PRNGKey(0)
    template = {"actor": trainer.agent.init(k).actor, "norm": nz.init(trainer.res_obs_dim)}
    if cfg.intent_hidden:
        template["intent"] = intent_lib.init_params(k, cfg.obs_window, trainer.feat_dim, cfg.intent_hidden,
                                                    np.zeros(trainer.feat_dim), np.ones(trainer.feat_dim))
    tree, meta = ckpt.load_tree(run_dir / "residual.msgpack", template)
    if cls_params is None:
        cls_params = clf.load_classifier(run_dir / "classifier.msgpack")[0]
    return tree, cls_params, meta


def trained_controller(trainer: ResidualTrainer, env, tree: dict, cls_params,
                       use_residual: bool = True) -> ResidualController:
    """The evaluation controller of a trained residual (load_trained's tree, or a training state's
    networks, and classifier parameters, concrete or traced) on the trainer's frozen base;
    use_residual=False: the base alone, through the same controller."""
    cfg = trainer.cfg
    hook = ClassifierHook(cls_params, trainer.window, trainer.features)
    return ResidualController(env, trainer.base_actor, trainer.base_norm, trainer.agent.actor_net, tree["actor"],
                              tree["norm"], hook, cfg.residual_scale, cfg.gate_by_classifier, use_residual,
                              obs_window=cfg.obs_window, intent_params=tree.get("intent"),
                              intent_oracle=cfg.intent_oracle, intent_command_gain=cfg.intent_command,
                              command_scale=cfg.command_scale)


def load_run(run_dir: str | Path, trainer: ResidualTrainer | None = None, cfg: ResidualConfig | None = None):
    """(cfg, make_controller) of a finished residual run directory (or a snapshot of one):
    config.json, residual.msgpack and the jointly trained classifier.msgpack (whose window and
    features it was trained with); the base policy is read from the config's init.
    make_controller(env) -> ResidualController. trainer: the run's own ResidualTrainer when the
    caller still has it (saves rebuilding the env and the networks); only its shapes and the frozen
    base are used, the weights come from run_dir. cfg: run_config's, when the caller has it (as
    run_trainer), e.g. with another init for a run directory copied from the machine that trained
    it, whose config names the base by its path there."""
    cfg = run_config(run_dir) if cfg is None else cfg
    cls_params = None
    if trainer is None:
        trainer, cls_params = run_trainer(run_dir, cfg)
    tree, cls_params, _ = load_trained(run_dir, trainer, cls_params)
    return cfg, lambda env: trained_controller(trainer, env, tree, cls_params)


def write_follow_report(cfg: ResidualConfig, run_dir: Path, trainer: ResidualTrainer | None = None) -> dict:
    """The follow + push evaluation of base + residual next to the base policy alone (trainer: see
    load_run)."""
    from .. import policy as policy_lib

    _, residual_ctrl = load_run(run_dir, trainer, cfg)
    base = policy_lib.load(cfg.init)
    res = {"pretrained": follow_eval.evaluate_controller(cfg.env, lambda env: PolicyController(env, base),
                                                         cfg.follow_episodes, seed=cfg.seed),
           "residual": follow_eval.evaluate_controller(cfg.env, residual_ctrl, cfg.follow_episodes, seed=cfg.seed),
           "device": jax.devices()[0].device_kind}
    (run_dir / "follow_eval.json").write_text(json.dumps(follow_eval.finite(res), indent=2))
    return res
