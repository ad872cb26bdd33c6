"""Stage `classifier`: the LSTM perturbation classifier (PAPER III-B), end to end.

    python -m mjx_guidedog.train --stage classifier [--preset cpu|gpu|smoke] [--init POLICY]

1. Datasets: `classifier_data.build_split` collects labelled joint-torque windows (train: training
   people, seed stream 0; test: held-out people, seed stream 1; with data.seen_windows > 0 also
   seen: training people, seed stream 2) and saves them as <run>/data/{train,test,seen}.npz (or
   reads `data.train_file` / `data.test_file`). The test set must show pushes overlapping the
   human force band (`data.min_overlap`).
2. Main model: an LSTM over the last `model.window` steps of each window (agents/classifier.py),
   trained on the windows and their left-right mirror images (`train.mirror`), `train.updates`
   AdamW steps in lax.scan chunks, orbax checkpoints every `train.ckpt_every` updates (a rerun
   with the same workdir resumes), metrics to metrics.jsonl / TensorBoard. `train.max_wall_s`
   stops it at a deadline (seconds since the stage began) and carries on with the rest.
3. Evaluation per split (accuracy, precision, recall, F1, per-kind accuracy), confusion matrix
   PNG, and the magnitude-only baseline: a threshold on a torque-deviation norm chosen on the
   training set (agents/classifier.deviation_scores), evaluated the same way.
4. Window-length sweep: one model per `train.window_lengths` entry (`train.sweep_updates` each,
   the last L steps of the same windows) and the baselines on the same lengths -> PNG.
5. Export: <run>/classifier.msgpack (params + JSON meta) for the fine-tuning stage, and
   <run>/results.json (everything experiments/classifier_report.py puts in the results page).

CLI mapping: --steps N sets train.updates (gradient updates, this stage has no env-step budget);
--seed sets the model seed and data.seed; --init sets data.init (a pre-trained policy drives the
robot during collection; without it the scripted reference-tracking controller does); --perturb is
refused (the stage collects every condition in data.conditions).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import checkpoint as ckpt
from .. import classifier_data as cd
from ..agents import classifier as clf
from ..config import to_dict
from ..env.config import EnvConfig, RandomizationConfig
from ..errors import GuidedogInputError
from ..metrics import MetricsLogger, save_figure
from . import backend_is_accelerator


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    hidden: int = 64  # LSTM units
    window: int = 32  # control steps the main model reads (the last `window` of each stored window)

    def validate(self):
        if self.hidden < 1 or self.window < 1:
            return "model.hidden and model.window must be >= 1"
        return None


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    updates: int = 4000  # AdamW steps of the main model
    batch_size: int = 256
    lr: float = 1e-3
    # "cosine": the learning rate decays from lr to 0 over each model's updates (main model and
    # sweep models alike); "constant" keeps lr throughout
    lr_schedule: str = "constant"
    grad_clip: float = 1.0
    weight_decay: float = 0.05
    # Add the left-right mirror image of every training window (agents/classifier.mirror_features):
    # twice the data at no simulation cost, and the symmetry the robot has.
    mirror: bool = True
    log_every: int = 250  # updates per jitted chunk (= per metrics row)
    ckpt_every: int = 1000
    window_lengths: tuple[int, ...] = (8, 16, 24, 32, 48)  # sweep (each <= data.window)
    sweep_updates: int = 1500
    # The main model stops training once this many seconds have passed since the stage started
    # (data collection included; checked after each log_every chunk), then the stage evaluates and
    # saves as usual. Why: a device call has a hard 10-minute limit, and both the rollouts' time and
    # an untried model size's update rate vary by card. Evaluation, baselines and the sweep still
    # follow (about 40 s at the gpu preset's data size with train.sweep_updates=0, measured on an
    # H200; each sweep LSTM adds its own training). The updates actually made go to
    # results.json (train_info); a rerun with the same workdir and another cap (or none, with
    # --allow-config-change) resumes towards train.updates. 0 = off. The sweep models are not capped.
    max_wall_s: float = 0.0

    def validate(self):
        if min(self.updates, self.batch_size, self.log_every, self.ckpt_every) < 1 or self.sweep_updates < 0:
            return "train.updates, batch_size, log_every, ckpt_every must be >= 1 (sweep_updates >= 0)"
        if self.lr <= 0 or self.grad_clip <= 0 or self.weight_decay < 0:
            return "train.lr and train.grad_clip must be > 0, train.weight_decay >= 0"
        if any(w < 1 for w in self.window_lengths):
            return "train.window_lengths must be positive"
        if self.lr_schedule not in ("constant", "cosine"):
            return "train.lr_schedule must be constant or cosine"
        if self.max_wall_s < 0:
            return "train.max_wall_s must be >= 0 (0 = no limit)"
        if self.max_wall_s and self.lr_schedule == "cosine":
            return "train.max_wall_s with lr_schedule=cosine would stop before the rate has decayed: use one"
        return None


@dataclasses.dataclass(frozen=True)
class Config:
    preset: str = "cpu"
    seed: int = 0  # model init and minibatches (data.seed drives the rollouts)
    data: cd.DataConfig = cd.DataConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()
    # Collection env: domain randomisation on (masses, inertia, motor strength, latency, friction
    # per episode) so the classifier does not key on one robot's torque signature.
    env: EnvConfig = EnvConfig(dr=RandomizationConfig(enabled=True))


_SMOKE_DATA = cd.DataConfig(window=16, label_steps=4, conditions=("both",), num_envs=16, chunk_steps=100,
                            max_chunks=4, train_windows=256, test_windows=128, min_overlap=0.0)
PRESETS = {
    "cpu": Config(preset="cpu"),  # about 20 minutes on the 2-core dev machine
    # gpu: joint velocities and IMU beside the torques, 64-step (2.1 s) windows, 256 units at batch
    # 2048 for 41 000 updates, 960 000 training windows from 27 M env steps of 8192 envs (~7 GB of
    # float32 windows in host and GPU memory), and a seen set: 98.02% on held-out people, about 12
    # minutes on one H200 without the LSTM window sweep (run as two device calls:
    # experiments/results/classifier_gpu_h200_hidden256/). With 128 units at batch 1024, 40 000
    # updates, 97.6% (classifier_gpu_h200_8x_rollouts/); with a quarter of the rollouts 96.4%
    # (classifier_gpu_h100_2x_rollouts/), with an eighth 95.0% (classifier_gpu_h100_features/),
    # torque only 86.5% (classifier_gpu_h100/)
    "gpu": Config(preset="gpu",
                  data=cd.DataConfig(num_envs=8192, chunk_steps=300, train_windows=960000, test_windows=20000,
                                     seen_windows=20000, window=64, max_chunks=30,
                                     features=("torque", "joint_vel", "imu")),
                  model=ModelConfig(hidden=256, window=64),
                  train=TrainConfig(updates=41000, batch_size=2048, log_every=500, ckpt_every=5000,
                                    window_lengths=(16, 32, 48, 64), sweep_updates=3000)),
    "smoke": Config(preset="smoke", data=_SMOKE_DATA, model=ModelConfig(hidden=16, window=16),
                    train=TrainConfig(updates=60, batch_size=64, log_every=20, ckpt_every=30,
                                      window_lengths=(8, 16), sweep_updates=20)),
}


def default_preset() -> str:
    return "gpu" if backend_is_accelerator() else "cpu"


def apply_cli(cfg: Config, args) -> Config:
    if getattr(args, "perturb", None) is not None:
        raise GuidedogInputError("--perturb", "the classifier stage collects every condition of "
                                 "data.conditions; set them with --set data.conditions=[...]")
    if getattr(args, "steps", None) is not None:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, updates=int(args.steps)))
    if getattr(args, "seed", None) is not None:
        cfg = dataclasses.replace(cfg, seed=int(args.seed), data=dataclasses.replace(cfg.data, seed=int(args.seed)))
    if getattr(args, "init", None) is not None:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, init=str(args.init)))
    return cfg


def default_run_name(cfg: Config) -> str:
    return f"classifier-{cfg.preset}-s{cfg.seed}"


def _check(cfg: Config):
    longest = max((cfg.model.window,) + tuple(cfg.train.window_lengths))
    if longest > cfg.data.window:
        raise GuidedogInputError("--set", f"model.window / train.window_lengths ({longest}) exceed "
                                 f"data.window ({cfg.data.window})")
    if "torque" not in cfg.data.features:
        raise GuidedogInputError("--set", "data.features must include torque (the baseline reads it)")


# ----------------------------------------------------------------------------------- datasets
def _data_matches(header: dict, cfg: Config) -> bool:
    # the file paths never matter; the seen set's size matters only to the seen set (adding one to
    # a finished run does not rebuild its train and test sets)
    ignore = {"train_file": "", "test_file": ""} | ({} if header.get("split") == "seen" else {"seen_windows": 0})
    want = to_dict(dataclasses.replace(cfg.data, **ignore))
    have = dict(header.get("data_config", {}))
    have.update(ignore)
    same = lambda a, b: json.loads(json.dumps(a)) == json.loads(json.dumps(b))  # noqa: E731 (tuples == lists)
    return same(want, have) and same(header.get("env_config"), to_dict(cfg.env))


def get_datasets(cfg: Config, run_dir: Path, progress: bool = True) -> tuple[dict, dict]:
    """({split: dataset}, {split: path}) for train, test and (data.seen_windows > 0) seen: read the
    given files, or the run's own if built for this config, else build and save them."""
    out, paths, collectors = {}, {}, {}
    for split in ("train", "test") + (("seen",) if cfg.data.seen_windows else ()):
        given = {"train": cfg.data.train_file, "test": cfg.data.test_file}.get(split, "")
        path = Path(given) if given else run_dir / "data" / f"{split}.npz"
        data = None
        if given:
            data = cd.load_dataset(path)
        elif path.is_file():
            data = cd.load_dataset(path)
            if not _data_matches(data["header"], cfg):
                data = None  # built for another config (--allow-config-change): rebuild
        if data is None:
            data = cd.build_split(cfg.data, cfg.env, split, collectors=collectors, progress=progress)
            cd.save_dataset(path, data)
        h = data["header"]
        if h["split"] != split:
            raise GuidedogInputError(path, f"is a {h['split']!r} dataset, expected {split!r}")
        if h["features"] != list(cfg.data.features):
            raise GuidedogInputError(path, f"features {h['features']} differ from data.features {list(cfg.data.features)}")
        longest = max((cfg.model.window,) + tuple(cfg.train.window_lengths))
        if h["window"] < longest:
            raise GuidedogInputError(path, f"windows of {h['window']} steps are shorter than the {longest} the models need")
        out[split], paths[split] = data, path
    overlap = out["test"]["header"].get("force_overlap", {})
    for key, what in (("push_in_human_force_band", "peak force"), ("push_in_human_on_time_band", "on-time")):
        ov = overlap.get(key)
        if ov is not None and ov < cfg.data.min_overlap:
            raise GuidedogInputError(paths["test"], f"only {ov:.0%} of push windows lie in the human windows' "
                                     f"{what} band (data.min_overlap {cfg.data.min_overlap:.0%}): pushes would be "
                                     f"told from people by {what} alone")
    return out, paths


