"""The paper's Tables I and II and Fig. 4-style learning curves, at any scale.

    python experiments/paper_tables.py [--preset gpu] [--steps N] [--seeds 0 1 2] [--runs-dir DIR]
        [--out-dir DIR] [--episodes 100] [--eval-steps 600] [--eval-seed 0] [--jobs 1]
        [--set key=value ...] [--no-train] [--check-runs] [--dr] [--tiny]

1. Trains the four pre-training variants (perturbation none | gait | random | both) for each seed
   through the train CLI (`python -m mjx_guidedog.train --stage pretrain`, one subprocess per run,
   `--jobs` at a time) into RUNS_DIR/pretrain-<variant>-s<seed>/. A run directory that already
   holds policy.msgpack is reused, one without it is resumed by the CLI (same command), so the
   script can be re-run after an interruption or pointed at runs trained elsewhere. `--no-train`
   only evaluates what exists. The subprocesses share JAX's persistent compilation cache
   (JAX_COMPILATION_CACHE_DIR; default the train CLI's ~/.cache/mjx_guidedog/jax), so a variant's
   second seed reuses the first seed's compiled iteration.
2. Evaluates every policy with `mjx_guidedog.evaluate.evaluate_policy` (deterministic policy,
   `--episodes` episodes of `--eval-steps` control steps, the same evaluation seed for every policy,
   domain randomisation off unless --dr):
     Table I   the baseline (variant "none") without perturbation and under the human gait force
               of the HELD-OUT people (gait_split=heldout) at the harness;
     Table II  all four variants under the held-out people's gait force (PAPER Table II: 100
               episodes, a person not seen in training).
   Each table puts the paper's number beside ours: mean +- std over seeds of the per-seed mean
   return, a 95% confidence interval over seeds (Student t), and, since the paper's returns are on
   its own scale, our return normalised by the largest possible return (summary
   ["normalized_return"]: return / (max step reward x episode steps)).
3. Plots Fig. 4-style learning curves from each run's metrics.jsonl: the trainer's periodic
   evaluation return (under the variant's own training perturbation) and the completed training
   episodes' return against env steps, mean over seeds with a +-1 std band.

`--check-runs` prints the runs section and the config check below in seconds, with no training or
evaluation and nothing written (exit 1 if a run is missing or the configs differ beyond variant
and seed): the check to run after adding a run trained elsewhere.

Outputs in OUT_DIR: table1.md, table2.md (each with the command, machine, devices, seeds and wall
times, and which config keys differ between the runs beyond variant and seed: e.g. a run given
more wall time; table2.md ends with one row per run: device, wall time, env steps, critic updates,
the compile's share and the iteration rate), learning_curves.png, paper_tables.json (every per-seed
evaluation summary, the runs' facts and config differences). Training logs go to RUNS_DIR/logs/.

--tiny is the CPU-sized version for CI: smoke preset (384 env steps, no uniform-random warm-up),
the perturbations' first off interval shortened to 0-0.1 s (see TINY), seeds 0 1, 8 episodes x 100
steps, 2 training subprocesses at a time, XLA's CPU backend at -O0 (XLA_FLAGS, unless already set:
compiling is most of a tiny run's time and -O0 cuts it by about 40%), outputs in
experiments/results/paper_tables_tiny/.
Its numbers show that the pipeline runs; they do not reproduce the paper (that needs the gpu preset
on a GPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
VARIANTS = ("none", "gait", "random", "both")
VARIANT_LABELS = {"none": "baseline (no perturbation)", "gait": "human gait", "random": "random pushes",
                  "both": "random pushes + human gait"}
# The paper's own numbers ("Teaching a Robotic Guide Dog to Walk with Human User"), on its scale.
PAPER_TABLE_I = {"none": 337.1, "gait": 329.3}  # baseline return without / with human gait perturbation
PAPER_TABLE_II = {"none": 169.3, "random": 228.9, "gait": 204.2, "both": 221.1}  # unseen person's gait force
PAPER_NAME = '"Teaching a Robotic Guide Dog to Walk with Human User"'

TINY_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
TINY = {"preset": "smoke", "seeds": [0, 1], "episodes": 8, "eval_steps": 100, "jobs": 2,
        "runs_dir": REPO / "runs" / "paper_tables_tiny", "out_dir": HERE / "results" / "paper_tables_tiny",
        # smoke's 64 uniform-random steps need a jitted function of their own: at 384 env steps in all
        # they add a compile per variant and nothing else
        "sets": ["train.initial_random_steps=0",
                 # smoke episodes fall within ~10 steps, before the default first "off" interval of the
                 # perturbations (gait 1-3 s, push 0.5-3 s) ends: the four variants would train
                 # bit-identically and evaluate alike. Starting the forces within 0.1 s makes them act
                 # (also in evaluation, which keeps the policy's perturbation timing).
                 "env.perturb.gait_off_s=[0.0,0.1]", "env.perturb.push_off_s=[0.0,0.1]"]}
FULL = {"preset": "gpu", "seeds": [0, 1, 2], "episodes": 100, "eval_steps": 600, "jobs": 1,
        "runs_dir": REPO / "runs" / "paper_tables", "out_dir": HERE / "results" / "paper_tables", "sets": []}


# ------------------------------------------------------------------------------ shared helpers
# the committed walking H100 policy: the default of the tiny (CI) follow / heading experiments
WALKING = HERE / "results" / "pretrain_gpu_h100_random_rsi" / "policy.msgpack"


def run_name(variant: str, seed: int) -> str:
    return f"pretrain-{variant}-s{seed}"  # the train CLI's default run name


def default_cache_dir() -> str:
    """JAX_COMPILATION_CACHE_DIR if set, else the train CLI's default."""
    env = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if env:
        return env
    return str(Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mjx_guidedog" / "jax")


def setup_jax_env(tiny: bool) -> str:
    """Environment for this process and its subprocesses; call before jax is imported.
    Returns the compilation cache directory."""
    cache = default_cache_dir()
    os.environ["JAX_COMPILATION_CACHE_DIR"] = cache
    if tiny and not os.environ.get("XLA_FLAGS"):
        os.environ["XLA_FLAGS"] = TINY_XLA_FLAGS
    return cache


def cache_note(cache: str) -> str:
    """'JAX compilation cache DIR (N entries at start)': tells a cold run's wall times from a warm one's."""
    d = Path(cache)
    n = sum(1 for _ in d.iterdir()) if d.is_dir() else 0
    return f"JAX compilation cache `{cache}` ({n} entries at start{', cold' if n == 0 else ''})"


def enable_compile_cache(cache: str) -> None:
    import jax

    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def machine_description() -> str:
    cpu = platform.processor() or "cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = ", load average at start %.1f" % os.getloadavg()[0] if hasattr(os, "getloadavg") else ""
    return f"{cpu}, {os.cpu_count()} cores visible, {platform.system()} {platform.release()}, Python {platform.python_version()}{load}"


def jax_description() -> str:
    """JAX, MuJoCo-MJX and the devices: the rollouts are chaotic, so other installed packages can
    give other episodes at the same seed (the command oracle's 73% / 86% net, committed in be1188e,
    came out 71% / 88% from be1188e itself on 2026-12-24 under jax 0.10.2 and mujoco-mjx 4.2.0; the
    earlier run's mujoco-mjx was not recorded), so a result names the two its physics runs on."""
    import importlib.metadata

    import jax

    try:
        mjx = f"mujoco-mjx {importlib.metadata.version('mujoco-mjx')}"
    except importlib.metadata.PackageNotFoundError:  # run from a source tree without the package metadata
        mjx = "mujoco-mjx (version unknown)"
    devs = jax.devices()
    return f"jax {jax.__version__}, {mjx}, {len(devs)} x {devs[0].device_kind} ({jax.default_backend()})"


def command_line() -> str:
    return "python " + " ".join(shlex.quote(a) for a in [os.path.relpath(sys.argv[0], REPO)] + sys.argv[1:])


def run_header(machine: str, device: str, wall: float) -> list[str]:
    """The result page's opening lines under its title: the command that made it, the machine and
    JAX device it ran on, and its wall time (s), so every figure on the page names its run."""
    return [f"Command: `{command_line()}`", "", f"Machine: {machine}. Device: {device}. Wall time: {wall:.0f} s.", ""]


def repo_path(path: Path) -> str:
    """`path` relative to the checkout when inside it (how result pages name their inputs,
    whatever the working directory), else as given."""
    full = Path(path).resolve()
    return os.path.relpath(full, REPO) if full.is_relative_to(REPO) else str(path)


# add_anchoring_args' episode fields: how the reference is anchored and reached
ANCHORING_FLAGS = ("anchors_per_cycle", "hold_heading_max_rad", "hold_progress_max_m", "reference_stride_share")


def add_anchoring_args(p) -> None:
    """--anchors-per-cycle, --hold-heading, --hold-progress and --stride-share, stored under their
    episode field names (unset: None, for own_episode_settings to fill with the policy's own)."""
    p.add_argument("--anchors-per-cycle", type=int, default=None,
                   help="episode.anchors_per_cycle (>= 1; default: the policy's own)")
    p.add_argument("--hold-heading", dest="hold_heading_max_rad", type=float, default=None,
                   help="episode.hold_heading_max_rad (rad in [0, pi]; default: the policy's own)")
    p.add_argument("--hold-progress", dest="hold_progress_max_m", type=float, default=None,
                   help="episode.hold_progress_max_m (m in [0, 0.5]; default: the policy's own)")
    p.add_argument("--stride-share", dest="reference_stride_share", type=float, default=None,
                   help="episode.reference_stride_share: of a speed factor k, k^S goes to the stride and "
                        "k^(1-S) to the clip's rate (0-1; default: the policy's own)")


def anchoring_settings(a) -> dict:
    """{episode field: value} of add_anchoring_args' flags in `a` (after own_episode_settings: the
    settings the episodes run with), for dataclasses.replace of an EpisodeConfig and for the JSON."""
    return {f: getattr(a, f) for f in ANCHORING_FLAGS}


def check_anchoring_args(p, a) -> None:
    if a.anchors_per_cycle is not None and a.anchors_per_cycle < 1:
        p.error("--anchors-per-cycle must be >= 1")
    if a.hold_heading_max_rad is not None and not 0.0 <= a.hold_heading_max_rad <= math.pi:
        p.error("--hold-heading must be in [0, pi] rad")
    if a.hold_progress_max_m is not None and not 0.0 <= a.hold_progress_max_m <= 0.5:
        p.error("--hold-progress must be in [0, 0.5] m (half the episode's 1 m root position error)")
    if a.reference_stride_share is not None and not 0.0 <= a.reference_stride_share <= 1.0:
        p.error("--stride-share must be in [0, 1]")


def add_perturb_set_arg(p, whose: str) -> None:
    """--perturb-set KEY=VALUE (repeatable), stored as a.perturb_set: fields of `whose`
    PerturbConfig, to evaluate controllers under another person without retraining them."""
    p.add_argument("--perturb-set", action="append", default=[], metavar="KEY=VALUE",
                   help=f"a field of {whose} PerturbConfig (repeatable), e.g. feedback_arm_relative=true")


def with_perturb_set(perturb, assignments):
    """`perturb` with --perturb-set's 'key=value' assignments applied; an unknown key or a bad value
    is a one-line error naming the flag."""
    from mjx_guidedog import config as config_lib
    return config_lib.override(perturb, assignments, "--perturb-set")


def own_episode_settings(args, pol, names) -> None:
    """Fill each of `names` left unset (None) in `args` with the policy's own
    env_config.episode value. Why: a probe of a base trained with, e.g., two re-anchorings per
    cycle would otherwise walk a reference that base never saw (the probes' default)."""
    for name in names:
        if getattr(args, name) is None:
            setattr(args, name, getattr(pol.env_config.episode, name))


def whole_cycle_starts(cfg):
    """`cfg` with episode start phases drawn over the clip's whole cycle (start_phase_max_s = its
    duration, s) instead of the default 0.3 s. Why: the pace clip's mirror image is the clip half a
    cycle on, so only starts over the whole cycle draw each start phase and its mirror image alike."""
    from mjx_guidedog.env import GuideDogEnv

    cycle = GuideDogEnv(cfg, num_envs=1).clip_duration
    return dataclasses.replace(cfg, episode=dataclasses.replace(cfg.episode, start_phase_max_s=cycle))


def write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def t_quantile_975(df: int) -> float:
    """Two-sided 95% Student t quantile (scipy when available, else the normal 1.96)."""
    try:
        from scipy import stats

        return float(stats.t.ppf(0.975, df))
    except ImportError:
        return 1.96


def across_seeds(values) -> dict:
    """mean, sample std and 95% CI half-width (t, df = n - 1) of per-seed values."""
    import numpy as np

    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], np.float64)
    n = len(v)
    if n == 0:
        return {"mean": None, "std": None, "ci95": None, "n": 0, "values": []}
    sd = float(v.std(ddof=1)) if n > 1 else 0.0
    ci = t_quantile_975(n - 1) * sd / math.sqrt(n) if n > 1 else None
    return {"mean": float(v.mean()), "std": sd, "ci95": ci, "n": n, "values": [float(x) for x in v]}


