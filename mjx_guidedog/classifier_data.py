"""Labelled joint-torque windows for the perturbation classifier (PAPER III-B), built from
vmapped env rollouts, saved to and validated from disk.

Conditions (one env per `PerturbConfig.mode`; all envs of a rollout in the same mode):
    both      human gait force at the handle AND random pushes, each switching on and off on its
              own: one rollout holds force-free, push-only, gait-only and gait+push stretches
    gait      human gait force only (force-free stretches between)
    feedback  a person's intentional feedback forces at the handle (force-free stretches between)
    feedback+random  feedback forces AND random pushes, each on its own schedule
Every condition yields windows of both labels and the builder takes equal numbers of each from
every condition, so the rollout a window came from (its randomised robot, its episode) says
nothing about the label: with one label per rollout (a "none" rollout, a "random" rollout, ...)
an LSTM learns to recognise the episodes and fails on fresh seeds (we saw 70% test accuracy).
The robot is driven by the hook `act_fn(batched_state) -> (num_envs, 12) actions`: a pre-trained
policy when one is given, else the scripted reference-tracking controller `scripted_controller`
(the clip's next reference joint angles as targets, blended toward the default pose by `blend` so
open-loop walking lasts longer; episodes still end by falls, and at `episode_steps`, and
auto-reset).

Per control step s of env e the rollout records the features x_s (torque [, joint_vel, imu]) of
the state after the step, `done`, and which forces acted DURING the step (read from the
perturbation state before it: a gait / feedback / push interval active), the external force norm
(handle force + push force, N) and how long the active force had been on (steps).

Window rule (windows of `window` steps ending at step t, candidate ends every `stride` steps):
  * no `done` inside the window (the state after a done step is the next episode's reset, so such
    a window would span an episode reset);
  * label 1 if a human force (gait or feedback) acted during EVERY one of the last `label_steps`
    steps; label 0 if none acted during ANY of them; windows with a human force starting or
    ending inside the last `label_steps` steps are ambiguous and dropped;
  * kind (for balance and per-kind metrics): human windows are gait / feedback / gait+push /
    feedback+push (a push acted during any of the last label_steps steps);
    label-0 windows are push (a push acted during every one of the last label_steps steps) or
    none (no force during any of them); label-0 windows with a push starting/ending there are
    dropped.
Balance: half the windows have label 1, half label 0, split equally over the balance groups
(condition, kind) of `_GROUPS` ("both": none, push | gait, gait+push; "gait": none | gait;
"feedback": none | feedback; "feedback+random": none, push | feedback, feedback+push), drawn without replacement with a seeded numpy RNG; a group short of
its share leaves the rest to the other group of its label and condition. Each condition is rolled
out in `chunk_steps` chunks until every group has its share of candidates and every label of the
condition `oversample` x its share (or `max_chunks` is reached).
Held-out: the test set is collected with gait_split "heldout" (people never seen in training) and a
fresh PRNG stream (fold_in(PRNGKey(seed), 1) vs 0 for train). The optional "seen" set (seen_windows
> 0) is the training people with another fresh stream (fold 2): new rollouts of known people.

Magnitude and duration overlap: pushes are drawn from PerturbConfig.push_force_n (default 5-40 N)
and, for collection, on for U(push_on_s) = 0.1-6 s: the env's own push durations (0.1-1.5 s) plus
the gait intervals' (2-6 s), so neither force size nor "how long has it been on" gives the answer.
`force_overlap` measures it on a dataset (the fraction of push windows whose peak force lies in
the human windows' 5-95% band) and the builder stores it in the header; the stage refuses a test
set below `min_overlap`.

File format (`.npz`, version 1; `save_dataset` / `load_dataset`):
    windows  (N, T, F) float32   raw features, oldest step first (torque in N m first)
    labels   (N,)      int8      1 = human gait or feedback force, 0 = no force or random push
    kind     (N,)      int8      index into KINDS
    force    (N,)      float32   peak external force norm over the last label_steps steps (N)
    elapsed  (N,)      int32     steps the window's force had been on at its end (-1 for none)
    person   (N,)      int16     gait person index into header["people"] (-1 when no gait)
    condition (N,)     int8      index into header["conditions"]
    to_fall  (N,)      int32     steps from the window's end to the fall that ends its episode
                                 (-1: the episode ends by the time limit or after the recording)
    header   ()        str       JSON: format, version, split, features, feature_dim, window,
                                 label_steps, ctrl_dt, seed, rng_fold, gait_split, people,
                                 controller, conditions, counts, force_overlap, collection
                                 (per condition: env steps, episodes ended, candidates),
                                 data_config, env_config, env_steps, wall_s
"""

