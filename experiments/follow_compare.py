"""The fine-tuning issue's one table: the pre-trained, the reward-fine-tuned and the residual policy
under the same follow and push evaluation.

    python experiments/follow_compare.py [--finetune RUN] [--residual RUN] [--base POLICY]
        [--decoder FILE] [--episodes 100] [--arm-tau S] [--perturb-set KEY=VALUE ...] [--seed 0] [--out-dir DIR]

RUN: a finished run directory of `--stage finetune` (config.json, policy.msgpack; its classifier is
read from the config's path) or `--stage residual` (config.json, residual.msgpack and the jointly
trained classifier.msgpack). Both must start from the same pre-trained policy (their config's
init): that policy alone is the first column. --base POLICY (a pretrain run directory or policy
file) reads the base from there instead, for run directories copied from the machine that trained
them, whose configs name the base by its path on that machine (experiments/gpu/
pretrain_finetune_chain.sh writes /tmp/chain/pretrain); the runs must still name the same one.
--decoder FILE (an experiments/intent_decoder.py decoder.msgpack) adds a column for the base plus
that decoder's command alone (controllers.DecoderCommandController, no learned correction, at the
residual's intent_command gain, else 1): a residual that starts from the same decoder
(intent_init) next to its own command prior on the same episodes, i.e. what the residual adds.
It needs an env that takes a reference command (env.episode.reference_command).
Each controller goes through the same episodes
(mjx_guidedog/follow_eval.py, same seed):
  follow   1 s walking, then 4 s of one reactive feedback intent (pull back, push forward, twist
           left / right), DR off: the force the person feels at the handle (N), the motion along
           the command and the fraction of episodes that moved the commanded way
  push     600 steps of random pushes, DR off: the imitation return with the PRE-TRAINING reward
           weights for all three (so "keeps its return" compares like with like) and the fall rate
The env is the residual run's (else the fine-tune run's) with the fine-tuning stages' perturbation
(the person's arm filter `--arm-tau`, default the presets' 0.5 s: runs trained before the arm
model are evaluated under it too) and the classifier slot in the observation when a fine-tuned
policy is compared (the other two read the first 160 entries). --perturb-set KEY=VALUE (repeatable)
sets a field of that env's perturbation config, after --arm-tau: another person for every column,
e.g. feedback_arm_relative=true feedback_stiffness=6 feedback_damping=3. The issue's target is checked on
the residual: mean feedback force <= 50% of the pre-trained one, the commanded way in >= 90% of
the episodes, >= 90% of the pre-trained push return.

Outputs in OUT_DIR: follow_compare.md (command, machine, device, wall time, tables, target),
follow_compare.json, follow_compare.png (force and motion along the command per intent).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_tables as pt  # noqa: E402
import summarize_follow as sf  # noqa: E402

from mjx_guidedog.errors import GuidedogInputError, cli_main  # noqa: E402

TARGET = {"force_ratio": 0.5, "followed_rate": 0.9, "push_return_ratio": 0.9}  # the issue's, on the residual


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--finetune", type=Path, help="a finished --stage finetune run directory")
    p.add_argument("--residual", type=Path, help="a finished --stage residual run directory")
    p.add_argument("--base", type=Path, default=None,
                   help="the pre-trained policy the runs start from, in place of the path their configs' init names")
    p.add_argument("--decoder", type=Path, default=None,
                   help="an intent decoder file (experiments/intent_decoder.py): adds the base + its command alone")
    p.add_argument("--episodes", type=int, default=100, help="feedback episodes and push episodes per controller")
    p.add_argument("--arm-tau", type=float, default=None, help="perturb.feedback_arm_tau_s (s; default the presets')")
    pt.add_perturb_set_arg(p, "the evaluation env's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", type=Path, default=pt.HERE / "results" / "follow_compare")
    a = p.parse_args(argv)
    if a.finetune is None and a.residual is None:
        p.error("give --finetune RUN and / or --residual RUN")
    if a.episodes < 1 or (a.arm_tau is not None and a.arm_tau < 0):
        p.error("--episodes must be >= 1 and --arm-tau >= 0")
    if a.base is not None and not a.base.exists():
        p.error(f"--base {a.base}: not found (a pretrain run directory or policy file)")
    if a.decoder is not None and not a.decoder.is_file():
        p.error(f"--decoder {a.decoder}: not found (a decoder.msgpack of experiments/intent_decoder.py)")
    for flag, d, want in (("--finetune", a.finetune, ("config.json", "policy.msgpack")),
                          ("--residual", a.residual, ("config.json", "residual.msgpack", "classifier.msgpack"))):
        if d is not None:
            missing = [f for f in want if not (d / f).is_file()]
            if missing:
                p.error(f"{flag} {d}: missing {', '.join(missing)} (a finished run directory of that stage)")
    return a


def controllers(a):
    """({name: make_controller(env)}, the env config all are evaluated in, base policy path)."""
    from mjx_guidedog import config as config_lib
    from mjx_guidedog import policy as policy_lib
    from mjx_guidedog.controllers import ClassifierHook, PolicyController
    from mjx_guidedog.stages import finetune, residual

    makers, inits, envs = {}, {}, {}
    gain = 1.0  # the decoder column's command gain: the residual's own where it has one
    if a.finetune is not None:
        cfg = config_lib.from_dict(finetune.FinetuneConfig, json.loads((a.finetune / "config.json").read_text()))
        tuned = policy_lib.load(a.finetune / "policy.msgpack")
        hook = ClassifierHook.from_file(cfg.classifier) if cfg.classifier else None
        makers["reward fine-tuned"] = lambda env: PolicyController(env, tuned, hook)
        inits["--finetune"], envs["finetune"] = cfg.init, cfg.env
    if a.residual is not None:
        cfg = residual.run_config(a.residual)
        inits["--residual"], envs["residual"] = cfg.init, cfg.env
        gain = cfg.intent_command or gain
        if a.base is not None:
            cfg = dataclasses.replace(cfg, init=str(a.base))
        _, makers["residual"] = residual.load_run(a.residual, cfg=cfg)
    if len({str(Path(p).resolve()) for p in inits.values()}) > 1:
        raise GuidedogInputError(", ".join(f"{k} {v}" for k, v in inits.items()),
                                 "the runs start from different pre-trained policies")
    init = next(iter(inits.values())) if a.base is None else str(a.base)
    base = policy_lib.load(init)
    env = compare_env(envs.get("residual", envs.get("finetune")), a.arm_tau, classifier_input=a.finetune is not None,
                      perturb_set=a.perturb_set)
    first = {"pre-trained": lambda e: PolicyController(e, base)}
    if a.decoder is not None:
        first["decoder command"] = decoder_maker(a.decoder, env, base, gain)
    return {**first, **makers}, env, init


def compare_env(env, arm_tau=None, classifier_input: bool = False, perturb_set=()):
    """The env config every column is evaluated in: a run's env with the pre-training reward
    weights (push returns comparable across stages), the person's arm filter `arm_tau` (s; None:
    the fine-tuning presets'), then the `perturb_set` assignments ('key=value' strings of
    PerturbConfig fields, checked as --perturb-set) and the classifier slot in the observation
    only when a fine-tuned policy, which reads it, is compared."""
    from mjx_guidedog.env import FINETUNE_PERTURB, ObsConfig, RewardConfig

    tau = FINETUNE_PERTURB.feedback_arm_tau_s if arm_tau is None else arm_tau
    perturb = pt.with_perturb_set(dataclasses.replace(env.perturb, feedback_arm_tau_s=tau), perturb_set)
    return dataclasses.replace(env, reward=RewardConfig(), obs=ObsConfig(classifier_input=classifier_input), perturb=perturb)


def residual_env(run_dir: Path, arm_tau=None):
    """(env config, base policy path) of a residual run directory as `--residual` evaluates it,
    from its config.json alone (no weights read): for the probes that only borrow a run's env
    (correction_probe.py, twist_symmetry.py)."""
    from mjx_guidedog.stages import residual

    cfg = residual.run_config(run_dir)
    return compare_env(cfg.env, arm_tau), cfg.init


def decoder_maker(path: Path, env_cfg, base, gain: float):
    """make_controller(env) for the base plus the command of the decoder in `path` (read and checked
    once, here: a foreign file or an env without the reference command is a one-line error)."""
    from mjx_guidedog.agents import intent as intent_lib
    from mjx_guidedog.controllers import DecoderCommandController

    if not env_cfg.episode.reference_command:
        raise GuidedogInputError("--decoder", "the run's env takes no reference command "
                                 "(env.episode.reference_command=false): a decoder's command has nothing to drive")
    params, meta = intent_lib.load_decoder(path)
    return lambda e: DecoderCommandController(e, base, params, meta["window"], meta["features"], gain)


def target_check(res: dict) -> list[str]:
    if "residual" not in res:
        return []
    pre, r = res["pre-trained"], res["residual"]

    def ratio(a, b):  # None where no episode reached the feedback (finite() wrote NaN as None)
        return None if a is None or b is None or b == 0 else a / b

    rows = [("mean feedback force, residual / pre-trained", ratio(r["follow"]["force"]["mean"], pre["follow"]["force"]["mean"]),
             "<=", TARGET["force_ratio"]),
            ("episodes that moved the commanded way (residual)", r["follow"]["followed_rate"], ">=", TARGET["followed_rate"]),
            ("return under random pushes, residual / pre-trained",
             ratio(r["random_push"]["episode_return"]["mean"], pre["random_push"]["episode_return"]["mean"]), ">=",
             TARGET["push_return_ratio"])]
    out = ["| target (issue) | measured | wanted | met |", "|---|---:|---|---|"]
    for what, v, op, want in rows:
        ok = "n/a" if v is None else ("yes" if (v <= want if op == "<=" else v >= want) else "no")
        out.append(f"| {what} | {'n/a' if v is None else f'{v:.3f}'} | {op} {want:.2f} | {ok} |")
    return out


def plot(res: dict, png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from mjx_guidedog.metrics import save_figure

    names = list(res)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    x = np.arange(len(sf.INTENTS))
    w = 0.8 / len(names)
    for i, n in enumerate(names):
        f = res[n]["follow"]
        for ax, key in zip(axes, ("force", "along")):
            ys = [f.get(f"{it}_{key}") for it in sf.INTENTS]
            ax.bar(x + (i - (len(names) - 1) / 2) * w, [np.nan if y is None else y for y in ys], w, label=n)
    for ax, ylabel in zip(axes, ("mean force at the handle during feedback (N)",
                                 "motion along the command (m/s; rad for twists)")):
        ax.set_xticks(x, sf.INTENTS)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8)
    axes[1].axhline(0.0, color="k", lw=0.8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, png)


@cli_main
def main(argv=None) -> int:
    a = parse_args(argv)
    t0 = time.time()
    header = f"Machine: {pt.machine_description()}. Device: {pt.jax_description()}."
    import jax

    from mjx_guidedog import follow_eval

    makers, env_cfg, init = controllers(a)
    res = {}
    for name, make in makers.items():
        print(f"== {name}", flush=True)
        res[name] = follow_eval.evaluate_controller(env_cfg, make, a.episodes, seed=a.seed)
    res = follow_eval.finite(res)
    wall = time.time() - t0
    a.out_dir.mkdir(parents=True, exist_ok=True)
    title = "Pre-trained vs reward-fine-tuned vs residual: follow and push evaluation"
    plot(res, a.out_dir / "follow_compare.png", title)
    names = list(res)
    runs = ", ".join(f"{k} `{pt.repo_path(v)}`" for k, v in (("fine-tune", a.finetune), ("residual", a.residual)) if v)
    lines = [f"# {title}", "", f"Command: `{pt.command_line()}`", "", f"{header} Wall time: {wall:.0f} s.", "",
             f"Pre-trained policy `{init}`; runs: {runs}. {a.episodes} feedback episodes (1 s walking, then 4 s of one "
             f"reactive intent; the person's arm filter {env_cfg.perturb.feedback_arm_tau_s} s"
             + "".join(f", {kv}" for kv in a.perturb_set) + f") and {a.episodes} "
             "random-push episodes of 600 steps per controller, DR off, deterministic, the same seed for each; push "
             "returns with the pre-training reward weights (experiments/follow_compare.py).", ""]
    lines += sf.tables(res, names)
    check = target_check(res)
    if check:
        lines += ["", *check]
    lines += ["", "![follow compare](follow_compare.png)", ""]
    pt.write_atomic(a.out_dir / "follow_compare.md", "\n".join(lines))
    pt.write_atomic(a.out_dir / "follow_compare.json", json.dumps(
        {"command": pt.command_line(), "wall_s": wall, "device": jax.devices()[0].device_kind, "init": init,
         "arm_tau_s": env_cfg.perturb.feedback_arm_tau_s, "perturb_set": a.perturb_set, "episodes": a.episodes,
         "results": res}, indent=2))
    print(f"wrote {a.out_dir / 'follow_compare.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