def fmt_seeds(a: dict, digits: int = 1) -> str:
    if not a["n"]:
        return "n/a"
    s = f"{a['mean']:.{digits}f} +- {a['std']:.{digits}f}"
    if a["ci95"] is not None:
        s += f" [+-{a['ci95']:.{digits}f}]"
    return s


def run_dir_of(runs_dir: Path, variant: str, seed: int, overrides: dict | None = None) -> Path:
    """RUNS_DIR/pretrain-<variant>-s<seed>, or the directory --run named for this variant and seed."""
    return Path((overrides or {}).get((variant, seed)) or Path(runs_dir) / run_name(variant, seed))


def add_run_argument(parser) -> None:
    """--run VARIANT:SEED=DIR, shared by the scripts that read RUNS_DIR (parse with parse_run_overrides)."""
    parser.add_argument("--run", dest="runs", action="append", default=[], metavar="VARIANT:SEED=DIR",
                        help="use the finished run in DIR (it holds policy.msgpack) for this variant and seed "
                             "instead of RUNS_DIR/pretrain-VARIANT-sSEED; repeatable")


def parse_run_overrides(items, parser) -> dict:
    """--run VARIANT:SEED=DIR (repeatable) -> {(variant, seed): Path}; each DIR must hold policy.msgpack."""
    out = {}
    for item in items or []:
        key, sep, path = item.partition("=")
        variant, sep2, seed = key.partition(":")
        if not sep or not sep2 or variant not in VARIANTS or not seed.lstrip("-").isdigit():
            parser.error(f"--run {item!r}: expected VARIANT:SEED=DIR with VARIANT one of {', '.join(VARIANTS)}")
        if not (Path(path) / "policy.msgpack").is_file():
            parser.error(f"--run {item!r}: {path} holds no policy.msgpack")
        if (variant, int(seed)) in out:
            parser.error(f"--run {item!r}: {variant}:{seed} given twice")
        out[(variant, int(seed))] = Path(path)
    return out


