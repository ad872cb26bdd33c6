"""The vectorised off-policy training loop shared by the REDQ stages (pretrain, finetune).

One jitted, buffer-donating function per iteration:
    scan over `steps_per_iter` env steps of `num_envs` envs (policy exploration, env.step with
    auto-reset, transitions with the true next observation and the failure/time-limit discount)
    -> normaliser update (until frozen) -> ring-buffer insert -> REDQ update scan
       (critic_updates_per_iter critic updates, one actor update per G).
Before `initial_random_steps` env steps the actions are uniform random and no update runs (a
second jitted function). Python runs only at iteration boundaries: logging, evaluation,
checkpoints, the progress bar and signal handling.

Sample reuse = critic updates x batch / new transitions per iteration (logged as `sample_reuse`).

Resume: the whole TrainState (agent, normaliser, env states, replay buffer, PRNG key, counters) is
checkpointed every `checkpoint_every` iterations with orbax; the same command on the same run
directory restores the latest complete checkpoint (a SIGKILL loses at most one interval), and
Ctrl-C / SIGTERM save a checkpoint and exit cleanly.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import time
from pathlib import Path
from typing import Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from .. import checkpoint as ckpt
from .. import config as config_lib
from .. import distributed
from .. import mirror as mirror_lib
from ..agents import normalizer as nz
from ..agents import replay
from ..agents.redq import REDQ, REDQConfig, REDQState
from ..env import BatchedEnv, EnvConfig, GuideDogEnv
from ..evaluation import eval_env_config, make_evaluator, summarize
from ..metrics import MetricsLogger, plot_curves
from ..progress import Progress


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    total_env_steps: int = 2_000_000
    num_envs: int = 32
    steps_per_iter: int = 16  # env steps per env per iteration
    critic_updates_per_iter: int = 20  # a multiple of redq.critic_updates_per_actor_update
    initial_random_steps: int = 20_000  # env steps of uniform random actions before learning (FT)
    # Env steps after the random ones during which only the critics learn (the actor, its target
    # and the temperature stay put). For a pre-trained actor with fresh critics (an --init policy
    # bundle): its first actor updates would otherwise follow random Q-functions.
    actor_warmup_env_steps: int = 0
    replay_capacity: int = 1_000_000  # transitions (rounded up to a multiple of the insert size)
    normalizer_freeze: int = 30_000  # observations after which the normaliser is frozen (FT)
    log_every: int = 10  # iterations
    eval_every: int = 100  # iterations; 0 = only at the end
    eval_episodes: int = 16
    eval_steps: int = 600
    checkpoint_every: int = 100  # iterations
    checkpoint_buffer: bool = True  # include the replay buffer in checkpoints (exact resume)
    # every this many iterations (0 = never) the stage's final files of that moment also go to
    # snapshots/<iteration>/ with the env steps in their meta (policy.msgpack + agent.msgpack, about
    # 10 MB at the default sizes; the residual's residual.msgpack + classifier.msgpack, 1.6 MB).
    # Why: the orbax checkpoints keep only the last 3, and a follow score can peak mid-run
    # (experiments/follow_checkpoints.py evaluates a residual run's snapshots)
    snapshot_every: int = 0
    max_wall_s: float = 0.0  # stop (then evaluate and save as usual) after this wall time; 0 = off
    # Data parallelism over this many local devices (0 = all JAX sees): envs, replay buffer and
    # minibatches are split over a 1-D device mesh, gradients averaged (shard_map + pmean).
    devices: int = 0

    def validate(self):
        if min(self.total_env_steps, self.num_envs, self.steps_per_iter, self.log_every,
               self.eval_episodes, self.eval_steps, self.checkpoint_every) < 1:
            return "train.* sizes must be >= 1"
        if self.devices < 0:
            return "train.devices must be >= 0 (0 = all local devices)"
        if self.snapshot_every < 0:
            return "train.snapshot_every must be >= 0 (0 = no snapshots)"
        if self.critic_updates_per_iter < 0 or self.initial_random_steps < 0 or self.actor_warmup_env_steps < 0:
            return "train.critic_updates_per_iter, initial_random_steps and actor_warmup_env_steps must be >= 0"
        return None

    def actor_learns(self, env_steps):
        """REDQ.update's update_actor at this env step count: True (static) without a warm-up."""
        if not self.actor_warmup_env_steps:
            return True
        return env_steps >= self.initial_random_steps + self.actor_warmup_env_steps

    @property
    def insert_size(self) -> int:
        return self.num_envs * self.steps_per_iter

    @property
    def capacity(self) -> int:
        n = self.insert_size
        return max(n, -(-self.replay_capacity // n) * n)


@flax.struct.dataclass
class TrainState:
    agent: REDQState
    norm: nz.NormState
    env: object  # batched brax State
    buffer: replay.Buffer
    key: jax.Array
    env_steps: jax.Array  # () int32 total env steps
    updates: jax.Array  # () int32 total critic updates
    cls_carry: object = None  # streaming classifier state (finetune with a classifier), else None


class MeshParallel:
    """Data parallelism shared by the REDQ trainers: a 1-D device mesh ("d") over `train.devices`
    local devices of every process; per-env and per-transition state split along its leading axis
    (the trainer's `specs`), the iteration run under shard_map; with one device, plain jit."""

    def _init_mesh(self, devices: int, num_envs: int, divisible: dict[str, int]) -> None:
        # per process; with several processes (jax.distributed) the mesh spans all of them
        self.n_local = resolve_devices(devices)
        self.n_dev = n = self.n_local * jax.process_count()
        sizes = {"train.num_envs": num_envs, **divisible}
        if any(v % n for v in sizes.values()):
            raise ValueError(" and ".join(f"{k} ({v})" for k, v in sizes.items())
                             + f" must be multiples of the {n} devices (train.devices)")
        self.local_envs = num_envs // n
        self.axis = "d" if n > 1 else None
        self.mesh = jax.sharding.Mesh(np.array(distributed.mesh_devices(self.n_local)), ("d",)) if n > 1 else None

    def specs(self, ts):
        raise NotImplementedError

    def place(self, ts):
        """Put a (host or single-device) state on the mesh with its shardings. With several
        processes every one passes the same values (same seed, or the same checkpoint) and keeps
        the shards of its own devices."""
        if self.mesh is None:
            return ts
        if jax.process_count() > 1:  # host copies: a global device_put takes them, not local-device arrays
            ts = jax.tree_util.tree_map(np.asarray, ts)
        shard = jax.tree_util.tree_map(lambda spec: jax.sharding.NamedSharding(self.mesh, spec), self.specs(ts),
                                       is_leaf=lambda x: isinstance(x, jax.sharding.PartitionSpec))
        return jax.device_put(ts, shard)

    def _compile(self, fn):
        if self.mesh is None:
            return jax.jit(fn, donate_argnums=0)
        cache = {}

        def run(ts):
            if "f" not in cache:
                P = jax.sharding.PartitionSpec
                specs = self.specs(ts)
                named = jax.tree_util.tree_map(lambda s: jax.sharding.NamedSharding(self.mesh, s), (specs, P()),
                                               is_leaf=lambda x: isinstance(x, P))
                # out_shardings: the next call's inputs carry exactly these (zero-size arrays too,
                # which XLA would otherwise hand back replicated), so the compiled program is reused
                f = jax.jit(jax.shard_map(fn, mesh=self.mesh, in_specs=(specs,), out_specs=(specs, P()), check_vma=False),
                            donate_argnums=0, out_shardings=named)
                if jax.process_count() > 1:  # compile here (jit reuses it), then start together (distributed.py)
                    f.lower(ts).compile()
                    distributed.barrier("compiled")
                cache["f"] = f
            return cache["f"](ts)

        return run

    def _env_ids(self):
        """Global indices of this device's envs (all envs on one device)."""
        base = jax.lax.axis_index(self.axis) * self.local_envs if self.axis else 0
        return base + jnp.arange(self.local_envs)

    def _env_keys(self, k):
        """One key per env of this device, folded from its global index: the same draws whether
        the envs sit on one device or are split over several."""
        return jax.vmap(lambda i: jax.random.fold_in(k, i))(self._env_ids())

    @staticmethod
    def _uniform_actions(keys, dim: int):
        """Uniform random actions in [-1, 1]^dim, one per key (the warm-up's exploration)."""
        return jax.vmap(lambda kk: jax.random.uniform(kk, (dim,), minval=-1.0, maxval=1.0))(keys)

    @staticmethod
    def _env_major(trs):
        """(steps, envs, ...) scan outputs -> (envs x steps, ...) rows, each env's steps together:
        the same rows land in the same places of the replay buffer whether the envs sit on one
        device or are split over several."""
        return jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1).reshape((-1,) + x.shape[2:]), trs)

    def _tot(self, x):
        """Sum over the devices (identity on one)."""
        return jax.lax.psum(x, self.axis) if self.axis else x

    def _avg(self, x):
        return jax.lax.pmean(x, self.axis) if self.axis else x

    def _device_key(self, k):
        """A different key per device (each draws its own slice of a minibatch)."""
        return jax.random.fold_in(k, jax.lax.axis_index(self.axis)) if self.axis else k


