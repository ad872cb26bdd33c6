"""LSTM perturbation classifier: is the force on the robot a person (gait / feedback) or a push?

PAPER III-B: the guide dog must resist random pushes but follow its human; it tells them apart with
an LSTM over a short window of joint torques (98% test accuracy in the paper). Here:

    x_t (F,)  joint torques (N m) of a control step [+ optional joint velocities / IMU]
      -> (x_t - mean) / std              frozen normaliser fitted on the training set (params['norm'])
      -> LSTM cell (flax OptimizedLSTMCell, H units), scanned over the window from a zero carry
      -> Dense(1) on the last hidden state -> logit;  p = sigmoid(logit) = P(human force)

Everything is a PURE function of a params dict {'norm', 'lstm', 'head'} so another stage can fold
the classifier into its own jitted step (the fine-tuning stage puts `classifier_loss` and a
residual policy's REDQ losses into one update):

    classifier_logits(params, windows)          windows (B, T, F) -> (B,) logits
    classifier_loss(params, windows, labels)    mean binary cross-entropy (scalar)
    init(key, feature_dim, hidden, mean, std, lr, grad_clip, weight_decay) -> TrainState
    update(train_state, batch) -> (train_state, {'loss', 'accuracy'})   (jit it; `update_jit`)

`params['norm']` never trains: the loss stops its gradient and `make_optimizer` freezes it with
`optax.multi_transform` (use `trainable_labels` with any other optimizer).

Streaming (one control step at a time, e.g. inside the env step; `EnvExtras.classifier`):

    carry = stream_init(params, window=None | T, batch_shape=(num_envs,))
    carry, prob = stream_step(params, carry, torque_t)        # torque_t (..., F)

Equivalence with the windowed model (tests/test_classifier.py checks both):
  * window=None: one recurrent carry from a zero state. After n steps `prob` equals
    `predict(params, x[None, :n])` exactly: the same cell function is applied to the same inputs in
    the same order (the windowed path is a `lax.scan` over that cell).
  * window=T (sliding window): T staggered carries. Slot j is zeroed right after it produced the
    output of step n = j (mod T), so at every step one slot has consumed exactly the last T inputs;
    its output is the windowed output over those T steps (before T steps: over all steps so far).
    Cost: T cell evaluations per step, batched as one (T, H) matmul (T = 32, H = 64: ~0.6 MFLOP).
  Call `stream_reset(carry, done)` when an env resets, so no window spans two episodes.

Also here: the magnitude-only baseline (a threshold on a torque-deviation norm, fitted on the
training set) and the export file (`save_classifier` / `load_classifier`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import flax.linen as nn
import flax.serialization
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..errors import GuidedogInputError

EXPORT_FORMAT = "mjx_guidedog.classifier"
EXPORT_VERSION = 1


# ------------------------------------------------------------------------------------ the model
def _cell(hidden: int) -> nn.OptimizedLSTMCell:
    return nn.OptimizedLSTMCell(features=hidden)


def hidden_size(params) -> int:
    return int(params["head"]["kernel"].shape[0])


def feature_dim(params) -> int:
    return int(params["norm"]["mean"].shape[-1])


def num_parameters(params, trainable_only: bool = True) -> int:
    tree = {k: v for k, v in params.items() if k != "norm"} if trainable_only else params
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))


def expected_num_parameters(feature_dim: int, hidden: int) -> int:
    """LSTM: 4 gates x (input kernel F x H + recurrent kernel H x H + bias H); head: H + 1."""
    return 4 * (feature_dim * hidden + hidden * hidden + hidden) + hidden + 1


def init_params(key, feature_dim: int, hidden: int, mean=None, std=None) -> dict:
    """Parameters for F input features and H LSTM units; `mean`/`std` (F,) set the normaliser."""
    k_cell, k_head = jax.random.split(key)
    cell = _cell(hidden)
    carry = cell.initialize_carry(jax.random.PRNGKey(0), (1, feature_dim))
    lstm = cell.init(k_cell, carry, jnp.zeros((1, feature_dim)))["params"]
    head = nn.Dense(1).init(k_head, jnp.zeros((1, hidden)))["params"]
    mean = jnp.zeros(feature_dim) if mean is None else jnp.asarray(mean, jnp.float32).reshape(feature_dim)
    std = jnp.ones(feature_dim) if std is None else jnp.asarray(std, jnp.float32).reshape(feature_dim)
    return {"norm": {"mean": mean, "std": jnp.maximum(std, 1e-6)}, "lstm": lstm, "head": head}


def _normalize(params, x):
    n = jax.lax.stop_gradient(params["norm"])
    return (x - n["mean"]) / n["std"]


def _cell_step(params, carry, x_norm):
    """One LSTM step on normalised inputs; carry = (c, h), each (..., H)."""
    return _cell(hidden_size(params)).apply({"params": params["lstm"]}, carry, x_norm)


def _head(params, h):
    return nn.Dense(1).apply({"params": params["head"]}, h)[..., 0]


def zero_carry(params, batch_shape=()) -> tuple[jax.Array, jax.Array]:
    z = jnp.zeros(tuple(batch_shape) + (hidden_size(params),), jnp.float32)
    return z, z


def classifier_logits(params, windows: jax.Array) -> jax.Array:
    """windows (B, T, F) raw features -> (B,) logits of P(human force), from a zero carry."""
    x = _normalize(params, windows)
    carry = zero_carry(params, x.shape[:1])
    carry, _ = jax.lax.scan(lambda c, xt: _cell_step(params, c, xt), carry, jnp.swapaxes(x, 0, 1))
    return _head(params, carry[1])


def predict(params, windows: jax.Array) -> jax.Array:
    """(B,) probabilities of a human force."""
    return jax.nn.sigmoid(classifier_logits(params, windows))


def classifier_loss(params, windows: jax.Array, labels: jax.Array) -> jax.Array:
    """Mean binary cross-entropy; labels (B,) in {0, 1} (1 = human gait or feedback force)."""
    logits = classifier_logits(params, windows)
    return jnp.mean(optax.sigmoid_binary_cross_entropy(logits, labels.astype(jnp.float32)))


def classifier_accuracy(params, windows, labels) -> jax.Array:
    pred = classifier_logits(params, windows) > 0
    return jnp.mean((pred == (labels > 0)).astype(jnp.float32))


# ----------------------------------------------------------------------------------- training
class Batch(NamedTuple):
    windows: jax.Array  # (B, T, F) float32 raw features
    labels: jax.Array  # (B,) int {0, 1}


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # () int32 updates done
    params: dict
    opt_state: Any
    tx: optax.GradientTransformation = flax.struct.field(pytree_node=False)


def trainable_labels(params) -> dict:
    """optax.multi_transform labels: 'frozen' for the normaliser, 'train' for the rest."""
    return {k: jax.tree_util.tree_map(lambda _: "frozen" if k == "norm" else "train", v)
            for k, v in params.items()}


def make_optimizer(lr: float = 1e-3, grad_clip: float = 1.0, weight_decay: float = 0.0,
                   decay_steps: int = 0) -> optax.GradientTransformation:
    """Global-norm clipping + AdamW on the LSTM and head; the normaliser frozen. decay_steps > 0:
    the learning rate follows a cosine from lr to 0 over that many updates (constant otherwise)."""
    rate = optax.cosine_decay_schedule(lr, decay_steps) if decay_steps > 0 else lr
    adam = optax.chain(optax.clip_by_global_norm(grad_clip), optax.adamw(rate, weight_decay=weight_decay))
    return optax.multi_transform({"train": adam, "frozen": optax.set_to_zero()}, trainable_labels)


def init(key, feature_dim: int, hidden: int = 64, mean=None, std=None, lr: float = 1e-3,
         grad_clip: float = 1.0, weight_decay: float = 0.0, decay_steps: int = 0) -> TrainState:
    return train_state(init_params(key, feature_dim, hidden, mean, std),
                       make_optimizer(lr, grad_clip, weight_decay, decay_steps))


def train_state(params, tx: optax.GradientTransformation) -> TrainState:
    """A fresh TrainState (step 0, tx's initial state) for params: the classifier's, or any
    {"norm": ..., ...} tree trained with make_optimizer (the residual stage's intent decoder)."""
    return TrainState(step=jnp.asarray(0, jnp.int32), params=params, opt_state=tx.init(params), tx=tx)


def update(ts: TrainState, batch: Batch) -> tuple[TrainState, dict]:
    """One Adam step on the batch's cross-entropy (pure; jit it or compose it)."""
    loss, grads = jax.value_and_grad(classifier_loss)(ts.params, batch.windows, batch.labels)
    updates, opt_state = ts.tx.update(grads, ts.opt_state, ts.params)
    params = optax.apply_updates(ts.params, updates)
    acc = classifier_accuracy(ts.params, batch.windows, batch.labels)
    return ts.replace(step=ts.step + 1, params=params, opt_state=opt_state), {"loss": loss, "accuracy": acc}


update_jit = jax.jit(update, donate_argnums=0)


def train_updates(ts: TrainState, windows: jax.Array, labels: jax.Array, key, num_updates: int,
                  batch_size: int) -> tuple[TrainState, dict]:
    """`num_updates` minibatch updates (uniform sampling without replacement inside a batch) in
    one lax.scan; returns the mean loss/accuracy over them. Jit with static num_updates/batch."""
    n = windows.shape[0]

    def body(ts, k):
        idx = jax.random.choice(k, n, (batch_size,), replace=batch_size > n)
        return update(ts, Batch(windows[idx], labels[idx]))

    ts, m = jax.lax.scan(body, ts, jax.random.split(key, num_updates))
    return ts, jax.tree_util.tree_map(jnp.mean, m)


train_updates_jit = jax.jit(train_updates, static_argnames=("num_updates", "batch_size"), donate_argnums=0)


def predict_batched(params, windows: np.ndarray, batch: int = 2048) -> np.ndarray:
    """Probabilities for a large array in fixed-size chunks (one compile per distinct shape)."""
    fn = jax.jit(predict)
    out = []
    for i in range(0, len(windows), batch):
        chunk = np.asarray(windows[i:i + batch], np.float32)
        pad = batch - len(chunk) if len(windows) > batch else 0
        if pad:
            chunk = np.concatenate([chunk, np.zeros((pad,) + chunk.shape[1:], np.float32)])
        p = np.asarray(fn(params, jnp.asarray(chunk)))
        out.append(p[: len(p) - pad] if pad else p)
    return np.concatenate(out) if out else np.zeros(0, np.float32)


# ---------------------------------------------------------------------------------- streaming
@flax.struct.dataclass
class StreamCarry:
    c: jax.Array  # (..., S, H) LSTM cell state of S slots (S = 1: recurrent, S = T: sliding)
    h: jax.Array  # (..., S, H)
    n: jax.Array  # (...) int32 steps consumed since the last reset
    window: int = flax.struct.field(pytree_node=False, default=0)  # 0 = plain recurrent


def stream_init(params, window: int | None = None, batch_shape=()) -> StreamCarry:
    """Zero carry. window=None: one recurrent carry (never truncated); window=T: T staggered
    carries so that each step's output is the windowed output over the last T steps."""
    slots = 1 if not window else int(window)
    z = jnp.zeros(tuple(batch_shape) + (slots, hidden_size(params)), jnp.float32)
    return StreamCarry(c=z, h=z, n=jnp.zeros(tuple(batch_shape), jnp.int32), window=int(window or 0))


def stream_step(params, carry: StreamCarry, torque_t: jax.Array) -> tuple[StreamCarry, jax.Array]:
    """Feed one control step's features (..., F); returns the new carry and P(human force) (...)."""
    x = _normalize(params, torque_t)[..., None, :]  # broadcast over slots
    x = jnp.broadcast_to(x, carry.h.shape[:-1] + x.shape[-1:])
    (c, h), _ = _cell_step(params, (carry.c, carry.h), x)
    n = carry.n + 1
    if not carry.window:
        return carry.replace(c=c, h=h, n=n), jax.nn.sigmoid(_head(params, h[..., 0, :]))
    slot = jnp.mod(n, carry.window)  # the slot that has now consumed min(n, T) steps
    onehot = jax.nn.one_hot(slot, carry.window, dtype=h.dtype)[..., :, None]  # (..., T, 1)
    h_out = jnp.sum(h * onehot, axis=-2)
    prob = jax.nn.sigmoid(_head(params, h_out))
    keep = 1.0 - onehot  # zero the slot that just finished: it starts a fresh window next step
    return carry.replace(c=c * keep, h=h * keep, n=n), prob


def stream_reset(carry: StreamCarry, done: jax.Array) -> StreamCarry:
    """Zero the carries of envs whose episode ended (done (...) bool/float)."""
    d = jnp.asarray(done) > 0
    keep = (~d).astype(jnp.float32)[..., None, None]
    return carry.replace(c=carry.c * keep, h=carry.h * keep, n=jnp.where(d, 0, carry.n))


FEATURE_DIMS = {"torque": 12, "joint_vel": 12, "imu": 4}  # per-step feature groups, in this order


def features_width(features=("torque",)) -> int:
    """Width of one step of classifier input for these feature groups (see step_features); the
    width a trained classifier expects is feature_dim(params)."""
    return sum(FEATURE_DIMS[f] for f in features)


def mirror_features(windows, features=("torque",)):
    """The left-right mirror image of feature windows (..., F): the A1 is symmetric about its
    sagittal plane, so mirroring a trajectory gives another valid one with the mirrored force (a
    gait force stays a gait force, a push a push, twist-left feedback becomes twist-right), i.e.
    the same label. Legs FR, FL, RR, RL -> FL, FR, RL, RR; rotations about the x axis (hip
    abduction angle/torque/velocity, roll, roll rate) change sign, those about y do not.
    Works on numpy and jax arrays."""
    from ..mirror import IMU_SIGN, JOINT_SIGN, LEG_SWAP  # the policy observation's mirror, same conventions

    xp = jnp if isinstance(windows, jax.Array) else np
    parts, start = [], 0
    for f in features:
        d = FEATURE_DIMS[f]
        x = windows[..., start:start + d]
        if f in ("torque", "joint_vel"):
            x = x[..., LEG_SWAP] * xp.asarray(JOINT_SIGN, dtype=x.dtype)
        elif f == "imu":  # roll, pitch, roll rate, pitch rate
            x = x * xp.asarray(IMU_SIGN, dtype=x.dtype)
        parts.append(x)
        start += d
    return xp.concatenate(parts, -1)


def step_features(env, state, features=("torque",)) -> jax.Array:
    """The per-step classifier input of (batched) env states after env.step: the chosen groups of
    torque (12,) joint torque averaged over the last control step (N m), joint_vel (12,) rad/s,
    imu (4,) the policy's delayed roll, pitch (rad), roll rate, pitch rate (rad/s)."""
    ex = state.info["env"]
    parts = []
    for f in features:
        if f == "torque":
            parts.append(ex.torque)
        elif f == "joint_vel":
            parts.append(state.pipeline_state.qvel[..., np.asarray(env.dadr)])
        elif f == "imu":
            parts.append(ex.sensor_hist[..., 0, 12:16])
        else:
            raise ValueError(f"unknown feature {f!r} (known: {sorted(FEATURE_DIMS)})")
    return jnp.concatenate(parts, -1)


def env_stream_step(params, carry: StreamCarry, env, state, features=("torque",)) -> tuple[StreamCarry, jax.Array]:
    """Classifier step for a batch of env states just returned by env.step (auto-reset envs).

    Envs with state.done start a new episode: their carry is zeroed and the torque of the reset
    state is not fed (prob 0 until the first control step of the new episode). Writes nothing
    into the state: use `write_classifier`."""
    new, prob = stream_step(params, carry, step_features(env, state, features))
    d = state.done > 0
    return stream_reset(new, d), jnp.where(d, 0.0, prob)


def write_classifier(env, state, prob: jax.Array):
    """Put P(human force) into state.info['env'].classifier and, when the env's observation has
    the classifier input (cfg.obs.classifier_input), into that slot of state.obs (index 160)."""
    from ..env.guidedog import BASE_OBS_DIM

    ex = state.info["env"].replace(classifier=jnp.asarray(prob, jnp.float32))
    obs = state.obs
    if env.cfg.obs.classifier_input:
        obs = obs.at[..., BASE_OBS_DIM].set(prob)
    return state.replace(obs=obs, info={**state.info, "env": ex})


# ---------------------------------------------------------------------- magnitude-only baseline
def deviation_scores(torque_windows: np.ndarray, nominal: np.ndarray | None = None) -> np.ndarray:
    """A torque-deviation norm per window (N m), the only input of the baseline.

    nominal=None: mean over the window of ||tau_t - mean_window(tau)|| (how much torques vary);
    nominal (12,): mean over the window of ||tau_t - nominal|| (how far they are from the mean
    force-free torque of the training set)."""
    w = np.asarray(torque_windows, np.float64)
    ref = w.mean(axis=1, keepdims=True) if nominal is None else np.asarray(nominal)[None, None]
    return np.linalg.norm(w - ref, axis=-1).mean(axis=1)


def fit_threshold(scores: np.ndarray, labels: np.ndarray) -> tuple[float, int, float]:
    """The best (threshold, sign, accuracy) on these scores: predict 1 when sign * (s - thr) > 0.
    Exhaustive over all midpoints between sorted scores (both signs)."""
    s = np.asarray(scores, np.float64)
    y = np.asarray(labels) > 0
    order = np.argsort(s)
    s_sorted, y_sorted = s[order], y[order]
    n = len(s)
    # predicting 1 above cut k (k = number of windows below): correct = zeros below + ones above
    zeros_below = np.concatenate([[0], np.cumsum(~y_sorted)])
    ones_above = y_sorted.sum() - np.concatenate([[0], np.cumsum(y_sorted)])
    acc_up = (zeros_below + ones_above) / n
    acc_down = 1.0 - acc_up
    cuts = np.concatenate([[s_sorted[0] - 1.0], 0.5 * (s_sorted[:-1] + s_sorted[1:]), [s_sorted[-1] + 1.0]])
    ku, kd = int(np.argmax(acc_up)), int(np.argmax(acc_down))
    if acc_up[ku] >= acc_down[kd]:
        return float(cuts[ku]), 1, float(acc_up[ku])
    return float(cuts[kd]), -1, float(acc_down[kd])


def threshold_predict(scores: np.ndarray, threshold: float, sign: int) -> np.ndarray:
    return (sign * (np.asarray(scores) - threshold) > 0).astype(np.int32)


def binary_metrics(pred: np.ndarray, labels: np.ndarray) -> dict:
    """accuracy, precision, recall, f1 (positive = 1 = human) and the confusion counts."""
    p, y = np.asarray(pred) > 0, np.asarray(labels) > 0
    tp, tn = int(np.sum(p & y)), int(np.sum(~p & ~y))
    fp, fn = int(np.sum(p & ~y)), int(np.sum(~p & y))
    n = max(len(y), 1)
    prec = tp / (tp + fp) if tp + fp else 0.0
    rec = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    return {"accuracy": (tp + tn) / n, "precision": prec, "recall": rec, "f1": f1,
            "tp": tp, "tn": tn, "fp": fp, "fn": fn, "n": len(y)}


# --------------------------------------------------------------------------------- export file
def write_export(path: str | Path, params, meta: dict) -> None:
    """Parameters + a JSON meta in one msgpack, written atomically (a half-written file never
    replaces a good one): the classifier's and the intent decoder's file format."""
    path = Path(path)
    blob = flax.serialization.msgpack_serialize({
        "params": jax.tree_util.tree_map(np.asarray, params), "meta": json.dumps(meta, sort_keys=True)})
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(blob)
    tmp.replace(path)


def read_export(path: Path, fmt: str, version: int, what: str) -> tuple[dict, dict]:
    """(params as numpy, meta) of write_export's file whose meta names `fmt` / `version`; a
    corrupt, foreign or other-version file is a GuidedogInputError naming it (`what` it is not)."""
    try:
        d = flax.serialization.msgpack_restore(path.read_bytes())
        params, meta = d["params"], json.loads(d["meta"])
    except Exception as e:  # msgpack / key / JSON errors: a corrupt or foreign file
        raise GuidedogInputError(path, f"not {what} file ({type(e).__name__}: {e})") from None
    if meta.get("format") != fmt or meta.get("version") != version:
        raise GuidedogInputError(path, f"format {meta.get('format')!r} version {meta.get('version')!r}, "
                                 f"expected {fmt!r} version {version}")
    return params, meta


def save_classifier(path: str | Path, params, meta: dict) -> None:
    """Parameters + a JSON meta (window, features, hidden, ...) in one msgpack, written atomically."""
    write_export(path, params, {"format": EXPORT_FORMAT, "version": EXPORT_VERSION, "hidden": hidden_size(params),
                                "feature_dim": feature_dim(params), **meta})


def load_classifier(path: str | Path) -> tuple[dict, dict]:
    """(params, meta) from a classifier.msgpack (or a run directory holding one)."""
    path = Path(path)
    if path.is_dir():
        path = path / "classifier.msgpack"
    if not path.is_file():
        raise GuidedogInputError(path, "classifier file not found")
    params, meta = read_export(path, EXPORT_FORMAT, EXPORT_VERSION, "a classifier")
    try:
        h, f = hidden_size(params), feature_dim(params)
        ok = params["lstm"]["ii"]["kernel"].shape == (f, h) and params["norm"]["std"].shape == (f,)
    except (KeyError, TypeError, AttributeError, IndexError):
        ok = False
    if not ok:
        raise GuidedogInputError(path, "parameter tree is not an LSTM classifier's (norm/lstm/head)")
    return jax.tree_util.tree_map(jnp.asarray, params), meta