def fill_unset(args, sizes: dict) -> None:
    """Each size flag left at None (not given) takes the script's TINY or FULL value (sizes),
    so --tiny only changes what the user did not set."""
    for k, v in sizes.items():
        if getattr(args, k) is None:
            setattr(args, k, v)


def parse_policy_args(items, parser, default: dict | None = None, required: bool = False) -> dict:
    """--policy LABEL=PATH (repeatable) -> {label: Path} in the order given; each PATH an existing
    file, each label once. None given: `default` if there is one, else an error when `required`."""
    out = {}
    for item in items or []:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            parser.error(f"--policy {item!r}: expected LABEL=PATH")
        if not Path(path).is_file():
            parser.error(f"--policy {item!r}: {path} does not exist")
        if label in out:
            parser.error(f"--policy {item!r}: label {label} given twice")
        out[label] = Path(path)
    if not out and default:
        return dict(default)
    if not out and required:
        parser.error("give at least one --policy LABEL=PATH")
    return out


def read_policy_runs(runs_dir: Path, variants, seeds, overrides: dict | None = None) -> dict:
    """{variant: {seed: run_dir}} for the run directories that hold a policy.msgpack (overrides:
    {(variant, seed): dir} from --run, used instead of RUNS_DIR/pretrain-<variant>-s<seed>)."""
    out = {}
    for v in variants:
        for s in seeds:
            d = run_dir_of(runs_dir, v, s, overrides)
            if (d / "policy.msgpack").is_file():
                out.setdefault(v, {})[s] = d
    return out


