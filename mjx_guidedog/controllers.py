"""Controllers: what drives the robot in evaluation, as pure (carry, state) -> (carry, action) pieces.

A controller has
    init(num_envs) -> carry                     (e.g. the streaming classifier's LSTM state)
    act(carry, state, key) -> action            (the batched env state before a step)
    observe(carry, state) -> (carry, state)     (after env.step: stream the classifier, write
                                                 P(human) into the state / observation)
Three kinds (PAPER Fig. 5 and the fine-tuning variants), and an oracle:
    PolicyController     a policy bundle (pre-trained: 160-D obs; fine-tuned: + classifier slot)
    ResidualController   a frozen base policy + a residual actor that corrects its action from
                         (base action, base features, classifier output[, sensor window]),
                         gated by P(human)
    IntentCommandController  a policy + the reference command the feedback intent asks for, read
                         from the env's privileged perturbation state (env.episode.reference_command):
                         what commanding the base's reference alone could do for following
    DecoderCommandController a policy + the command an intent decoder's probabilities of the recent
                         sensors ask for: the same, deployable (no privileged state)
Everything is jittable; the classifier is optional for PolicyController.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from . import quat as Q
from .agents import classifier as clf
from .agents import intent as intent_lib
from .agents import networks as nets
from .agents import normalizer as nz


def base_forward(actor_params, obs_norm):
    """The base actor's deterministic action tanh(mean) and its last hidden layer (the feature
    vector of PAPER Fig. 5), from normalised observations (..., obs_dim)."""
    layers = nets.dense_layers(actor_params)
    h = obs_norm
    for w, b in layers[:-1]:
        h = jax.nn.relu(h @ w + b)
    w, b = layers[-1]
    out = h @ w + b
    return jnp.tanh(out[..., : out.shape[-1] // 2]), h


def handle_force_heading(state):
    """(..., 2) the force at the harness handle over the last control step in the trunk's heading
    frame (forward, left; N): what a load cell in the handle would read (an extra sensor: the A1
    has none)."""
    return Q.rotate_xy(-Q.yaw(state.pipeline_state.qpos[..., 3:7]), state.info["env"].handle_force[..., :2])


def residual_observation(base_actor, base_norm, obs, prob, window=None, intent=None):
    """[base action (12), base features (H), P(human) (1)] for raw base observations, and with
    `window` (..., K, F) the last K control steps of the classifier's sensor features flattened
    after them (the residual stage's obs_window: which way the person pulls is in the recent
    torques and joint velocities more than in the base's features; experiments/intent_probe.py),
    and with `intent` (..., 5) the intent input (intent_input) after it."""
    a_base, feat = base_forward(base_actor, nz.normalize(base_norm, obs[..., : base_norm.mean.shape[-1]]))
    parts = [a_base, feat, prob[..., None]]
    if window is not None:
        parts.append(window.reshape(window.shape[:-2] + (-1,)))
    if intent is not None:
        parts.append(intent)
    return jnp.concatenate(parts, -1), a_base


def intent_input(intent_params, window, state, oracle: bool = False):
    """The residual's 5 intent inputs: the intent decoder's probabilities of the sensor window, or
    with `oracle` the one-hot of the simulator's true intent class (intent.intent_class of the
    state's feedback; a diagnostic no deployed robot has); None without a decoder."""
    if intent_params is None:
        return None
    if oracle:
        return jax.nn.one_hot(intent_lib.intent_class(state.info["env"].perturb.feedback), intent_lib.NUM_CLASSES)
    return intent_lib.probs(intent_params, window)


def push_window(ring, feat, done):
    """ring (..., K, F) of the last K steps' features, oldest first, with this step's feat (..., F)
    appended; the ring of an env whose episode just ended (done, auto-reset) starts again at zero."""
    ring = jnp.concatenate([ring[..., 1:, :], feat[..., None, :]], -2)
    return jnp.where((done > 0)[..., None, None], 0.0, ring)


# (rate, yaw) reference command per feedback intent, in the env's normalised [-1, 1] command units
# (GuideDogEnv.command_values): pull back -> the slowest clip rate, push forward -> the fastest,
# twist left / right -> the largest yaw rate that way
INTENT_COMMANDS = ((-1.0, 0.0), (1.0, 0.0), (0.0, 1.0), (0.0, -1.0))


def intent_command(intent_probs, gain: float):
    """(..., 2) the reference command the intent decoder's probabilities (..., 5: none, pull back,
    push forward, twist left, twist right) ask for: gain x the expected INTENT_COMMANDS row ("none"
    asks for none). The residual stage's intent_command prior."""
    return gain * intent_probs[..., 1:] @ jnp.asarray(INTENT_COMMANDS, intent_probs.dtype)


def compose(a_base, delta, prob, scale: float, gate: bool, command_prior=None, command_scale: float = 1.0):
    """Final action: the base action plus the scaled correction, gated by P(human) when `gate`
    (scale 0: no joint correction). A correction with 12 + 2 entries also carries a reference
    command (the env's episode.reference_command), command_scale x its entries, gated the same
    way: with no human force (P ~ 0) the command is 0, the clip as recorded. `command_prior`
    (..., 2), if given, is added to the correction's command before the gate (intent_command: the
    residual learns what to add to it)."""
    g = prob[..., None] if gate else 1.0
    a = jnp.clip(a_base + scale * g * delta[..., :12], -1.0, 1.0)
    if delta.shape[-1] > 12:
        cmd = command_scale * delta[..., 12:]
        cmd = cmd if command_prior is None else cmd + command_prior
        a = jnp.concatenate([a, jnp.clip(g * cmd, -1.0, 1.0)], -1)
    return a


def residual_action(a_base, delta, prob, intent, scale: float, gate: bool, command_gain: float = 0.0,
                    command_scale: float = 1.0):
    """The residual stage's applied action (training and evaluation alike): compose with, for
    command_gain > 0, the intent decoder's command (intent_command of `intent`, (..., 5)) as the
    prior the residual's command entries (x command_scale) are added to."""
    prior = intent_command(intent, command_gain) if command_gain else None
    return compose(a_base, delta, prob, scale, gate, prior, command_scale)


def correction_size(a, a_base):
    """mean over the 12 joints of |a - a_base| (normalised action units; command entries excluded):
    the size of the applied correction, logged in training (residual_size) and measured by
    follow_eval for the deterministic policy."""
    return jnp.mean(jnp.abs(a[..., :12] - a_base), -1)


def correction_cost(a, a_base, scale: float):
    """mean over the 12 joints of ((a - a_base) / scale)^2: the applied correction against its
    largest size, in [0, 1] (after the gate and the clip to [-1, 1]; command entries excluded)."""
    return jnp.mean(jnp.square((a[..., :12] - a_base) / scale), -1)


@dataclasses.dataclass(frozen=True)
class ClassifierHook:
    """A frozen classifier streamed over the env's joint torques."""

    params: dict
    window: int | None
    features: tuple[str, ...] = ("torque",)

    def init(self, num_envs):
        return clf.stream_init(self.params, window=self.window, batch_shape=(num_envs,))

    def observe(self, env, carry, state):
        carry, prob = clf.env_stream_step(self.params, carry, env, state, self.features)
        return carry, clf.write_classifier(env, state, prob)

    @staticmethod
    def from_file(path):
        params, meta = clf.load_classifier(path)
        return ClassifierHook(params, meta.get("window"), tuple(meta.get("features", ("torque",))))


class PolicyController:
    def __init__(self, env, policy, classifier: ClassifierHook | None = None):
        self.env, self.policy, self.classifier = env, policy, classifier

    def init(self, num_envs):
        return self.classifier.init(num_envs) if self.classifier else None

    def act(self, carry, state, key):
        # a pre-trained policy in a fine-tuning env reads the first 160 values (its layout)
        return self.policy.act(state.obs[..., : self.policy.obs_dim])

    def observe(self, carry, state):
        if self.classifier is None:
            return carry, state
        return self.classifier.observe(self.env, carry, state)


class ResidualController:
    """base policy (frozen) + residual actor (deterministic tanh(mean)) + classifier. With
    obs_window K > 0 the residual also reads the last K steps of the classifier's features, kept
    in the carry: (classifier carry, (E, K, F) ring), and with intent_params (the residual stage's
    intent decoder) the decoder's probabilities of that ring (intent_oracle: the true intent)."""

    def __init__(self, env, base_actor, base_norm, residual_actor_net, residual_params, residual_norm,
                 classifier: ClassifierHook, scale: float, gate: bool = True, use_residual: bool = True,
                 obs_window: int = 0, intent_params=None, intent_oracle: bool = False, intent_command_gain: float = 0.0,
                 command_scale: float = 1.0):
        self.env = env
        self.base_actor, self.base_norm = base_actor, base_norm
        self.net, self.params, self.norm = residual_actor_net, residual_params, residual_norm
        self.classifier, self.scale, self.gate, self.use_residual = classifier, scale, gate, use_residual
        self.obs_window = int(obs_window)
        self.intent_params, self.intent_oracle = intent_params, intent_oracle
        self.intent_command_gain, self.command_scale = float(intent_command_gain), float(command_scale)

    def init(self, num_envs):
        ring = None
        if self.obs_window:
            dim = clf.features_width(self.classifier.features)
            ring = jnp.zeros((num_envs, self.obs_window, dim))
        return self.classifier.init(num_envs), ring

    def base_action(self, carry, state):
        """The frozen base's own action in this state: what the correction is measured against
        (follow_eval's deterministic correction size, which training's residual_size cannot show:
        that one includes the exploration noise)."""
        return residual_observation(self.base_actor, self.base_norm, state.obs, state.info["env"].classifier,
                                    carry[1])[1]

    def intent_probs(self, carry, state):
        """(E, 5) the intent decoder's probabilities of the carried window (intent_params set), what
        follow_eval scores (also under intent_oracle, where the residual reads the true intent); the
        state is unused (an evaluation hook, as base_action)."""
        return intent_lib.probs(self.intent_params, carry[1])

    def act(self, carry, state, key):
        prob = state.info["env"].classifier
        intent = intent_input(self.intent_params, carry[1], state, self.intent_oracle)
        res_obs, a_base = residual_observation(self.base_actor, self.base_norm, state.obs, prob, carry[1], intent)
        if not self.use_residual:
            return a_base
        delta = nets.deterministic_action(self.net, self.params, nz.normalize(self.norm, res_obs))
        return residual_action(a_base, delta, prob, intent, self.scale, self.gate, self.intent_command_gain,
                               self.command_scale)

    def observe(self, carry, state):
        cls_carry, ring = carry
        if ring is not None:
            ring = push_window(ring, clf.step_features(self.env, state, self.classifier.features), state.done)
        cls_carry, state = self.classifier.observe(self.env, cls_carry, state)
        return (cls_carry, ring), state


class IntentCommandController(PolicyController):
    """Oracle: the policy's action plus, while a feedback force acts, the full reference command
    its intent asks for (pull back: the slowest rate, push forward: the fastest, twist left /
    right: the largest yaw rate that way; `gain` scales it), zero otherwise. It reads the intent
    from the perturbation state, which no deployed controller has: an upper bound for a residual
    that commands the reference."""

    def __init__(self, env, policy, gain: float = 1.0):
        super().__init__(env, policy)
        self.gain = gain

    def command(self, state):
        """(..., 2) reference command [rate, yaw] in [-1, 1] the intent asks for, 0 with no force."""
        fb = state.info["env"].perturb.feedback
        return jnp.asarray(INTENT_COMMANDS)[fb.intent] * (self.gain * fb.interval.active)[..., None]

    def act(self, carry, state, key):
        return jnp.concatenate([super().act(carry, state, key), self.command(state)], -1)


class DecoderCommandController(PolicyController):
    """Deployable: the policy's action plus gain x intent_command of an intent decoder's
    probabilities of the last K control steps of the sensor features (its own ring in the
    carry, as ResidualController keeps one). The decoder's "none" asks for no command, so away
    from the person the base walks its clip; no learned correction of the joints. What an
    intent decoder alone is worth, beside IntentCommandController's true intent."""

    def __init__(self, env, policy, intent_params, window: int, features, gain: float = 1.0):
        super().__init__(env, policy)
        self.intent_params, self.window, self.features = intent_params, int(window), tuple(features)
        self.gain = gain

    def init(self, num_envs):
        return jnp.zeros((num_envs, self.window, clf.features_width(self.features)))

    def intent_probs(self, carry, state):
        """(E, 5) the decoder's probabilities of the carried window (what follow_eval scores)."""
        return intent_lib.probs(self.intent_params, carry)

    def act(self, carry, state, key):
        cmd = intent_command(self.intent_probs(carry, state), self.gain)
        return jnp.concatenate([super().act(carry, state, key), cmd], -1)

    def observe(self, carry, state):
        return push_window(carry, clf.step_features(self.env, state, self.features), state.done), state