from __future__ import annotations

import dataclasses
import json
import time
import zipfile
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import robot
from .agents.classifier import FEATURE_DIMS, features_width, step_features
from .config import to_dict
from .errors import GuidedogInputError

SPLITS = ("train", "test", "seen")  # index = the split's PRNG fold
FORMAT = "mjx_guidedog.classifier_dataset"
VERSION = 1
KINDS = ("none", "push", "gait", "feedback", "gait+push", "feedback+push")
NONE, PUSH, GAIT, FEEDBACK, GAIT_PUSH, FEEDBACK_PUSH = range(len(KINDS))
HUMAN_KINDS = (GAIT, FEEDBACK, GAIT_PUSH, FEEDBACK_PUSH)  # label 1
CONDITIONS = ("both", "gait", "feedback", "feedback+random")
ARRAYS = {"windows": 3, "labels": 1, "kind": 1, "force": 1, "elapsed": 1, "person": 1, "condition": 1,
          "to_fall": 1}  # name: ndim
# Balance groups of each condition: (label, kind). Every condition yields both labels in equal
# numbers, so which rollout (which episode, which randomised robot) a window came from says
# nothing about its label.
_GROUPS = {"both": ((0, NONE), (0, PUSH), (1, GAIT), (1, GAIT_PUSH)),
           "gait": ((0, NONE), (1, GAIT)),
           "feedback": ((0, NONE), (1, FEEDBACK)),
           "feedback+random": ((0, NONE), (0, PUSH), (1, FEEDBACK), (1, FEEDBACK_PUSH))}