# ------------------------------------------------------------------------------- run facts
def run_facts(d: Path) -> dict:
    """What one finished run directory says about its training: wall time (s, compile included),
    env steps, critic updates and device from final_eval.json; from metrics.jsonl the first logged
    iteration and its wall time, and the iteration rate after it (compile and warm-up excluded:
    runs that bought different env steps with the same wall time differ there or in the compile).
    Missing or unreadable files leave their keys out."""
    out = {}
    try:
        f = json.loads((d / "final_eval.json").read_text())
        out.update(train_env_steps=f.get("env_steps"), train_updates=f.get("updates"),
                   train_wall_s=f.get("wall_time_s"), train_device=f.get("device"))
    except (OSError, ValueError):
        pass
    from mjx_guidedog.metrics import read_jsonl

    try:
        timed = [(r["step"], r["wall_time_s"]) for r in read_jsonl(d / "metrics.jsonl")
                 if "step" in r and "wall_time_s" in r]
    except (OSError, ValueError):  # missing, or not text (UnicodeDecodeError): no timings, as for final_eval.json
        timed = []
    if timed:
        (i0, t0), (i1, t1) = timed[0], timed[-1]
        out.update(first_logged_iteration=i0, first_logged_wall_s=t0,
                   iterations_per_s_after=(i1 - i0) / (t1 - t0) if t1 > t0 and i1 > i0 else None)
    return out


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, prefix + k + "."))
        else:
            out[prefix + k] = list(v) if isinstance(v, (list, tuple)) else v
    return out


# what tells the runs of one table apart by design: the variant (its perturbation) and the seed
VARIANT_KEYS = ("seed", "env.perturb.mode")


def resolved_config(data: dict, source: str) -> dict:
    """A run's config.json dict resolved with the pretrain stage's defaults, as {dotted key: value}:
    a run written before a key existed shows that key's default (the value it trained with).
    Raises GuidedogInputError (a ValueError) on a key this version does not know."""
    from mjx_guidedog import config as config_lib
    from mjx_guidedog.stages.pretrain import PretrainConfig

    return _flatten(config_lib.to_dict(config_lib.from_dict(PretrainConfig, data, source)))


def config_differences(resolved: dict) -> dict:
    """{run name: resolved_config} -> {dotted key: {run name: value}} for the keys whose values
    differ between the runs, the variant and the seed aside (VARIANT_KEYS)."""
    keys = sorted(set().union(*resolved.values())) if resolved else []
    return {k: {n: f.get(k) for n, f in resolved.items()} for k in keys
            if k not in VARIANT_KEYS and len({json.dumps(f.get(k)) for f in resolved.values()}) > 1}


def run_config_differences(runs: dict) -> tuple[dict, list[str]]:
    """config_differences of the runs of read_policy_runs, and the names of those without a
    config.json it can read (missing, not JSON, or a key this version does not know)."""
    resolved, unreadable = {}, []
    for v, by_seed in runs.items():
        for seed, d in sorted(by_seed.items()):
            try:
                resolved[run_name(v, seed)] = resolved_config(json.loads((d / "config.json").read_text()),
                                                              str(d / "config.json"))
            except (OSError, ValueError):
                unreadable.append(run_name(v, seed))
    return config_differences(resolved), unreadable


def config_note(diffs: dict, missing: list[str]) -> str:
    """One sentence on config_differences' result (values grouped, the commonest first and counted,
    the others' runs named up to 4: 'train.max_wall_s 440.0 in 8 runs, 470.0 in pretrain-both-s0')."""
    def where(ns, commonest):
        if len(ns) <= (2 if commonest else 4):
            return ", ".join(ns[:-1]) + " and " + ns[-1] if len(ns) > 1 else ns[0]
        return f"{len(ns)} runs"

    parts = []
    for k, by_run in diffs.items():
        groups = {}
        for n, v in by_run.items():
            groups.setdefault(json.dumps(v), []).append(n)
        ordered = sorted(groups.items(), key=lambda g: -len(g[1]))
        parts.append(f"`{k}` " + ", ".join(f"{v} in {where(ns, i == 0)}" for i, (v, ns) in enumerate(ordered)))
    if parts:
        note = "The runs' configs differ in more than variant and seed: " + "; ".join(parts)
    else:
        note = ("The runs' configs differ only in variant and seed (keys a run's config.json lacks read as this "
                "version's defaults)")
    if missing:
        note += f"; no readable config.json in {', '.join(missing)}"
    return note + "."


