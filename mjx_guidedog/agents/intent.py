"""Intent decoder: WHICH way the person at the handle pushes or pulls, from the recent sensors.

The LSTM classifier (classifier.py) says THAT a person acts (P(human), PAPER Fig. 5), and the
residual stage gates its correction by it. Which way the person wants to go must come from the
residual's own input, and a residual that reads the raw 16-step sensor window did not learn to
use it: at follow-velocity weight 2.0 it slowed down and turned right for every intent
(experiments/results/STAGE3_LOG.md), though a supervised probe names the intent in 90% of the
feedback steps from the same window (experiments/intent_probe.py). So the residual stage can train
this decoder beside the classifier, in the same jitted step, and hand its 5 probabilities to the
residual (ResidualConfig.intent_hidden):

    x       the last K control steps of the classifier's sensor features (..., K, F), each feature
            normalised by a fixed mean / std (the classifier's: settled stance torques, ~5 N m)
    logits  MLP(one hidden ReLU layer) of x flattened -> 5: none, pull back, push forward,
            twist left, twist right (perturbations.py's intents, shifted by one)

trained with softmax cross-entropy against the simulator's privileged intent label; the deployed
robot needs only its sensors. Random pushes are class "none" (the classifier's label 0 too).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import optax

from ..errors import GuidedogInputError
from . import classifier as clf
from . import networks as nets

CLASSES = ("none", "pull_back", "push_forward", "twist_left", "twist_right")
NUM_CLASSES = len(CLASSES)


def _mlp(hidden: int) -> nets.MLP:
    return nets.MLP((hidden,), NUM_CLASSES)


def hidden_size(params) -> int:
    return int(params["mlp"]["params"]["dense_0"]["kernel"].shape[-1])


def init_params(key, window: int, feature_dim: int, hidden: int, mean, std) -> dict:
    """mean, std: (feature_dim,) the fixed per-feature normalisation (frozen by clf.make_optimizer,
    which trains every entry but "norm")."""
    mlp = _mlp(hidden).init(key, jnp.zeros((1, window * feature_dim)))
    return {"norm": {"mean": jnp.asarray(mean, jnp.float32).reshape(feature_dim),
                     "std": jnp.maximum(jnp.asarray(std, jnp.float32).reshape(feature_dim), 1e-6)},
            "mlp": mlp}


def init(key, window: int, feature_dim: int, hidden: int, mean, std, lr: float = 1e-3) -> clf.TrainState:
    return clf.train_state(init_params(key, window, feature_dim, hidden, mean, std), clf.make_optimizer(lr))


def logits(params, windows: jax.Array) -> jax.Array:
    """windows (..., K, F) raw sensor features -> (..., 5) intent logits."""
    x = clf._normalize(params, windows)  # the same frozen per-feature normalisation as the classifier's
    return _mlp(hidden_size(params)).apply(params["mlp"], x.reshape(x.shape[:-2] + (-1,)))


def probs(params, windows: jax.Array) -> jax.Array:
    """(..., 5) P(none), P(pull back), P(push forward), P(twist left), P(twist right)."""
    return jax.nn.softmax(logits(params, windows), -1)


def intent_class(fb) -> jax.Array:
    """The label from a FeedbackState: 0 while no feedback force acts, 1 + its intent while one does."""
    return jnp.where(fb.interval.active, fb.intent + 1, 0).astype(jnp.int32)


def loss_fn(params, x, y, w, wsum):
    """Weighted softmax cross-entropy of windows x (B, K, F) against classes y (B,), weights w
    (B,), normalised by wsum (the weight over every device's draw); aux: the weighted accuracy
    and, as a (sum, weight) pair, the accuracy over the feedback windows alone (y > 0)."""
    lg = logits(params, x)
    ce = optax.softmax_cross_entropy_with_integer_labels(lg, y)
    hit = (jnp.argmax(lg, -1) == y).astype(jnp.float32)
    fb = w * (y > 0)
    return jnp.sum(w * ce) / wsum, (jnp.sum(w * hit) / wsum, jnp.sum(fb * hit), jnp.sum(fb))


EXPORT_FORMAT = "mjx_guidedog.intent_decoder"
EXPORT_VERSION = 1


def save_decoder(path: str | Path, params, meta: dict) -> None:
    """A decoder trained on its own (experiments/intent_decoder.py): parameters + a JSON meta
    (window: K control steps, features: the classifier feature groups of each step, ...) in one
    msgpack, written atomically (a half-written file never replaces a good one)."""
    clf.write_export(path, params, {"format": EXPORT_FORMAT, "version": EXPORT_VERSION, "hidden": hidden_size(params), **meta})


def load_decoder(path: str | Path) -> tuple[dict, dict]:
    """(params, meta) from save_decoder's file; a missing, foreign or inconsistent file is a
    GuidedogInputError naming it (meta window x feature width must match the MLP's input)."""
    path = Path(path)
    if not path.is_file():
        raise GuidedogInputError(path, "intent decoder file not found")
    params, meta = clf.read_export(path, EXPORT_FORMAT, EXPORT_VERSION, "an intent decoder")
    try:
        f = clf.features_width(tuple(meta["features"]))
        k, h = int(meta["window"]), hidden_size(params)
        mlp = params["mlp"]["params"]
        ok = (params["norm"]["mean"].shape == (f,) and params["norm"]["std"].shape == (f,)
              and mlp["dense_0"]["kernel"].shape == (k * f, h) and mlp["dense_1"]["kernel"].shape == (h, NUM_CLASSES))
    except (KeyError, TypeError, AttributeError, IndexError, ValueError):
        ok = False
    if not ok:
        raise GuidedogInputError(path, "parameter tree does not match its meta (window x features -> MLP -> 5 intents)")
    return jax.tree_util.tree_map(jnp.asarray, params), meta