def mirror_maps(env_cfg: EnvConfig, norm: nz.NormState):
    """(obs_fn, act_fn) for redq.mirror_weight: obs_fn maps a normalised minibatch of this env's
    observations to the normalised mirror images (denormalise, mirror, normalise under the same
    normaliser: its statistics need not be symmetric), act_fn mirrors 12-joint actions."""
    perm, sign = mirror_lib.obs_layout(env_cfg.obs.classifier_input, env_cfg.obs.command_input)
    sign = jnp.asarray(sign)
    return (lambda x: nz.normalize(norm, nz.denormalize(norm, x)[..., perm] * sign), mirror_lib.mirror_action)


class OffPolicyTrainer(MeshParallel):
    """Builds the jitted iteration functions for one (env config, REDQ config, loop config)."""

    def __init__(self, env_cfg: EnvConfig, redq_cfg: REDQConfig, loop: LoopConfig, classifier=None):
        """classifier: optional (params, meta) of a trained perturbation classifier (frozen): its
        streaming output P(human force) is written into each observation's classifier slot
        (env_cfg.obs.classifier_input must be on)."""
        if classifier is not None and not env_cfg.obs.classifier_input:
            raise ValueError("a classifier needs env.obs.classifier_input = true")
        self.classifier = classifier
        G = redq_cfg.critic_updates_per_actor_update
        if loop.critic_updates_per_iter % G:
            raise ValueError(f"train.critic_updates_per_iter ({loop.critic_updates_per_iter}) must be a "
                             f"multiple of redq.critic_updates_per_actor_update ({G})")
        self.env_cfg, self.redq_cfg, self.loop = env_cfg, redq_cfg, loop
        self._init_mesh(loop.devices, loop.num_envs, {"redq.batch_size": redq_cfg.batch_size})
        self.local_batch = redq_cfg.batch_size // self.n_dev
        self.env = GuideDogEnv(env_cfg, num_envs=loop.num_envs)
        self.batched = BatchedEnv(self.env, loop.num_envs)
        self.obs_dim, self.act_dim = self.env.observation_size, self.env.action_size
        self.agent = REDQ(redq_cfg, self.obs_dim, self.act_dim, axis_name=self.axis)
        self.num_actor_updates = loop.critic_updates_per_iter // G
        self.sample_reuse = loop.critic_updates_per_iter * redq_cfg.batch_size / loop.insert_size
        self.collect_random = self._compile(lambda ts: self._iterate(ts, random=True, learn=False))
        self.iterate = self._compile(lambda ts: self._iterate(ts, random=False, learn=True))
        self._evaluator = None

    # --------------------------------------------------------------------- data parallelism
    def specs(self, ts: TrainState):
        """PartitionSpecs of a TrainState: per-env and per-transition arrays split over the
        devices along their leading axis, everything else (networks, counters, key) replicated."""
        P = jax.sharding.PartitionSpec
        rep = lambda t: jax.tree_util.tree_map(lambda _: P(), t)
        split = lambda t: jax.tree_util.tree_map(lambda _: P("d"), t)
        return TrainState(agent=rep(ts.agent), norm=rep(ts.norm), env=split(ts.env),
                          buffer=replay.Buffer(data=split(ts.buffer.data), ptr=P(), size=P()),
                          key=P(), env_steps=P(), updates=P(), cls_carry=split(ts.cls_carry))

    # ------------------------------------------------------------------------------ state
    def init(self, key, agent_state: REDQState | None = None, norm: nz.NormState | None = None) -> TrainState:
        k_agent, k_env, k_run = jax.random.split(key, 3)
        l = self.loop
        ts = TrainState(
            agent=agent_state if agent_state is not None else self.agent.init(k_agent),
            norm=norm if norm is not None else nz.init(self.obs_dim),
            env=self.batched.reset(k_env),
            buffer=replay.init(l.capacity, l.insert_size, self.obs_dim, self.act_dim),
            key=k_run,
            env_steps=jnp.zeros((), jnp.int32),
            updates=jnp.zeros((), jnp.int32),
            cls_carry=self._cls_init(),
        )
        # every leaf its own buffer: the iteration donates them, and a buffer shared by two leaves
        # (targets initialised to the online networks, obs == last_obs at reset) cannot be donated twice
        return self.place(jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), ts))

    def _cls_init(self):
        if self.classifier is None:
            return None
        from ..agents import classifier as clf

        params, meta = self.classifier
        return clf.stream_init(params, window=meta.get("window"), batch_shape=(self.loop.num_envs,))

    def _cls_step(self, carry, state):
        """Stream the classifier on the step just taken and write P(human) into the observations."""
        from ..agents import classifier as clf

        params, meta = self.classifier
        carry, prob = clf.env_stream_step(params, carry, self.env, state, tuple(meta.get("features", ("torque",))))
        return carry, clf.write_classifier(self.env, state, prob)

    # -------------------------------------------------------------------------- iteration
    def _iterate(self, ts: TrainState, random: bool, learn: bool):
        env, agent, l = self.env, self.agent, self.loop
        key, k_collect, k_update = jax.random.split(ts.key, 3)

        def env_step(carry, k):
            state, cls_carry = carry
            keys = self._env_keys(k)
            if random:
                a = self._uniform_actions(keys, self.act_dim)
            else:
                a = agent.explore_per_env(ts.agent.actor, nz.normalize(ts.norm, state.obs), keys)
            nxt = jax.vmap(env.step)(state, a)
            next_obs = nxt.info["last_obs"]
            if self.classifier is not None:
                cls_carry, nxt = self._cls_step(cls_carry, nxt)
                # the true next observation carries the new classifier output too (an ended
                # episode's keeps the previous step's)
                next_obs = jnp.where(nxt.done[:, None] > 0, next_obs, nxt.obs)
            failure = nxt.done * (1.0 - nxt.info["truncation"])
            tr = replay.Transition(obs=state.obs, action=a, reward=nxt.reward,
                                   next_obs=next_obs, discount=1.0 - failure)
            m = {"reward": nxt.reward, "done": nxt.done, "fell": nxt.metrics["fell"],
                 "ep_return_sum": nxt.metrics["episode_return"], "ep_length_sum": nxt.metrics["episode_length"],
                 "forward_speed": nxt.metrics["forward_speed"], "unstable": nxt.metrics["unstable"]}
            return (nxt, cls_carry), (tr, m)

        (env_state, cls_carry), (trs, ms) = jax.lax.scan(env_step, (ts.env, ts.cls_carry),
                                                         jax.random.split(k_collect, l.steps_per_iter))
        flat = self._env_major(trs)
        norm = nz.update(ts.norm, flat.obs, float(l.normalizer_freeze), self.axis)
        buffer = replay.insert(ts.buffer, flat)
        tot, avg = self._tot, self._avg
        metrics = {
            "reward": avg(jnp.mean(ms["reward"])), "episodes": tot(jnp.sum(ms["done"])), "falls": tot(jnp.sum(ms["fell"])),
            "ep_return_sum": tot(jnp.sum(ms["ep_return_sum"])), "ep_length_sum": tot(jnp.sum(ms["ep_length_sum"])),
            "forward_speed": avg(jnp.mean(ms["forward_speed"])), "unstable": tot(jnp.sum(ms["unstable"])),
        }
        agent_state, updates = ts.agent, ts.updates
        if learn and self.num_actor_updates > 0:
            def sample(k):
                # each device draws its slice of the minibatch from its shard
                b = replay.sample(buffer, self._device_key(k), self.local_batch)
                return b._replace(obs=nz.normalize(norm, b.obs), next_obs=nz.normalize(norm, b.next_obs))

            mirror = mirror_maps(self.env_cfg, norm) if self.redq_cfg.mirror_weight > 0 else None
            agent_state, um = agent.update(ts.agent, sample, k_update, self.num_actor_updates,
                                           l.actor_learns(ts.env_steps), mirror=mirror)
            metrics.update(um)
            updates = updates + self.loop.critic_updates_per_iter
        ts = TrainState(agent=agent_state, norm=norm, env=env_state, buffer=buffer, key=key,
                        env_steps=ts.env_steps + l.insert_size, updates=updates, cls_carry=cls_carry)
        return ts, metrics

    # ------------------------------------------------------------------------- evaluation
    def evaluator(self, perturb_mode: str | None = None):
        if self._evaluator is None:
            l = self.loop
            env = GuideDogEnv(eval_env_config(self.env_cfg, l.eval_steps, perturb_mode), num_envs=l.eval_episodes)
            agent = self.agent

            def policy(params, obs, key):
                actor, norm = params
                return agent.act(actor, nz.normalize(norm, obs))
            # (with a classifier, evaluation observations keep the classifier slot at its reset
            # value 0: the progress evaluation measures imitation, the follow evaluation the rest)

            self._eval_env = env
            self._evaluator = make_evaluator(env, l.eval_episodes, l.eval_steps, policy)
        return self._evaluator

    def evaluate(self, ts: TrainState, key) -> dict:
        params = jax.device_get((ts.agent.actor, ts.norm))  # host copies: the evaluator is single-device
        per = jax.device_get(self.evaluator()(params, key))
        return summarize(per, clip_speed=self._clip_speed(), max_step_reward=self.env_cfg.reward.max_step_reward,
                         steps=self.loop.eval_steps)

    def evaluate_random(self, key) -> dict:
        """The same evaluation with uniform random actions: the baseline a run must beat."""
        l = self.loop
        self.evaluator()
        rnd = make_evaluator(self._eval_env, l.eval_episodes, l.eval_steps,
                             lambda _, obs, k: jax.random.uniform(k, (obs.shape[0], self.act_dim), minval=-1.0, maxval=1.0))
        per = jax.device_get(rnd(None, key))
        return summarize(per, clip_speed=self._clip_speed(), max_step_reward=self.env_cfg.reward.max_step_reward,
                         steps=l.eval_steps)

    # ------------------------------------------------------------------------ what is saved
    def checkpoint_extras(self, ts: TrainState) -> dict:
        """Named arrays beside the leaves in every checkpoint (what checkpoint.load_policy reads)."""
        return {"actor": ts.agent.actor,
                "normalizer": {"mean": ts.norm.mean, "var": ts.norm.var, "count": ts.norm.count}}

    def save_final(self, ts: TrainState, run_dir: Path, meta: dict) -> None:
        ckpt.save_policy(run_dir / "policy.msgpack", ts.agent.actor,
                         {"mean": ts.norm.mean, "var": ts.norm.var, "count": ts.norm.count}, meta)
        ckpt.save_tree(run_dir / "agent.msgpack", {"agent": ts.agent, "norm": ts.norm}, meta)

    def _clip_speed(self) -> float:
        from ..motion import forward_speed

        return float(forward_speed(self.env.clip))