def runs_table(runs_meta: dict) -> str:
    """Markdown: one row per run that exists (variant, seed, directory, device, the training budget
    and the facts of run_facts)."""
    def num(x, fmt):
        return "n/a" if x is None else format(x, fmt)

    lines = ["| variant | seed | run | training device | wall (s) | env steps | critic updates "
             "| first logged iteration at (s) | iterations/s after |", "|---|---:|---|---|---:|---:|---:|---|---:|"]
    for name, m in runs_meta.items():
        if m.get("missing"):
            continue
        first = (f"{m['first_logged_iteration']} at {m['first_logged_wall_s']:.0f}"
                 if m.get("first_logged_iteration") is not None else "n/a")
        lines.append(f"| {VARIANT_LABELS[m['variant']]} | {m['seed']} | `{repo_path(Path(m['run_dir']))}` | "
                     f"{m.get('train_device') or 'n/a'} | {num(m.get('train_wall_s'), '.0f')} | "
                     f"{num(m.get('train_env_steps'), ',.0f')} | {num(m.get('train_updates'), ',.0f')} | {first} | "
                     f"{num(m.get('iterations_per_s_after'), '.2f')} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ training
def train_command(args, variant: str, seed: int, run_dir: Path) -> list[str]:
    cmd = [sys.executable, "-m", "mjx_guidedog.train", "--stage", "pretrain", "--perturb", variant,
           "--preset", args.preset, "--seed", str(seed), "--workdir", str(run_dir)]
    if args.steps is not None:
        cmd += ["--steps", str(args.steps)]
    for kv in args.sets:
        cmd += ["--set", kv]
    return cmd


def train_all(args) -> dict:
    """Train what is missing; returns {run_name: info} for every variant x seed."""
    runs_dir = Path(args.runs_dir)
    logs = runs_dir / "logs"
    todo, info = [], {}
    for seed in args.seeds:  # seed-major: a variant's first seed compiles, the later ones reuse the cache
        for v in VARIANTS:
            d = run_dir_of(runs_dir, v, seed, args.run_overrides)
            if (d / "policy.msgpack").is_file():
                info[d.name] = {"trained_now": False}
            elif args.no_train:
                info[d.name] = {"trained_now": False, "missing": True}
            else:
                todo.append((v, seed, d))
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def one(job):
        v, seed, d = job
        cmd = train_command(args, v, seed, d)
        log = logs / f"{d.name}.log"
        t0 = time.time()
        with log.open("w") as f:
            f.write("$ " + " ".join(shlex.quote(c) for c in cmd) + "\n")
            f.flush()
            rc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, cwd=REPO).returncode
        wall = time.time() - t0
        print(f"  {d.name}: rc {rc}, {wall:.0f} s (log {log})", flush=True)
        return d.name, {"trained_now": True, "rc": rc, "subprocess_wall_s": wall, "log": str(log),
                        "command": " ".join(shlex.quote(c) for c in cmd[1:])}

    if todo:
        logs.mkdir(parents=True, exist_ok=True)  # only when something trains: --no-train writes nothing there
        print(f"training {len(todo)} run(s), {args.jobs} at a time, into {runs_dir}", flush=True)
        with ThreadPoolExecutor(max(1, args.jobs)) as pool:
            for name, i in pool.map(one, todo):
                info[name] = i
    failed = [n for n, i in info.items() if i.get("rc", 0) != 0]
    if failed:
        for n in failed:
            tail = Path(info[n]["log"]).read_text()[-2000:]
            print(f"training {n} failed (rc {info[n]['rc']}); end of {info[n]['log']}:\n{tail}", file=sys.stderr)
        raise SystemExit(1)
    return info


# ---------------------------------------------------------------------------------- evaluation
def evaluate_runs(runs: dict, args) -> dict:
    """{variant: {seed: {"gait_heldout": summary, ["none": summary]}}}."""
    from mjx_guidedog import policy as policy_lib
    from mjx_guidedog.evaluate import evaluate_policy

    out = {}
    for v, by_seed in runs.items():
        for seed, d in sorted(by_seed.items()):
            pol = policy_lib.load(d / "policy.msgpack")
            evs = {}
            settings = [("gait_heldout", "gait")] + ([("none", "none")] if v == "none" else [])
            for name, perturb in settings:
                t0 = time.time()
                evs[name] = evaluate_policy(pol, episodes=args.episodes, steps=args.eval_steps, perturb=perturb,
                                            gait_split="heldout", dr=args.dr, seed=args.eval_seed)
                evs[name]["call_wall_s"] = time.time() - t0
                print(f"  {d.name} [{name}]: return {evs[name]['episode_return']['mean']:.2f}, "
                      f"fall rate {evs[name]['fell']['mean']:.2f} ({time.time() - t0:.0f} s)", flush=True)
            out.setdefault(v, {})[seed] = evs
    return out


QUANTITIES = (("return", lambda s: s["episode_return"]["mean"]),
              ("normalized_return", lambda s: s["normalized_return"]["mean"]),
              ("fall_rate", lambda s: s["fell"]["mean"]),
              ("episode_length", lambda s: s["episode_length"]["mean"]),
              ("forward_speed", lambda s: s["forward_speed"]["mean"]),
              ("walking_rate", lambda s: s.get("walking_rate")))