# --------------------------------------------------------------------------------- training
def _last(windows: np.ndarray, length: int) -> np.ndarray:
    return np.ascontiguousarray(windows[:, -length:])


def _norm_stats(windows: np.ndarray, chunk_rows: int = 1 << 20) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and std over every step of every window, accumulated in float64 one chunk
    of rows at a time (two passes: the mean, then squared deviations from it). Why chunks: the gpu
    preset's 1.92 M mirrored windows x 64 steps as one float64 copy would be ~33 GB of host memory
    on top of the data itself."""
    flat = windows.reshape(-1, windows.shape[-1])
    n = max(len(flat), 1)
    total = np.zeros(flat.shape[-1], np.float64)
    for i in range(0, len(flat), chunk_rows):
        total += flat[i:i + chunk_rows].sum(0, dtype=np.float64)
    mean = total / n
    sq = np.zeros_like(mean)
    for i in range(0, len(flat), chunk_rows):
        sq += np.square(flat[i:i + chunk_rows].astype(np.float64) - mean).sum(0)
    return mean.astype(np.float32), np.sqrt(sq / n).astype(np.float32)


def train_model(cfg: Config, train: dict, length: int, updates: int, run_dir: Path | None = None,
                logger: MetricsLogger | None = None, progress: bool = True, seed_fold: int = 0,
                deadline: float | None = None):
    """Train one model on the last `length` steps; with run_dir: orbax checkpoints + resume. With a
    deadline (a time.time() value) it stops after the first chunk that ends past it (checkpointed)."""
    from ..progress import Progress

    x, y = _last(train["windows"], length), train["labels"].astype(np.int32)
    if cfg.train.mirror:
        x = np.concatenate([x, clf.mirror_features(x, tuple(train["header"]["features"]))])
        y = np.concatenate([y, y])
    mean, std = _norm_stats(x)
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), seed_fold)
    k_init, k_batches = jax.random.split(key)
    ts = clf.init(k_init, x.shape[-1], cfg.model.hidden, mean, std, cfg.train.lr, cfg.train.grad_clip,
                  cfg.train.weight_decay, decay_steps=updates if cfg.train.lr_schedule == "cosine" else 0)
    mgr = ckpt.manager(run_dir) if run_dir is not None else None
    start = 0
    if mgr is not None and mgr.latest_step() is not None:
        target = {"params": ts.params, "opt_state": _flat(ts.opt_state), "step": np.asarray(0, np.int32)}
        state, _ = ckpt.restore(mgr, target=target)
        treedef = jax.tree_util.tree_structure(ts.opt_state)
        opt_state = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(state["opt_state"][str(i)])
                                                           for i in range(len(state["opt_state"]))])
        ts = ts.replace(params=jax.tree_util.tree_map(jnp.asarray, state["params"]), opt_state=opt_state,
                        step=jnp.asarray(state["step"], jnp.int32))
        start = int(state["step"])
    xd, yd = jnp.asarray(x), jnp.asarray(y)
    bar = Progress(updates, unit="updates", desc=f"classifier L={length}", initial=start) if progress else None
    t0, done, out_of_time = time.time(), start, False
    while done < updates and not out_of_time:
        n = min(cfg.train.log_every, updates - done)
        ts, m = clf.train_updates_jit(ts, xd, yd, jax.random.fold_in(k_batches, done), num_updates=n,
                                      batch_size=cfg.train.batch_size)
        done += n
        loss, acc = float(m["loss"]), float(m["accuracy"])
        if logger is not None:
            logger.write(done, {"loss": loss, "batch_accuracy": acc,
                                "updates_per_s": (done - start) / max(time.time() - t0, 1e-9)})
        if bar:
            bar.update(n, loss=loss, acc=acc)
        out_of_time = deadline is not None and time.time() >= deadline
        if mgr is not None and (done % cfg.train.ckpt_every == 0 or done == updates or out_of_time):
            ckpt.save(mgr, done, {"params": ts.params, "opt_state": _flat(ts.opt_state),
                                  "step": np.asarray(done, np.int32)},
                      {"step": done, "wall_s": time.time() - t0, "window": length})
    if bar:
        bar.close()
    return ts, {"train_s": time.time() - t0, "updates": done, "planned_updates": updates, "resumed_from": start,
                "stopped_by_max_wall_s": done < updates}


def _flat(tree) -> dict:
    return {str(i): leaf for i, leaf in enumerate(jax.tree_util.tree_leaves(tree))}


# ------------------------------------------------------------------------------- evaluation
def evaluate(params, data: dict, length: int) -> dict:
    prob = clf.predict_batched(params, _last(data["windows"], length))
    pred = (prob > 0.5).astype(np.int32)
    m = clf.binary_metrics(pred, data["labels"])
    m["per_kind_accuracy"] = {cd.KINDS[k]: float(np.mean(pred[data["kind"] == k] == data["labels"][data["kind"] == k]))
                              for k in range(len(cd.KINDS)) if np.any(data["kind"] == k)}
    # gait windows per person (the bank's slots repeat people cyclically: group by id)
    ids = np.asarray(data["header"].get("people") or ["?"], dtype=object)
    has = data["person"] >= 0
    who = ids[np.clip(data["person"][has], 0, len(ids) - 1)]
    ok = pred[has] == data["labels"][has]
    m["per_person_gait_accuracy"] = {str(p): float(np.mean(ok[who == p])) for p in dict.fromkeys(who)}
    return m


def baselines(train: dict, test: dict, length: int) -> dict:
    """Magnitude-only baselines on the torque of the last `length` steps (threshold and direction
    fitted on train): 'tau_dev_window_mean' and 'tau_dev_nominal' (agents/classifier.py)."""
    sl = cd.feature_slice(train["header"], "torque")
    tr, te = _last(train["windows"], length)[..., sl], _last(test["windows"], length)[..., sl]
    nominal = tr[train["kind"] == cd.NONE].reshape(-1, tr.shape[-1]).mean(0) if np.any(train["kind"] == cd.NONE) \
        else tr.reshape(-1, tr.shape[-1]).mean(0)
    out = {}
    for name, nom in (("tau_dev_window_mean", None), ("tau_dev_nominal", nominal)):
        s_tr, s_te = clf.deviation_scores(tr, nom), clf.deviation_scores(te, nom)
        thr, sign, _ = clf.fit_threshold(s_tr, train["labels"])
        out[name] = {"threshold_nm": thr, "sign": sign,
                     "train": clf.binary_metrics(clf.threshold_predict(s_tr, thr, sign), train["labels"]),
                     "test": clf.binary_metrics(clf.threshold_predict(s_te, thr, sign), test["labels"])}
    best = max(out, key=lambda k: out[k]["train"]["accuracy"])
    out["best"] = best
    return out


def _save_json(obj, path: Path):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


def sweep(cfg: Config, train: dict, test: dict, run_dir: Path, progress: bool = True) -> dict:
    """Accuracy vs window length; results cached in <run>/sweep.json (skipped when present)."""
    path = run_dir / "sweep.json"
    ident = json.dumps({k: to_dict(cfg)[k] for k in ("seed", "data", "model", "train", "env")}, sort_keys=True)
    cache = json.loads(path.read_text()) if path.is_file() else {}
    if cache.get("config") != ident:  # results of another config (--allow-config-change)
        cache = {"config": ident}
    for i, length in enumerate(cfg.train.window_lengths):
        key = str(length)
        if key in cache:
            continue
        res = {"baseline": baselines(train, test, length)}
        if cfg.train.sweep_updates > 0:
            ts, info = train_model(cfg, train, length, cfg.train.sweep_updates, progress=progress, seed_fold=100 + i)
            res.update(train=evaluate(ts.params, train, length), test=evaluate(ts.params, test, length), **info)
        cache[key] = res
        _save_json(cache, path)
    return {k: cache[str(k)] for k in cfg.train.window_lengths}


# ------------------------------------------------------------------------------------ plots
def plot_confusion(results: dict, png: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.6))
    for ax, split in zip(axes, ("train", "test")):
        m = results["lstm"][split]
        cm = np.array([[m["tn"], m["fp"]], [m["fn"], m["tp"]]])
        frac = cm / np.maximum(cm.sum(1, keepdims=True), 1)  # row-normalised: recall per true class
        ax.imshow(frac, cmap="Blues", vmin=0.0, vmax=1.0)
        for i in range(2):
            for j in range(2):
                ax.text(j, i, f"{cm[i, j]}\n{frac[i, j]:.1%}", ha="center", va="center",
                        color="white" if frac[i, j] > 0.5 else "black", fontsize=9)
        ax.set_xticks([0, 1], ["pred 0 (none/push)", "pred 1 (human)"], fontsize=8)
        ax.set_yticks([0, 1], ["true 0", "true 1"], fontsize=8)
        name = "held-out people" if split == "test" else "training people"
        ax.set_title(f"{split} ({name}): acc {m['accuracy']:.2%}", fontsize=9)
    fig.suptitle(f"LSTM classifier, window {results['window']} steps", fontsize=10)
    fig.tight_layout()
    save_figure(fig, png)


def plot_window_sweep(sw: dict, png: Path, ctrl_dt: float, cycle_steps: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lengths = sorted(sw)
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    if all("test" in sw[L] for L in lengths):
        for split, style in (("train", "o--"), ("test", "o-")):
            ax.plot(lengths, [sw[L][split]["accuracy"] for L in lengths], style, label=f"LSTM {split}")
    for split, style in (("train", "s:"), ("test", "s-")):
        ax.plot(lengths, [sw[L]["baseline"][sw[L]["baseline"]["best"]][split]["accuracy"] for L in lengths],
                style, color="gray", label=f"magnitude baseline {split}")
    ax.axvline(cycle_steps, color="k", lw=0.8, alpha=0.4)
    ax.text(cycle_steps, ax.get_ylim()[0], f" 1 stride ({cycle_steps:.0f} steps)", fontsize=8, va="bottom")
    ax.axhline(0.98, color="r", lw=0.8, alpha=0.4)
    ax.set_xlabel(f"window length (control steps of {ctrl_dt * 1000:.0f} ms)")
    ax.set_ylabel("accuracy")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Perturbation classifier: accuracy vs window length (test = held-out people)", fontsize=9)
    fig.tight_layout()
    save_figure(fig, png)


# ---------------------------------------------------------------------------------------- run
def run(cfg: Config, run_dir: Path, progress: bool = True) -> int:
    run_dir = Path(run_dir)
    _check(cfg)
    t_start = time.time()
    load_start = [round(x, 2) for x in os.getloadavg()]  # the dev machine is shared: timings depend on it
    sets, paths = get_datasets(cfg, run_dir, progress)
    train, test = sets["train"], sets["test"]
    t_data = time.time() - t_start
    mgr_dir = run_dir / "checkpoints"
    resume = mgr_dir.is_dir() and ckpt.manager(run_dir).latest_step() is not None
    logger = MetricsLogger(run_dir, resume_step=ckpt.manager(run_dir).latest_step() if resume else None)
    try:
        L = cfg.model.window
        ts, info = train_model(cfg, train, L, cfg.train.updates, run_dir, logger, progress,
                               deadline=t_start + cfg.train.max_wall_s if cfg.train.max_wall_s else None)
        res = {"window": L, "lstm": {s: evaluate(ts.params, d, L) for s, d in sets.items()},
               "baseline": baselines(train, test, L)}
        final = {f"{s}/{k}": res["lstm"][s][k] for s in sets for k in ("accuracy", "precision", "recall", "f1")}
        b = res["baseline"][res["baseline"]["best"]]
        final.update({f"baseline/{s}/{k}": b[s][k] for s in ("train", "test") for k in ("accuracy", "precision", "recall")})
        t_sweep0 = time.time()
        sw = sweep(cfg, train, test, run_dir, progress)
        for length, r in sw.items():
            if "test" in r:
                final[f"sweep/L{length}/test/accuracy"] = r["test"]["accuracy"]
            final[f"sweep/L{length}/baseline/test/accuracy"] = r["baseline"][r["baseline"]["best"]]["test"]["accuracy"]
        from ..metrics import read_jsonl

        rows = read_jsonl(logger.path) if logger.path.exists() else []
        if not any(r.get("step") == info["updates"] and "test/accuracy" in r for r in rows):
            logger.write(info["updates"], final)  # once (a rerun of a finished run repeats nothing)
    finally:
        logger.close()
    ctrl_dt = train["header"]["ctrl_dt"]
    meta = {"window": L, "features": list(cfg.data.features), "label_steps": cfg.data.label_steps,
            "ctrl_dt": ctrl_dt, "test_accuracy": res["lstm"]["test"]["accuracy"], "config": to_dict(cfg)}
    clf.save_classifier(run_dir / "classifier.msgpack", ts.params, meta)
    from .. import motion

    cycle_steps = motion.duration(motion.load_clip(cfg.env.motion_file or motion.default_clip_path())) / ctrl_dt
    plot_confusion(res, run_dir / "confusion.png")
    plot_window_sweep(sw, run_dir / "accuracy_vs_window.png", ctrl_dt, cycle_steps)
    res.update(sweep={str(k): v for k, v in sw.items()}, preset=cfg.preset, config=to_dict(cfg),
               parameters=clf.num_parameters(ts.params), train_info=info,
               datasets={s: {"path": str(paths[s]), "header": {k: v for k, v in d["header"].items()
                                                                if k not in ("data_config", "env_config")}}
                         for s, d in sets.items()},
               timing_s={"data": round(t_data, 1), "main_model": round(info["train_s"], 1),
                         "sweep": round(time.time() - t_sweep0, 1), "total": round(time.time() - t_start, 1)},
               machine={"backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
                        "cpu_count": os.cpu_count(), "load_average_at_start": load_start,
                        "load_average_at_end": [round(x, 2) for x in os.getloadavg()]})
    _save_json(res, run_dir / "results.json")
    bname = res["baseline"]["best"]
    print(f"classifier (window {L}): LSTM train {res['lstm']['train']['accuracy']:.4f} "
          f"test {res['lstm']['test']['accuracy']:.4f} | baseline {bname} train "
          f"{res['baseline'][bname]['train']['accuracy']:.4f} test {res['baseline'][bname]['test']['accuracy']:.4f} "
          f"| {run_dir}")
    return 0