# ------------------------------------------------------------------------ run with checkpoints
def _leaves(ts: TrainState, with_buffer: bool):
    if not with_buffer:
        ts = ts.replace(buffer=None)
    # orbax cannot store zero-size arrays (MJX keeps some, e.g. empty constraint blocks): they are
    # taken from the template on restore
    return {str(i): x for i, x in enumerate(jax.tree_util.tree_leaves(ts)) if np.size(x) > 0}


def save_checkpoint(mgr, trainer: OffPolicyTrainer, ts: TrainState, iteration: int, wall: float):
    with_buf = trainer.loop.checkpoint_buffer
    # host copies on every process (multi-host shards all-gathered); orbax writes them once
    state = distributed.to_host({"leaves": _leaves(ts, with_buf), **trainer.checkpoint_extras(ts)})
    meta = {"iteration": iteration, "env_steps": int(ts.env_steps), "updates": int(ts.updates),
            "wall_time_s": wall, "with_buffer": with_buf}
    ckpt.save(mgr, iteration, state, meta)


def save_snapshot(trainer: OffPolicyTrainer, ts: TrainState, run_dir: Path, iteration: int, stage_meta: dict) -> Path:
    """The stage's final files as of this iteration in run_dir/snapshots/<iteration>/ (LoopConfig.
    snapshot_every), written under a temporary name and renamed, so a snapshot directory is always
    whole; a resumed run that reaches the same iteration again replaces it."""
    import shutil

    root = run_dir / "snapshots"
    final, tmp = root / f"{iteration:08d}", root / f".{iteration:08d}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    trainer.save_final(ts, tmp, {**stage_meta, "env_steps": int(ts.env_steps), "updates": int(ts.updates),
                                 "iteration": iteration})
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    return final