def aggregate(evals: dict, variant: str, name: str) -> dict:
    per_seed = {seed: e[name] for seed, e in evals.get(variant, {}).items() if name in e}
    agg = {q: across_seeds([f(s) for s in per_seed.values()]) for q, f in QUANTITIES}
    agg["seeds"] = sorted(per_seed)
    return agg


def table_rows(rows) -> str:
    head = ("| {label} | paper ({paper}) | ours: return, mean +- std over seeds [95% CI] | ours: normalised return "
            "| ours: fall rate | ours: episode length (steps) | ours: return per seed |")
    lines = []
    for i, (label, paper_col, paper_val, agg) in enumerate(rows):
        if i == 0:
            lines.append(head.format(label=label[0], paper=paper_col))
            lines.append("|---|---|---|---|---|---|---|")
        per = ", ".join(f"s{s}: {x:.1f}" for s, x in zip(agg["seeds"], agg["return"]["values"])) or "n/a"
        lines.append(f"| {label[1]} | {paper_val:.1f} | {fmt_seeds(agg['return'])} | "
                     f"{fmt_seeds(agg['normalized_return'], 3)} | {fmt_seeds(agg['fall_rate'], 2)} | "
                     f"{fmt_seeds(agg['episode_length'], 0)} | {per} |")
    return "\n".join(lines)


def ordering(values: dict) -> str:
    """'a > b = c' by value, ties (within 1e-6 relative) joined by '='."""
    keys = sorted((k for k in values if values[k] is not None), key=lambda k: -values[k])
    out = ""
    for i, k in enumerate(keys):
        if i:
            prev = values[keys[i - 1]]
            out += " = " if abs(prev - values[k]) <= 1e-6 * max(abs(prev), 1e-12) else " > "
        out += VARIANT_LABELS[k]
    return out