@dataclasses.dataclass(frozen=True)
class DataConfig:
    window: int = 48  # control steps stored per window (models use the last L <= window steps)
    label_steps: int = 8  # the label is the perturbation state over the window's last steps
    features: tuple[str, ...] = ("torque",)  # groups of FEATURE_DIMS, in order
    conditions: tuple[str, ...] = ("both", "feedback")
    num_envs: int = 128
    chunk_steps: int = 200  # control steps per compiled rollout call
    max_chunks: int = 20  # per condition; collection stops once every (condition, label) has
    oversample: float = 1.5  # `oversample` x its share of candidates and every group its share
    stride: int = 4  # control steps between candidate window ends
    train_windows: int = 36000
    test_windows: int = 8000
    seed: int = 0  # train: fold_in(PRNGKey(seed), 0); test: fold_in(PRNGKey(seed), 1)
    # Scripted controller: targets = default + blend x (reference - default). Near full amplitude
    # the open-loop walker stumbles and falls often under these forces, and its stumbling, not the
    # force, dominates the torques; at 0.3 it walks with short steps and seldom falls.
    blend: float = 0.3
    init: str = ""  # pre-trained policy (mjx_guidedog.policy.load(path).act(obs)); "" = scripted
    # Collection intervals (s; the env's PerturbConfig otherwise): gait off-intervals long enough
    # that "both" rollouts hold force-free and push-only stretches; pushes on as long as gait
    # intervals (see the module docstring). Episodes capped at episode_steps so that many
    # randomised robots and start phases are seen.
    gait_off_s: tuple[float, float] = (1.5, 4.0)
    push_on_s: tuple[float, float] = (0.1, 6.0)
    push_off_s: tuple[float, float] = (1.0, 4.0)
    feedback_off_s: tuple[float, float] = (1.0, 3.0)
    episode_steps: int = 300
    min_overlap: float = 0.25  # required force_overlap of the test set
    # Training-people augmentation (augment_people): each training person also as virtual people
    # with the force x amp and the cadence x rate, for every listed amp x rate; (1.0,) = as recorded.
    # The held-out test people are never augmented.
    gait_amps: tuple[float, ...] = (1.0,)
    gait_rates: tuple[float, ...] = (1.0,)
    # Extra training people drawn from the project's gait model (gait.generate, the generator of
    # gait_data/, at person indices past the files' so none is a held-out person): the held-out
    # people's stride-time variability (3.1%, 3.5%) lies above all eight training people's
    # (1.5-3.0%), so more people might cover the population the held-out ones come from. Measured
    # on the cpu preset, 56 of them do not help (86.2% vs 86.5% held-out; the error is new
    # rollouts, not new people: experiments/results/classifier_cpu_synthetic_people/). 0 = files only.
    synthetic_people: int = 0
    # Windows of a third set, "seen": the training people with fresh seeds (fold 2). Its accuracy
    # beside the held-out people's separates generalising to new people from generalising to new
    # rollouts of known people. 0 = not built.
    seen_windows: int = 0
    # Reuse datasets written earlier (paths to .npz); "" = build (and save in the run directory)
    train_file: str = ""
    test_file: str = ""

    def validate(self):
        if self.window < 1 or not 1 <= self.label_steps <= self.window:
            return "data.window must be >= 1 and 1 <= data.label_steps <= data.window"
        if not self.features or any(f not in FEATURE_DIMS for f in self.features):
            return f"data.features must be a non-empty list of {sorted(FEATURE_DIMS)}"
        if not self.conditions or any(c not in CONDITIONS for c in self.conditions):
            return f"data.conditions must be a non-empty list of {list(CONDITIONS)}"
        if len(set(self.conditions)) != len(self.conditions):
            return "data.conditions must not repeat a condition"
        if min(self.num_envs, self.chunk_steps, self.max_chunks, self.stride, self.episode_steps) < 1:
            return "data.num_envs, chunk_steps, max_chunks, stride and episode_steps must be >= 1"
        if self.train_windows < 2 or self.test_windows < 2:
            return "data.train_windows and data.test_windows must be >= 2"
        if not 0.0 <= self.blend <= 1.0:
            return "data.blend must be in [0, 1]"
        for name in ("gait_off_s", "push_on_s", "push_off_s", "feedback_off_s"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                return f"data.{name} must be [low, high] with 0 <= low <= high"
        if self.synthetic_people < 0 or self.seen_windows < 0:
            return "data.synthetic_people and data.seen_windows must be >= 0"
        if self.seen_windows == 1:
            return "data.seen_windows must be 0 (no seen set) or >= 2"
        if not self.gait_amps or not self.gait_rates or min(self.gait_amps) <= 0 or not all(
                0.5 <= r <= 2.0 for r in self.gait_rates):
            return "data.gait_amps must be non-empty and > 0, data.gait_rates non-empty and in [0.5, 2]"
        return None

    @property
    def feature_dim(self) -> int:
        return features_width(self.features)


# --------------------------------------------------------------------------------- controllers
def scripted_controller(env, blend: float = 0.6) -> Callable:
    """Batched act_fn: the clip's next reference joint angles as targets, blended toward the
    default pose (blend = 1: pure open-loop replay of the clip)."""
    from .env import control
    from .motion import frame_at

    default = jnp.asarray(robot.DEFAULT_POSE, jnp.float32)

    def one(state):
        ex = state.info["env"]
        t = env.clip_time(ex, state.info["steps"] + 1)
        target = default + blend * (frame_at(env.clip, t).joints - default)
        return control.target_to_action(target)

    return jax.vmap(one)


def policy_controller(path: str, env) -> Callable:
    """Batched act_fn from a pre-trained policy: mjx_guidedog.policy.load(path).act(obs)."""
    from . import policy

    pol = policy.load(path)
    if pol.obs_dim != env.observation_size:
        raise GuidedogInputError(path, f"the policy reads {pol.obs_dim}-D observations, the collection env "
                                 f"gives {env.observation_size}-D (set env.obs to the policy's layout)")
    return lambda state: pol.act(state.obs)


# ----------------------------------------------------------------------------------- rollouts
def collection_env_config(env_cfg, cfg: DataConfig, mode: str, gait_split: str):
    """The env config a condition is collected under (intervals and episode cap of DataConfig)."""
    p = dataclasses.replace(env_cfg.perturb, mode=mode, gait_split=gait_split, gait_off_s=cfg.gait_off_s,
                            push_on_s=cfg.push_on_s, push_off_s=cfg.push_off_s,
                            feedback_off_s=cfg.feedback_off_s)
    e = dataclasses.replace(env_cfg.episode, max_steps=cfg.episode_steps, curriculum=False)
    return dataclasses.replace(env_cfg, perturb=p, episode=e)


def augment_people(accel: list[np.ndarray], speed: list[np.ndarray], mass: list[float], ids: list[str],
                   amps=(1.0,), rates=(1.0,)) -> tuple[list[np.ndarray], list[np.ndarray], list[float], list[str]]:
    """Virtual people from real ones (training only): every (person, amp, rate) combination, with the
    trunk acceleration played back `rate` times faster (cadence x rate: linear interpolation of the
    recording at t x rate; treadmill speed x rate) and the force scaled by `amp` (through the mass,
    F = gain x mass x a). amp = rate = 1 is the person as recorded. The idea: the LSTM memorises
    the eight training people's gait (H100: train 99.6%, held-out 95%), so show it more force levels
    and step rates. Measured on the CPU preset it does not help (85.98% vs 86.51% held-out,
    experiments/results/classifier_cpu_features_aug/), so it is off by default."""
    out_a, out_v, out_m, out_id = [], [], [], []
    for a, v, m, pid in zip(accel, speed, mass, ids):
        for r in rates:
            n = max(int(np.floor((len(a) - 1) / r)) + 1, 1)
            t = np.arange(n) * r  # sample positions in the recording
            ar = np.stack([np.interp(t, np.arange(len(a)), a[:, k]) for k in range(3)], -1).astype(np.float32)
            vr = (np.interp(t, np.arange(len(v)), v) * r).astype(np.float32)
            for g in amps:
                out_a.append(ar)
                out_v.append(vr)
                out_m.append(float(m) * g)
                out_id.append(pid if (g == 1.0 and r == 1.0) else f"{pid}@a{g:g}r{r:g}")
    return out_a, out_v, out_m, out_id


def synthetic_people(n: int, dt: float) -> tuple[list[np.ndarray], list[np.ndarray], list[float], list[str]]:
    """n people from the gait model that wrote gait_data/ (its seed; person indices from the files'
    count on, so each is a new person and none is held out), resampled to 1 / dt like load_bank.
    Ids S11, S12, ... (S: synthetic, not in gait_data/)."""
    from .gait import dsp
    from .gait import generate as gen

    out = ([], [], [], [])
    for i in range(gen.N_PEOPLE, gen.N_PEOPLE + n):
        t = gen.generate_person(gen.DEFAULT_SEED, i)
        out[0].append(dsp.resample(t.accel, gen.FS, 1.0 / dt).astype(np.float32))
        out[1].append(dsp.resample(t.speed, gen.FS, 1.0 / dt).astype(np.float32))
        out[2].append(float(t.params.mass_kg))
        out[3].append(f"S{i + 1:02d}")
    return out


def gait_banks(dt: float, amps=(1.0,), rates=(1.0,), synthetic: int = 0) -> dict[str, tuple[object, list[str]]]:
    """The "train" and "heldout" gait banks padded to one shape: people repeated cyclically up to
    the larger count (a uniform draw over the slots stays uniform over the people), samples
    zero-padded past each person's length (the bank wraps indices modulo the length). Same shapes
    let one compiled rollout serve both splits (the bank is an argument of `Collector.chunk`).
    `amps` / `rates`: the training people's virtual variants (augment_people); `synthetic`: that many
    model-drawn training people added before augmenting (synthetic_people); the held-out people are
    always as recorded. Returns {split: (GaitBank, person id of each slot)}."""
    from . import gait

    raw = {}
    for s in ("train", "heldout"):
        b, ids = gait.load_bank(s, dt=dt), gait.bank_ids(s)
        L = np.asarray(b.length)
        people = ([np.asarray(b.accel)[i, : L[i]] for i in range(len(ids))], [np.asarray(b.speed)[i, : L[i]] for i in range(len(ids))],
                  [float(x) for x in np.asarray(b.mass)], list(ids))
        if s == "train":
            if synthetic:
                people = tuple(a + b for a, b in zip(people, synthetic_people(synthetic, dt)))
            people = augment_people(*people, amps=amps, rates=rates)
        raw[s] = people
    P = max(len(r[3]) for r in raw.values())
    T = max(max(len(a) for a in r[0]) for r in raw.values())
    out = {}
    for s, (accels, speeds, masses, ids) in raw.items():
        idx = np.arange(P) % len(ids)
        accel = np.zeros((P, T, 3), np.float32)
        speed = np.zeros((P, T), np.float32)
        for j, i in enumerate(idx):
            accel[j, : len(accels[i])] = accels[i]
            speed[j, : len(speeds[i])] = speeds[i]
        bank = gait.GaitBank(accel=jnp.asarray(accel), speed=jnp.asarray(speed),
                             length=jnp.asarray(np.array([len(accels[i]) for i in idx], np.int32)),
                             mass=jnp.asarray(np.array([masses[i] for i in idx], np.float32)), dt=dt)
        out[s] = (bank, [ids[i] for i in idx])
    return out


class Collector:
    """One env (one condition) with its jitted reset and `chunk_steps`-step scan.

    `chunk(state, bank)`: the gait bank is an argument, so the training and held-out people
    (`gait_banks`, same shapes) share one compile. During tracing the env's perturber reads the
    traced bank (its `bank` attribute is swapped for the trace and restored after)."""

    def __init__(self, env_cfg, cfg: DataConfig, act_factory: Callable, banks: dict | None = None):
        from .env import GuideDogEnv

        self.uses_gait = env_cfg.perturb.mode in ("gait", "both")
        self.banks = banks if self.uses_gait else None
        bank0 = self.banks["train"][0] if self.uses_gait else None
        self.env = env = GuideDogEnv(env_cfg, num_envs=cfg.num_envs, gait_bank=bank0)
        act_fn = act_factory(env)
        features = tuple(cfg.features)
        n = cfg.num_envs

        def record(s, _):
            ps = s.info["env"].perturb
            gait, fb, push = ps.gait.interval.active, ps.feedback.interval.active, ps.push.interval.active
            elapsed_h = jnp.where(gait, ps.gait.interval.elapsed, ps.feedback.interval.elapsed)
            s2 = jax.vmap(env.step)(s, act_fn(s))
            rec = {"x": step_features(env, s2, features), "done": s2.done > 0,
                   "fall": (s2.done > 0) & (s2.info["truncation"] == 0), "gait": gait,
                   "feedback": fb, "push": push, "person": ps.gait.person,
                   "force": s2.metrics["handle_force"] + s2.metrics["push_force"],
                   "elapsed_h": elapsed_h, "elapsed_p": ps.push.interval.elapsed}
            return s2, rec

        def run_chunk(s, bank):
            saved = env.perturber.bank
            if self.uses_gait:
                env.perturber.bank = bank
            try:
                return jax.lax.scan(record, s, None, length=cfg.chunk_steps)
            finally:
                env.perturber.bank = saved

        self.reset = jax.jit(lambda key: jax.vmap(env.reset)(jax.random.split(key, n)))
        self._chunk = jax.jit(run_chunk)

    def chunk(self, state, gait_split: str = "train"):
        bank = self.banks[gait_split][0] if self.uses_gait else None
        return self._chunk(state, bank)

    def people(self, gait_split: str) -> list[str]:
        return list(self.banks[gait_split][1]) if self.uses_gait else []


def candidates(rec: dict, window: int, label_steps: int, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply the window rule (module docstring) to a recorded trajectory (arrays (S, E, ...)).
    Returns (end step, env index, kind) of every valid candidate window."""
    done, gait, fb, push = (np.asarray(rec[k], bool) for k in ("done", "gait", "feedback", "push"))
    S = done.shape[0]
    if S < window:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0, int)

    def trailing(a, n):  # (S - window + 1, E): count of True over the n steps ending at each t >= window-1
        cs = np.concatenate([np.zeros((1,) + a.shape[1:], int), np.cumsum(a, 0)])
        t = np.arange(window - 1, S)
        return cs[t + 1] - cs[t + 1 - n]

    K = label_steps
    no_reset = trailing(done, window) == 0
    h = trailing(gait | fb, K)
    g, f, p = trailing(gait, K), trailing(fb, K), trailing(push, K)
    kind = np.full(h.shape, -1)
    kind[(h == 0) & (p == 0)] = NONE
    kind[(h == 0) & (p == K)] = PUSH
    kind[(g == K) & (p == 0)] = GAIT
    kind[(g == K) & (p > 0)] = GAIT_PUSH
    kind[(f == K) & (p == 0)] = FEEDBACK
    kind[(f == K) & (p > 0)] = FEEDBACK_PUSH
    kind[~no_reset] = -1
    t_idx = np.arange(window - 1, S)
    keep_t = (t_idx - (window - 1)) % stride == 0
    kind[~keep_t] = -1
    ti, ei = np.nonzero(kind >= 0)
    return t_idx[ti], ei, kind[ti, ei]


def _steps_to_fall(fall: np.ndarray, done: np.ndarray) -> np.ndarray:
    """(S, E) control steps from each step to the failure that ends its episode (0 = the failing
    step itself); -1 when the episode ends by the time limit or outlasts the recording."""
    S, E = fall.shape
    out = np.full((S, E), -1, np.int64)
    nxt = np.full(E, -1, np.int64)  # index of the next failure ahead, -1 after a time-limit end
    for s in range(S - 1, -1, -1):
        nxt = np.where(fall[s], s, np.where(done[s], -1, nxt))
        out[s] = np.where(nxt >= 0, nxt - s, -1)
    return out


def _shares(n_total: int, conditions) -> dict[tuple[str, int, int], int]:
    """Windows wanted per (condition, label, kind): half the windows per label, split equally
    over that label's balance groups (every condition has as many label-0 as label-1 groups)."""
    out = {}
    for label, n_label in ((0, n_total // 2), (1, n_total - n_total // 2)):
        groups = [(c, lab, k) for c in conditions for lab, k in _GROUPS[c] if lab == label]
        base, extra = divmod(n_label, len(groups))
        out.update({g: base + (1 if i < extra else 0) for i, g in enumerate(groups)})
    return out


def _select(cond: np.ndarray, kinds: np.ndarray, shares: dict, rng: np.random.Generator, source: str) -> np.ndarray:
    """Indices of a balanced draw (module docstring); raises when a condition is short of a label."""
    chosen = []
    for c in dict.fromkeys(g[0] for g in shares):
        for label in (0, 1):
            groups = [g for g in shares if g[0] == c and g[1] == label]
            pools = {g: np.nonzero((cond == c) & (kinds == g[2]))[0] for g in groups}
            want = {g: shares[g] for g in groups}
            have = sum(len(p) for p in pools.values())
            if have < sum(want.values()):
                raise GuidedogInputError(source, f"condition {c}: only {have} candidate windows with label {label} "
                                         f"for the {sum(want.values())} wanted; raise data.max_chunks, "
                                         "data.num_envs or data.chunk_steps, or ask for fewer windows")
            # a group short of its share leaves the rest to the other group of its label
            for g in groups:
                if len(pools[g]) < want[g]:
                    spare, want[g] = want[g] - len(pools[g]), len(pools[g])
                    for o in groups:
                        if o != g:
                            want[o] += spare
            for g in groups:
                chosen.append(rng.choice(pools[g], size=want[g], replace=False))
    idx = np.concatenate(chosen)
    return idx[rng.permutation(len(idx))]


def build_split(cfg: DataConfig, env_cfg, split: str, act_factory: Callable | None = None,
                collectors: dict | None = None, progress: bool = True) -> dict:
    """Collect one split and return the dataset dict (see load_dataset): "train" (training people,
    fold 0), "test" (held-out people, fold 1) or "seen" (training people, fold 2, seen_windows).

    act_factory(env) -> batched act_fn; default: scripted (or the --init policy).
    `collectors` caches the compiled Collectors by condition across calls: the test split reuses
    the train split's compiles (the held-out gait bank is a same-shaped argument)."""
    from .progress import Progress

    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if act_factory is None:
        act_factory = (lambda env: policy_controller(cfg.init, env)) if cfg.init else (
            lambda env: scripted_controller(env, cfg.blend))
    collectors = {} if collectors is None else collectors  # by condition; reused for both splits
    gait_split = "heldout" if split == "test" else "train"
    n_total = {"train": cfg.train_windows, "test": cfg.test_windows, "seen": cfg.seen_windows}[split]
    fold = SPLITS.index(split)
    base_key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), fold)
    rng = np.random.default_rng([cfg.seed, fold])
    shares = _shares(n_total, cfg.conditions)
    people, banks = [], next((c.banks for c in collectors.values() if c.banks is not None), None)
    t0 = time.time()
    pools, trajs, collection = [], [], {}
    env_steps = 0
    bar = Progress(len(cfg.conditions) * cfg.max_chunks, unit="chunks", desc=f"classifier data ({split})") if progress else None
    for ci, cond in enumerate(cfg.conditions):
        ecfg = collection_env_config(env_cfg, cfg, cond, "train")  # the bank comes per chunk
        if cond not in collectors:
            if banks is None and cond in ("gait", "both"):
                banks = gait_banks(ecfg.control.ctrl_dt, cfg.gait_amps, cfg.gait_rates, cfg.synthetic_people)
            collectors[cond] = Collector(ecfg, cfg, act_factory, banks)
        col = collectors[cond]
        if col.uses_gait:
            people = col.people(gait_split)
        state = col.reset(jax.random.fold_in(base_key, 1000 * ci))
        recs = []
        mine = {g: n for g, n in shares.items() if g[0] == cond}
        for chunk in range(cfg.max_chunks):
            state, rec = col.chunk(state, gait_split)
            recs.append(jax.tree_util.tree_map(np.asarray, rec))
            env_steps += cfg.num_envs * cfg.chunk_steps
            full = {k: np.concatenate([r[k] for r in recs]) for k in recs[0]}
            ends, envs, kinds = candidates(full, cfg.window, cfg.label_steps, cfg.stride)
            if bar:
                bar.update(1, cond=cond)
            have = {g: int(np.sum(kinds == g[2])) for g in mine}
            enough_groups = all(have[g] >= n for g, n in mine.items())
            enough_labels = all(sum(have[g] for g in mine if g[1] == lab) >= cfg.oversample * sum(
                n for g, n in mine.items() if g[1] == lab) for lab in (0, 1))
            if enough_groups and enough_labels:
                if bar:
                    bar.update(cfg.max_chunks - chunk - 1)
                break
        trajs.append(full)
        n_done = int(full["done"].sum())
        collection[cond] = {"env_steps": int(full["done"].size), "episodes_ended": n_done,
                            "steps_per_episode": round(full["done"].size / max(n_done, 1), 1),
                            "candidates": {KINDS[k]: int(np.sum(kinds == k)) for k in range(len(KINDS))}}
        pools.append((np.full(len(ends), cond, dtype=object), ends, envs, kinds))
    if bar:
        bar.close()
    cond_i, ends, envs, kinds = (np.concatenate(a) for a in zip(*pools))
    idx = _select(cond_i, kinds, shares, rng, f"classifier dataset ({split})")
    cond_i, ends, envs, kinds = cond_i[idx], ends[idx], envs[idx], kinds[idx]
    human = np.isin(kinds, HUMAN_KINDS)
    data = {"windows": np.zeros((len(idx), cfg.window, cfg.feature_dim), np.float32),
            "labels": human.astype(np.int8), "kind": kinds.astype(np.int8),
            "force": np.zeros(len(idx), np.float32), "elapsed": np.zeros(len(idx), np.int32),
            "person": np.full(len(idx), -1, np.int16),
            "condition": np.asarray([cfg.conditions.index(c) for c in cond_i], np.int8),
            "to_fall": np.full(len(idx), -1, np.int32)}
    win = np.arange(-cfg.window + 1, 1)[None]
    last = np.arange(-cfg.label_steps + 1, 1)[None]
    for cond, full in zip(cfg.conditions, trajs):
        m = cond_i == cond
        e, t = envs[m], ends[m]
        data["windows"][m] = full["x"][t[:, None] + win, e[:, None]]
        data["force"][m] = full["force"][t[:, None] + last, e[:, None]].max(1)
        data["elapsed"][m] = np.where(human[m], full["elapsed_h"][t, e],
                                      np.where(kinds[m] == PUSH, full["elapsed_p"][t, e], -1))
        data["person"][m] = np.where(np.isin(kinds[m], (GAIT, GAIT_PUSH)), full["person"][t, e], -1)
        data["to_fall"][m] = _steps_to_fall(full["fall"], full["done"])[t, e]
    env0 = next(iter(collectors.values())).env
    header = {
        "format": FORMAT, "version": VERSION, "split": split, "features": list(cfg.features),
        "feature_dim": cfg.feature_dim, "window": cfg.window, "label_steps": cfg.label_steps,
        "ctrl_dt": env0.ctrl_dt, "seed": cfg.seed, "rng_fold": fold, "gait_split": gait_split,
        "people": people, "controller": f"policy:{cfg.init}" if cfg.init else f"scripted(blend={cfg.blend})",
        "conditions": list(cfg.conditions), "kinds": list(KINDS),
        "counts": {KINDS[k]: int(np.sum(data["kind"] == k)) for k in range(len(KINDS))},
        "data_config": to_dict(cfg), "env_config": to_dict(env_cfg),
        "collection": collection, "env_steps": int(env_steps), "wall_s": round(time.time() - t0, 1),
    }
    data["header"] = header
    header["force_overlap"] = force_overlap(data)
    return data


def force_overlap(data: dict) -> dict:
    """How much push windows look like human ones by force size and duration: the 5/50/95%
    quantiles of the peak force (N) and on-time (s) per kind, and the fraction of push windows
    whose peak force / on-time lies inside the human windows' 5-95% band (None without pushes)."""
    kind, force, el = data["kind"], data["force"], data["elapsed"]
    dt = data["header"]["ctrl_dt"]
    out = {"force_n": {}, "on_s": {}}
    for k, name in enumerate(KINDS):
        m = kind == k
        if m.any():
            out["force_n"][name] = [round(float(q), 2) for q in np.quantile(force[m], [0.05, 0.5, 0.95])]
            out["on_s"][name] = [round(float(q) * dt, 2) for q in np.quantile(el[m], [0.05, 0.5, 0.95])]
    human = np.isin(kind, HUMAN_KINDS)
    push = kind == PUSH
    if push.any() and human.any():
        lo, hi = np.quantile(force[human], [0.05, 0.95])
        out["push_in_human_force_band"] = round(float(np.mean((force[push] >= lo) & (force[push] <= hi))), 3)
        lo, hi = np.quantile(el[human], [0.05, 0.95])
        out["push_in_human_on_time_band"] = round(float(np.mean((el[push] >= lo) & (el[push] <= hi))), 3)
    else:
        out["push_in_human_force_band"] = None
        out["push_in_human_on_time_band"] = None
    return out


# ----------------------------------------------------------------------------------- file I/O
def save_dataset(path: str | Path, data: dict) -> None:
    """Write the dataset (.npz) under a temporary name, then rename. Not compressed: float32
    torques barely compress (about 7%) and zlib writes ~30 MB/s, minutes for the GPU preset's
    gigabytes of windows (np.load reads either kind)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(data[k]) for k in ARRAYS}
    arrays["header"] = np.asarray(json.dumps(data["header"], sort_keys=True))
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    tmp.replace(path)


def load_dataset(path: str | Path) -> dict:
    """Read and validate a dataset file; any problem raises GuidedogInputError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise GuidedogInputError(path, "dataset file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise GuidedogInputError(path, f"not a dataset .npz file ({type(e).__name__}: {e})") from None
    if "header" not in raw:
        raise GuidedogInputError(path, "missing the 'header' entry")
    try:
        header = json.loads(str(raw["header"]))
    except json.JSONDecodeError as e:
        raise GuidedogInputError(path, f"header is not valid JSON ({e.msg})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise GuidedogInputError(path, f"not a classifier dataset (format {header.get('format') if isinstance(header, dict) else None!r}, expected {FORMAT!r})")
    if header.get("version") != VERSION:
        raise GuidedogInputError(path, f"dataset version {header.get('version')!r} is not supported (expected {VERSION})")
    for key in ("window", "feature_dim", "features", "label_steps", "ctrl_dt", "split", "conditions"):
        if key not in header:
            raise GuidedogInputError(path, f"header lacks {key!r}")
    for name, ndim in ARRAYS.items():
        if name not in raw:
            raise GuidedogInputError(path, f"missing array {name!r}")
        if raw[name].ndim != ndim:
            raise GuidedogInputError(path, f"array {name!r} has shape {raw[name].shape}, expected {ndim} dimensions")
    w = raw["windows"]
    n = w.shape[0]
    if n == 0:
        raise GuidedogInputError(path, "dataset holds no windows")
    if w.shape[1:] != (header["window"], header["feature_dim"]):
        raise GuidedogInputError(path, f"windows have shape {w.shape}, expected (N, {header['window']}, "
                                 f"{header['feature_dim']}) from the header")
    for name in ARRAYS:
        if raw[name].shape[0] != n:
            raise GuidedogInputError(path, f"array {name!r} has {raw[name].shape[0]} rows, windows has {n}")
    if not np.issubdtype(w.dtype, np.floating) or not np.all(np.isfinite(w)):
        raise GuidedogInputError(path, "windows hold NaN/Inf or are not floating point")
    labels = raw["labels"]
    if not np.issubdtype(labels.dtype, np.integer) or not np.all((labels == 0) | (labels == 1)):
        bad = labels[(labels != 0) & (labels != 1)][:3] if np.issubdtype(labels.dtype, np.number) else labels[:3]
        raise GuidedogInputError(path, f"labels must be integers 0 or 1 (found {bad.tolist()})")
    if np.any((raw["kind"] < 0) | (raw["kind"] >= len(KINDS))):
        raise GuidedogInputError(path, f"kind must be in 0..{len(KINDS) - 1}")
    n_cond = len(header.get("conditions", []))
    if np.any((raw["condition"] < 0) | (raw["condition"] >= n_cond)):
        raise GuidedogInputError(path, f"condition must index header['conditions'] ({n_cond} entries)")
    human = np.isin(raw["kind"], HUMAN_KINDS).astype(labels.dtype)
    if np.any(human != labels):
        raise GuidedogInputError(path, "labels disagree with kind (1 exactly for gait/feedback windows)")
    if not np.all(np.isfinite(raw["force"])):
        raise GuidedogInputError(path, "force holds NaN/Inf")
    out = {k: raw[k] for k in ARRAYS}
    out["windows"] = out["windows"].astype(np.float32)
    out["header"] = header
    return out


def feature_slice(header: dict, name: str) -> slice:
    """Columns of feature group `name` in a dataset's windows."""
    start = 0
    for f in header["features"]:
        if f == name:
            return slice(start, start + FEATURE_DIMS[f])
        start += FEATURE_DIMS[f]
    raise KeyError(name)


__all__ = ["DataConfig", "KINDS", "FORMAT", "VERSION", "build_split", "candidates", "force_overlap",
           "load_dataset", "save_dataset", "scripted_controller", "policy_controller", "feature_slice",
           "Collector", "collection_env_config"]