def restore_checkpoint(mgr, template: TrainState) -> tuple[TrainState, dict]:
    state, meta = ckpt.restore(mgr)
    with_buf = meta.get("with_buffer", True)
    tmpl = template if with_buf else template.replace(buffer=None)
    leaves, treedef = jax.tree_util.tree_flatten(tmpl)
    saved = state["leaves"]
    needed = [i for i, l in enumerate(leaves) if np.size(l) > 0]
    if sorted(int(k) for k in saved) != needed:
        raise ValueError(f"checkpoint has {len(saved)} arrays, this config needs {len(needed)}")
    restored = [jnp.asarray(saved[str(i)], dtype=l.dtype).reshape(l.shape) if np.size(l) > 0 else l
                for i, l in enumerate(leaves)]
    ts = jax.tree_util.tree_unflatten(treedef, restored)
    if not with_buf:
        ts = ts.replace(buffer=template.buffer)  # empty buffer: refilled by the running policy
    return ts, meta


def resolve_devices(n: int) -> int:
    """train.devices -> the number of local devices to use (0 = all)."""
    have = jax.local_device_count()
    if n == 0:
        return have
    if n > have:
        raise ValueError(f"train.devices = {n}, but JAX sees {have} local device(s)")
    return n


CURVE_KEYS = ("eval_return", "eval_length", "train_episode_return", "train_episode_length", "reward",
              "critic_loss", "q_mean", "alpha", "mirror_dist", "classifier_accuracy", "intent_accuracy_feedback")  # (absent keys: no panel)