# ---------------------------------------------------------------------------- learning curves
def plot_learning_curves(runs: dict, png: Path, title: str) -> dict:
    """Fig. 4 style: eval_return and train_episode_return vs env steps, mean over seeds +- 1 std.
    Returns {variant: {key: {"x": [...], "mean": [...], "std": [...], "seeds": n}}}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from mjx_guidedog.metrics import read_jsonl, save_figure

    keys = (("eval_return", "evaluation return (own training perturbation)"),
            ("train_episode_return", "training episode return"))
    curves = {}
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    colors = dict(zip(VARIANTS, ("tab:gray", "tab:blue", "tab:orange", "tab:green")))
    for v in VARIANTS:
        for ax, (k, ylabel) in zip(axes, keys):
            series = []
            for seed, d in sorted(runs.get(v, {}).items()):
                rows = read_jsonl(d / "metrics.jsonl") if (d / "metrics.jsonl").is_file() else []
                pts = sorted({int(r["env_steps"]): float(r[k]) for r in rows
                              if r.get(k) is not None and r.get("env_steps") is not None}.items())
                if pts:
                    series.append(np.asarray(pts, np.float64))
            if not series:
                continue
            lo, hi = max(s[0, 0] for s in series), min(s[-1, 0] for s in series)
            grid = np.unique(np.concatenate([s[:, 0] for s in series]))
            grid = grid[(grid >= lo) & (grid <= hi)]
            if grid.size == 0:
                grid = np.asarray([hi])
            ys = np.stack([np.interp(grid, s[:, 0], s[:, 1]) for s in series])
            mean, std = ys.mean(0), (ys.std(0, ddof=1) if len(series) > 1 else np.zeros(len(grid)))
            label = f"{VARIANT_LABELS[v]} ({len(series)} seeds)"
            if grid.size > 1:
                ax.plot(grid, mean, color=colors[v], lw=1.6, label=label)
                ax.fill_between(grid, mean - std, mean + std, color=colors[v], alpha=0.2, lw=0)
            else:
                ax.errorbar(grid, mean, yerr=std, fmt="o", color=colors[v], capsize=3, label=label)
            curves.setdefault(v, {})[k] = {"x": grid.tolist(), "mean": mean.tolist(), "std": std.tolist(),
                                           "seeds": len(series)}
    for ax, (k, ylabel) in zip(axes, keys):
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, png)
    return curves


# --------------------------------------------------------------------------------------- main
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true", help="CPU-sized CI version (see below)")
    p.add_argument("--preset", default=None, help="train preset (default gpu; tiny: smoke)")
    p.add_argument("--steps", type=int, default=None, help="env steps per training run (default: the preset's)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds (default 0 1 2; tiny: 0 1)")
    p.add_argument("--runs-dir", type=Path, default=None)
    p.add_argument("--out-dir", type=Path, default=None)
    p.add_argument("--episodes", type=int, default=None, help="evaluation episodes per policy (default 100)")
    p.add_argument("--eval-steps", type=int, default=None, help="control steps per evaluation episode (default 600)")
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=None, help="training subprocesses at a time (default 1; tiny: 2)")
    p.add_argument("--set", dest="sets", action="append", default=None, metavar="KEY=VALUE",
                   help="train config override, repeatable (replaces tiny's own)")
    p.add_argument("--no-train", action="store_true", help="only evaluate the runs that exist")
    p.add_argument("--check-runs", action="store_true",
                   help="only print the runs section and the config check (no training, no evaluation, nothing "
                        "written); exit 1 if a run is missing or the configs differ beyond variant and seed")
    p.add_argument("--dr", action="store_true", help="domain randomisation on in evaluation")
    add_run_argument(p)
    a = p.parse_args(argv)
    a.run_overrides = parse_run_overrides(a.runs, p)
    fill_unset(a, TINY if a.tiny else FULL)
    if a.episodes < 2 or a.eval_steps < 1 or (a.steps is not None and a.steps < 1):
        p.error("--episodes must be >= 2, --eval-steps and --steps >= 1")
    if len(set(a.seeds)) != len(a.seeds):
        p.error("--seeds must be distinct")
    return a


def all_run_facts(a, train_info: dict) -> dict:
    """{run name: run_facts + variant, seed, run_dir, the training phase's info, "missing" where the
    directory holds no policy.msgpack} for every variant x seed of the command."""
    out = {}
    for v in VARIANTS:
        for s in a.seeds:
            d = run_dir_of(a.runs_dir, v, s, a.run_overrides)
            m = {"variant": v, "seed": s, "run_dir": str(d), **train_info.get(d.name, {}), **run_facts(d)}
            if not (d / "policy.msgpack").is_file():
                m["missing"] = True
            out[run_name(v, s)] = m
    return out


def check_runs(a) -> int:
    """--check-runs: the runs section and the config check of the tables, in seconds, with no
    evaluation and nothing written (e.g. after adding a run trained elsewhere). Exit 0, or 1 when
    a run is missing, a config cannot be read or the configs differ beyond variant and seed."""
    runs = read_policy_runs(a.runs_dir, VARIANTS, a.seeds, a.run_overrides)
    diffs, no_config = run_config_differences(runs)
    meta = all_run_facts(a, {})
    missing = [n for n, m in meta.items() if m.get("missing")]
    print(runs_table(meta))
    print(config_note(diffs, no_config))
    if missing:
        print(f"missing (no policy.msgpack): {', '.join(missing)}")
    return 1 if missing or diffs or no_config else 0


def main(argv=None) -> int:
    t_start = time.time()
    a = parse_args(argv)
    if a.check_runs:
        return check_runs(a)
    cache = setup_jax_env(a.tiny)
    machine = machine_description()
    cache_at_start = cache_note(cache)
    train_info = train_all(a)
    t_trained = time.time()

    enable_compile_cache(cache)
    runs = read_policy_runs(a.runs_dir, VARIANTS, a.seeds, a.run_overrides)
    if not runs:
        print(f"no policies under {a.runs_dir}", file=sys.stderr)
        return 1
    diffs, no_config = run_config_differences(runs)  # before the evaluation: a broken config costs no minutes
    print(f"evaluating {sum(len(r) for r in runs.values())} policies: {a.episodes} episodes x {a.eval_steps} steps",
          flush=True)
    evals = evaluate_runs(runs, a)
    t_evaluated = time.time()
    curves_png = a.out_dir / "learning_curves.png"
    curves = plot_learning_curves(runs, curves_png, f"Pre-training learning curves ({a.preset} preset, "
                                  f"mean over seeds, band +-1 std)")

    table1 = {"none": aggregate(evals, "none", "none"), "gait": aggregate(evals, "none", "gait_heldout")}
    table2 = {v: aggregate(evals, v, "gait_heldout") for v in VARIANTS}
    runs_meta = all_run_facts(a, train_info)
    import jax  # noqa: F401  (initialised by the evaluation)

    eval_device = jax_description()
    train_devices = sorted({m["train_device"] for m in runs_meta.values() if m.get("train_device")})
    train_walls = [m["train_wall_s"] for m in runs_meta.values() if m.get("train_wall_s") is not None]
    n_now = sum(1 for m in runs_meta.values() if m.get("trained_now"))
    train_steps = sorted({m["train_env_steps"] for m in runs_meta.values() if m.get("train_env_steps")})
    total = time.time() - t_start
    sub = [m["subprocess_wall_s"] for m in runs_meta.values() if m.get("subprocess_wall_s") is not None]
    walls = (f"train CLI subprocess wall time per run {min(sub):.0f}-{max(sub):.0f} s; " if sub else "")
    walls += (f"training wall time per run {min(train_walls):.0f}-{max(train_walls):.0f} s (each run's "
             f"final_eval.json; sum {sum(train_walls):.0f} s)" if train_walls else "training wall times unknown")

    reused_note = "".join(f", {v} seed {sd} from `{d}`" for (v, sd), d in sorted(a.run_overrides.items()))
    tiny_note = ""
    if a.tiny or a.preset != "gpu":
        tiny_note = (f"\n**These are tiny {a.preset}-preset numbers ({', '.join(map(str, train_steps))} env steps per "
                     "run): the policies do not walk and the numbers do not reproduce the paper; they show that "
                     "the pipeline runs end to end. The full runs need a GPU: "
                     "`python experiments/paper_tables.py --preset gpu --seeds 0 1 2` (add the `--set` "
                     "overrides the GPU runs use).**\n")
        if any("_off_s=" in kv for kv in a.sets):
            tiny_note += ("\nHere the perturbations' first off interval is shortened (`--set env.perturb.*_off_s`, "
                          "see the training line) so that they act within the few steps a smoke policy stays up; "
                          "the evaluation keeps each policy's perturbation timing, so the held-out gait force "
                          "starts within 0.1 s too (the default is 1-3 s).\n")
    header = (
        f"Command: `{command_line()}`\n\n"
        f"Machine: {machine}. Evaluation device: {eval_device}. Training device(s): "
        f"{', '.join(train_devices) or 'n/a'}. {cache_at_start}; XLA_FLAGS "
        f"`{os.environ.get('XLA_FLAGS', '')}`.\n\n"
        f"Training: preset `{a.preset}`, env steps per run {', '.join(map(str, train_steps)) or 'n/a'}, seeds "
        f"{', '.join(map(str, a.seeds))}, `--set` {' '.join(a.sets) or '(none)'}; {n_now} run(s) trained by this "
        f"command, the others reused from `{a.runs_dir}`{reused_note}; {walls}; this command's training phase "
        f"{t_trained - t_start:.0f} s wall ({a.jobs} at a time). {config_note(diffs, no_config)} One row per run: "
        f"table2.md, Runs.\n\n"
        f"Evaluation: `mjx_guidedog.evaluate.evaluate_policy`, {a.episodes} episodes x {a.eval_steps} control steps "
        f"({a.eval_steps * 0.033:.1f} s) per policy, deterministic policy, evaluation seed {a.eval_seed} (the same "
        f"episodes' random draws for every policy), domain randomisation {'on' if a.dr else 'off'}; "
        f"{t_evaluated - t_trained:.0f} s wall. Whole command: {total:.0f} s wall.\n")
    scale_note = (
        "\nOur return is the sum of the imitation reward (PAPER eq. 1 weights, at most "
        "1 per step) over an episode of at most "
        f"{a.eval_steps} steps, and an episode ends at a fall; the paper's returns are on its own scale, so "
        "compare the normalised column (return / largest possible return) and the ordering, not the raw "
        "numbers. 95% CI: Student t over seeds (n - 1 degrees of freedom) of the per-seed mean return; "
        "std: sample std over seeds.\n")
    t1 = [(("evaluation", "without perturbation"), "Table I", PAPER_TABLE_I["none"], table1["none"]),
          (("evaluation", "with human gait perturbation (held-out people)"), "Table I", PAPER_TABLE_I["gait"],
           table1["gait"])]
    md1 = (f"# Table I: the pre-trained baseline without and with human gait perturbation\n\n"
           f"Paper: {PAPER_NAME}, Table I (its numbers in the paper column). Ours: the variant trained without "
           f"perturbation (`--perturb none`), evaluated without perturbation and under the gait force of the "
           f"held-out people at the harness.\n{tiny_note}\n{header}\n{table_rows(t1)}\n{scale_note}")
    t2 = [(("training perturbation", VARIANT_LABELS[v]), "Table II", PAPER_TABLE_II[v], table2[v]) for v in VARIANTS]
    ours_means = {v: table2[v]["return"]["mean"] for v in VARIANTS}
    md2 = (f"# Table II: the four pre-training variants under an unseen person's gait force\n\n"
           f"Paper: {PAPER_NAME}, Table II (100 episodes, gait force of a person not seen in training, at the "
           f"harness; its numbers in the paper column). Ours: each variant (`--perturb none|random|gait|both`) "
           f"evaluated under the gait force of the held-out people at the harness.\n{tiny_note}\n{header}\n"
           f"{table_rows(t2)}\n\n"
           f"Ordering by mean return: paper {ordering(PAPER_TABLE_II)}; ours {ordering(ours_means)}.\n{scale_note}\n"
           f"Learning curves (Fig. 4 style): ![curves](learning_curves.png)\n\n"
           f"## Runs\n\n{runs_table(runs_meta)}\n\n(from each run's final_eval.json and metrics.jsonl; the "
           f"first logged iteration's wall time holds the compile, and the rate after it is the training's own "
           f"speed)\n")
    write_atomic(a.out_dir / "table1.md", md1)
    write_atomic(a.out_dir / "table2.md", md2)
    blob = {"command": command_line(), "machine": machine, "eval_device": eval_device,
            "compile_cache": cache_at_start, "xla_flags": os.environ.get("XLA_FLAGS", ""), "preset": a.preset,
            "steps": a.steps, "sets": a.sets, "seeds": a.seeds, "episodes": a.episodes, "eval_steps": a.eval_steps,
            "eval_seed": a.eval_seed, "dr": a.dr, "tiny": a.tiny,
            "paper": {"table_I": PAPER_TABLE_I, "table_II": PAPER_TABLE_II, "source": PAPER_NAME},
            "table_I": table1, "table_II": table2, "runs": runs_meta,
            "config_differences": diffs, "configs_unreadable": no_config,
            "evaluations": {v: {str(s): e for s, e in by.items()} for v, by in evals.items()},
            "learning_curves": curves,
            "wall_time_s": {"train_phase": t_trained - t_start, "evaluation": t_evaluated - t_trained, "total": total}}
    write_atomic(a.out_dir / "paper_tables.json", json.dumps(blob, indent=2))
    print(md1 + "\n" + md2)
    print(f"wrote {a.out_dir}/table1.md, table2.md, learning_curves.png, paper_tables.json ({total:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