def train(trainer: OffPolicyTrainer, run_dir: Path, seed: int, stage_meta: dict,
          init_state: Callable[[jax.Array], TrainState] | None = None, desc: str = "train") -> int:
    """Run (or resume) training in run_dir. Returns 0, or 130 after an interrupt (saved)."""
    run_dir = Path(run_dir)
    l = trainer.loop
    key = jax.random.PRNGKey(seed)
    k_init, k_eval = jax.random.split(key)
    ts = init_state(k_init) if init_state else trainer.init(k_init)
    mgr = ckpt.manager(run_dir)
    iteration, wall0 = 0, 0.0
    if mgr.latest_step() is not None:
        ts, meta = restore_checkpoint(mgr, ts)
        if hasattr(trainer, "place"):
            ts = trainer.place(ts)
        iteration, wall0 = meta["iteration"], meta.get("wall_time_s", 0.0)
        print(f"resuming {run_dir} from iteration {iteration} ({meta['env_steps']} env steps)", flush=True)
    primary = distributed.is_primary()  # with several processes only process 0 writes files / shows progress
    log = MetricsLogger(run_dir, resume_step=iteration if iteration else None) if primary else _NoLog()
    stop = {"flag": False}

    def on_signal(signum, frame):
        stop["flag"] = True
        print(f"\nsignal {signum}: saving a checkpoint and stopping after this iteration", flush=True)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    bar = Progress(l.total_env_steps, unit="env steps", desc=desc, initial=int(ts.env_steps),
                   stream=None if primary else open(os.devnull, "w"))
    t_start = time.time() - wall0
    acc: dict[str, float] = {}
    n_acc = 0
    last_eval = None
    try:
        if iteration == 0 and int(ts.env_steps) == 0:
            rnd = trainer.evaluate_random(jax.random.fold_in(k_eval, 10**6))
            if primary:
                (run_dir / "random_policy_eval.json").write_text(json.dumps(rnd, indent=2))
        def should_stop() -> bool:  # every process must stop after the same iteration
            local = stop["flag"] or bool(l.max_wall_s and time.time() - t_start >= l.max_wall_s)
            return distributed.any_process(local)

        while int(ts.env_steps) < l.total_env_steps and not should_stop():
            learning = int(ts.env_steps) >= l.initial_random_steps
            ts, m = (trainer.iterate if learning else trainer.collect_random)(ts)
            iteration += 1
            m = jax.device_get(m)
            for k, v in m.items():
                acc[k] = acc.get(k, 0.0) + float(v)
            n_acc += 1
            eps = acc.get("episodes", 0.0)
            if iteration % l.log_every == 0:
                row = {k: v / n_acc for k, v in acc.items() if k not in ("episodes", "falls", "ep_return_sum",
                                                                          "ep_length_sum", "unstable")}
                row.update(env_steps=int(ts.env_steps), updates=int(ts.updates), iteration=iteration,
                           wall_time_s=time.time() - t_start, sample_reuse=trainer.sample_reuse if learning else 0.0,
                           episodes=eps, fall_rate=acc["falls"] / max(eps, 1), unstable=acc["unstable"],
                           env_steps_per_s=bar.rate())
                if eps > 0:
                    row["train_episode_return"] = acc["ep_return_sum"] / eps
                    row["train_episode_length"] = acc["ep_length_sum"] / eps
                do_eval = l.eval_every and iteration % l.eval_every == 0
                if do_eval:
                    last_eval = trainer.evaluate(ts, jax.random.fold_in(k_eval, iteration))
                    row.update(_eval_row(last_eval))
                log.write(iteration, row)
                bar.update(0, ret=row.get("train_episode_return", float("nan")),
                           eval=last_eval["episode_return"]["mean"] if last_eval else float("nan"))
                acc, n_acc = {}, 0
            bar.update(l.insert_size)
            if iteration % l.checkpoint_every == 0:
                save_checkpoint(mgr, trainer, ts, iteration, time.time() - t_start)
            if l.snapshot_every and iteration % l.snapshot_every == 0 and primary:
                save_snapshot(trainer, ts, run_dir, iteration, stage_meta)
        interrupted = distributed.any_process(stop["flag"])
        save_checkpoint(mgr, trainer, ts, iteration, time.time() - t_start)
        bar.close()
        if not interrupted:
            final = trainer.evaluate(ts, jax.random.fold_in(k_eval, 10**7))
        if not interrupted and primary:
            log.write(iteration, {"env_steps": int(ts.env_steps), "updates": int(ts.updates),
                                  "wall_time_s": time.time() - t_start, **_eval_row(final)})
            (run_dir / "final_eval.json").write_text(json.dumps(
                {**final, "env_steps": int(ts.env_steps), "updates": int(ts.updates),
                 "wall_time_s": time.time() - t_start, "device": jax.devices()[0].device_kind}, indent=2))
            meta = {**stage_meta, "env_steps": int(ts.env_steps), "updates": int(ts.updates)}
            trainer.save_final(ts, run_dir, meta)
        log.close()
        distributed.barrier("train_end")  # the others leave once the final files are written
        if not primary:
            return 130 if interrupted else 0
        plot_curves(run_dir / "metrics.jsonl", run_dir / "learning_curve.png", CURVE_KEYS,
                    title=f"{desc}: {run_dir.name}")
        print(f"{'interrupted; saved' if interrupted else 'done'}: {run_dir} ({int(ts.env_steps)} env steps, "
              f"{int(ts.updates)} critic updates, {time.time() - t_start:.0f} s)", flush=True)
        return 130 if interrupted else 0
    finally:
        for s, h in old.items():
            signal.signal(s, h)


class _NoLog:
    """The metrics logger of a non-primary process."""

    def write(self, step, values):
        pass

    def close(self):
        pass


def _eval_row(ev: dict) -> dict:
    row = {"eval_return": ev["episode_return"]["mean"], "eval_length": ev["episode_length"]["mean"],
           "eval_fall_rate": ev["fell"]["mean"], "eval_forward_speed": ev["forward_speed"]["mean"],
           "eval_walking_rate": ev.get("walking_rate", float("nan"))}
    return row


def policy_meta(stage: str, env_cfg: EnvConfig, redq_cfg: REDQConfig, obs_dim: int, act_dim: int) -> dict:
    """The meta every exported policy carries (read by export/deploy)."""
    return {"stage": stage, "obs_dim": obs_dim, "action_dim": act_dim,
            "actor_hidden": list(redq_cfg.actor_hidden), "env": config_lib.to_dict(env_cfg)}
