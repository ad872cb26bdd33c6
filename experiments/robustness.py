"""Robustness curves (beyond the paper): success rate vs gait-force gain and vs push magnitude.

    python experiments/robustness.py [--runs-dir DIR] [--seeds 0 1 2] [--variants none gait random both]
        [--run VARIANT:SEED=DIR ...] [--policy LABEL=PATH ...] [--gain-scales 0 0.5 1 1.5 2 3]
        [--push-scales 0 0.5 1 1.5 2 3]
        [--episodes 100] [--steps 600] [--eval-seed 0] [--dr] [--out-dir DIR] [--tiny]

For every pre-trained policy of experiments/paper_tables.py (RUNS_DIR/pretrain-<variant>-s<seed>/
policy.msgpack, or the run directory `--run VARIANT:SEED=DIR` names for that variant and seed, as in
paper_tables.py) and any extra `--policy LABEL=PATH`, two sweeps of deterministic evaluation
episodes (the same episodes, i.e. the same evaluation seed, for every policy and every point):
  gait   perturbation "gait", the HELD-OUT people's force at the harness, its transmission gain
         multiplied by each `--gain-scales` value (1 = the default gain, 0 = no force);
  push   perturbation "random", the push magnitude band U(5, 40) N multiplied by each
         `--push-scales` value.
Success = the episode reaches the time limit (`--steps` control steps) without a fall. Per variant:
mean +- std over seeds of the per-seed success rate (and of the normalised return).

Each point equals `mjx_guidedog.evaluate.evaluate_policy(policy, episodes, steps, perturb,
"heldout", gait_gain_scale=g, push_scale=p, dr, seed)` (perturb "gait" for the gait sweep,
"random" for the push sweep), but all points of both sweeps come from ONE jitted function
(see SweepEvaluator): the env runs perturbation "both" with the gain scale and the push band as
traced arguments, the push band x0 on the gait sweep's points and the gain x0 on the push sweep's. A zero gain or band adds an exactly zero force, and the samplers draw
from separate keys, so a point is the same episode set as the single-perturbation evaluation
(tests/test_experiments.py checks the gain-x1 point against paper_tables' evaluate_policy). One
compile per network shape instead of one per point and sweep; the policy is passed without its
static metadata so every seed of an architecture shares it.

Outputs in OUT_DIR: robustness.md (command, machine, device, seeds, wall times, tables),
robustness.png (two panels), robustness.json (every point's summary).

--tiny (CI, CPU): the runs of `paper_tables.py --tiny`, seeds 0 1, 8 episodes x 100 steps,
scales 0 1 3, XLA CPU at -O0, outputs in experiments/results/robustness_tiny/.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_tables as pt  # noqa: E402

TINY = {"runs_dir": pt.TINY["runs_dir"], "seeds": [0, 1], "episodes": pt.TINY["episodes"],
        "steps": pt.TINY["eval_steps"], "gain_scales": [0.0, 1.0, 3.0], "push_scales": [0.0, 1.0, 3.0],
        "out_dir": pt.HERE / "results" / "robustness_tiny"}
FULL = {"runs_dir": pt.FULL["runs_dir"], "seeds": [0, 1, 2], "episodes": 100, "steps": 600,
        "gain_scales": [0.0, 0.5, 1.0, 1.5, 2.0, 3.0], "push_scales": [0.0, 0.5, 1.0, 1.5, 2.0, 3.0],
        "out_dir": pt.HERE / "results" / "robustness"}
SWEEPS = (("gait", "gait-force gain scale (x default, held-out people)"),
          ("push", "push magnitude scale (x U(5, 40) N)"))


class SweepEvaluator:
    """`evaluate(policy, seed, gain_scales, push_scales) -> [summary dict per point]` with one
    compile per (evaluation env config, network shape): the scales are traced arguments."""

    def __init__(self, base_cfg, episodes: int, steps: int):
        import jax

        from mjx_guidedog.env import GuideDogEnv
        from mjx_guidedog.evaluation import make_evaluator
        from mjx_guidedog.motion import forward_speed

        self.base, self.episodes, self.steps = base_cfg, episodes, steps
        env = GuideDogEnv(base_cfg, num_envs=episodes)
        self.clip_speed = float(forward_speed(env.clip))

        def run(policy, key, gain_scale, push_scale):
            # A shallow copy of the concrete env whose perturber (a shallow copy too) has a traced
            # gain and push band: exactly what GuideDogEnv builds from PerturbConfig
            # (gait_gain_scale multiplies the gain; push_force_n is read by the sampler), nothing
            # shared is mutated. (An env cannot be built inside the trace: its constructor makes
            # numpy constants from jnp values.)
            pert = copy.copy(env.perturber)
            lo, hi = env.perturber.cfg.push_force_n
            pert.gain = env.perturber.gain * gain_scale
            pert.cfg = dataclasses.replace(env.perturber.cfg, push_force_n=(lo * push_scale, hi * push_scale))
            scaled = copy.copy(env)
            scaled.perturber = pert
            return make_evaluator(scaled, episodes, steps, lambda pol, obs, k: pol.act(obs))(policy, key)

        # one point per call, with exactly evaluate_policy's batch (episodes envs): vmapping the
        # points into one batch is faster on CPU but changes XLA's float rounding, and the rollouts
        # of falling policies are chaotic enough for that to flip marginal episodes
        self._run = jax.jit(run)

    def evaluate(self, policy, seed: int, gain_scales, push_scales) -> list[dict]:
        """One summary per (gain_scale, push_scale) pair, each with the same episodes (key)."""
        import jax
        import jax.numpy as jnp

        from mjx_guidedog.evaluation import summarize

        bare = policy.replace(meta_json="", source="", env_config=None)  # static fields out of the cache key
        key = jax.random.PRNGKey(seed)
        out = []
        for g, p in zip(gain_scales, push_scales):
            per = jax.device_get(self._run(bare, key, jnp.float32(g), jnp.float32(p)))
            out.append(summarize(per, clip_speed=self.clip_speed, max_step_reward=self.base.reward.max_step_reward,
                                 steps=self.steps))
        return out


def sweep_policy(policy, a, evaluators: dict) -> dict:
    """{"gait": {gain scale: summary}, "push": {push scale: summary}} for one policy."""
    from mjx_guidedog.evaluation import eval_env_config

    cfg = eval_env_config(policy.env_config, a.steps, "both", "heldout", a.dr)
    key = (cfg, policy.hidden, policy.obs_dim)
    if key not in evaluators:
        evaluators[key] = SweepEvaluator(cfg, a.episodes, a.steps)
    n_g = len(a.gain_scales)
    gains = list(a.gain_scales) + [0.0] * len(a.push_scales)  # gait points: no push; push points: no gait force
    pushes = [0.0] * n_g + list(a.push_scales)
    res = evaluators[key].evaluate(policy, a.eval_seed, gains, pushes)
    return {"gait": dict(zip(a.gain_scales, res[:n_g])), "push": dict(zip(a.push_scales, res[n_g:]))}


def plot(results: dict, a, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjx_guidedog.metrics import save_figure
    import numpy as np

    colors = dict(zip(pt.VARIANTS, ("tab:gray", "tab:blue", "tab:orange", "tab:green")))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    extra_styles = iter(("tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive"))
    for name, by_seed in results.items():
        color = colors.get(name) or next(extra_styles, "k")
        label = pt.VARIANT_LABELS.get(name, name)
        for ax, (sweep, xlabel) in zip(axes, SWEEPS):
            scales = a.gain_scales if sweep == "gait" else a.push_scales
            ys = np.asarray([[r[sweep][s]["success"]["mean"] for s in scales] for r in by_seed.values()])
            mean = ys.mean(0)
            std = ys.std(0, ddof=1) if len(ys) > 1 else np.zeros_like(mean)
            ls = "-" if name in pt.VARIANTS else "--"
            ax.plot(scales, mean, ls, marker="o", color=color, label=f"{label} ({len(ys)} seed{'s' * (len(ys) > 1)})")
            if len(ys) > 1:
                ax.fill_between(scales, np.clip(mean - std, 0, 1), np.clip(mean + std, 0, 1), color=color,
                                alpha=0.15, lw=0)
    for ax, (sweep, xlabel) in zip(axes, SWEEPS):
        ax.axvline(1.0, color="k", lw=0.8, ls=":")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(f"success rate (reaches {a.steps} steps)")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Robustness: {a.episodes} episodes x {a.steps} steps per point, mean over seeds, band +-1 std",
                 fontsize=10)
    fig.tight_layout()
    save_figure(fig, png)


def md_table(results: dict, sweep: str, scales, quantity: str, digits: int) -> str:
    lines = ["| policy | seeds | " + " | ".join(f"x{s:g}" for s in scales) + " |",
             "|---|---|" + "---|" * len(scales)]
    for name, by_seed in results.items():
        cells = []
        for s in scales:
            agg = pt.across_seeds([r[sweep][s][quantity]["mean"] for r in by_seed.values()])
            cells.append(f"{agg['mean']:.{digits}f} +- {agg['std']:.{digits}f}" if agg["n"] > 1
                         else f"{agg['mean']:.{digits}f}")
        lines.append(f"| {pt.VARIANT_LABELS.get(name, name)} | {', '.join(map(str, by_seed))} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true")
    p.add_argument("--runs-dir", type=Path, default=None)
    p.add_argument("--seeds", type=int, nargs="+", default=None)
    p.add_argument("--variants", nargs="+", choices=pt.VARIANTS, default=list(pt.VARIANTS))
    p.add_argument("--policy", action="append", default=[], metavar="LABEL=PATH",
                   help="an extra policy (anything mjx_guidedog.policy.load reads), repeatable")
    p.add_argument("--gain-scales", type=float, nargs="+", default=None)
    p.add_argument("--push-scales", type=float, nargs="+", default=None)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument("--dr", action="store_true", help="domain randomisation on")
    p.add_argument("--out-dir", type=Path, default=None)
    pt.add_run_argument(p)
    a = p.parse_args(argv)
    a.run_overrides = pt.parse_run_overrides(a.runs, p)
    pt.fill_unset(a, TINY if a.tiny else FULL)
    if a.episodes < 2 or a.steps < 1:
        p.error("--episodes must be >= 2 and --steps >= 1")
    if min(a.gain_scales + a.push_scales) < 0:
        p.error("scales must be >= 0")
    a.gain_scales, a.push_scales = sorted(set(a.gain_scales)), sorted(set(a.push_scales))
    a.extra = list(pt.parse_policy_args(a.policy, p).items())
    return a


def main(argv=None) -> int:
    t_start = time.time()
    a = parse_args(argv)
    cache = pt.setup_jax_env(a.tiny)
    machine = pt.machine_description()
    cache_at_start = pt.cache_note(cache)
    pt.enable_compile_cache(cache)
    from mjx_guidedog import policy as policy_lib

    runs = pt.read_policy_runs(a.runs_dir, a.variants, a.seeds, a.run_overrides)
    todo = [(v, s, d / "policy.msgpack") for v in a.variants for s, d in sorted(runs.get(v, {}).items())]
    todo += [(label, 0, path) for label, path in a.extra]
    if not todo:
        print(f"no policies under {a.runs_dir} (train them with experiments/paper_tables.py) and no --policy",
              file=sys.stderr)
        return 1
    policies = [(name, seed, path, policy_lib.load(path)) for name, seed, path in todo]  # validate all first
    config_diffs = pt.run_config_differences(runs)  # between the variants' runs (the --policy extras aside)
    evaluators: dict = {}
    results: dict = {}
    sources: dict = {}
    walls: dict = {}
    for name, seed, path, pol in policies:
        t0 = time.time()
        results.setdefault(name, {})[seed] = sweep_policy(pol, a, evaluators)
        sources.setdefault(name, {})[seed] = str(path)
        walls[f"{name}/s{seed}"] = time.time() - t0
        r = results[name][seed]
        print(f"  {name} s{seed}: success vs gain {[round(r['gait'][s]['success']['mean'], 2) for s in a.gain_scales]}, "
              f"vs push {[round(r['push'][s]['success']['mean'], 2) for s in a.push_scales]} ({walls[f'{name}/s{seed}']:.0f} s)",
              flush=True)
    png = a.out_dir / "robustness.png"
    plot(results, a, png)
    total = time.time() - t_start
    eval_device = pt.jax_description()
    missing = [f"{v}/s{s}" for v in a.variants for s in a.seeds if s not in runs.get(v, {})]
    note = ""
    if a.tiny or a.steps < 600:
        note = (f"\n**Tiny CPU numbers: short episodes (success = surviving {a.steps} control steps, "
                f"{a.steps * 0.033:.1f} s) and few of them; the variants' policies come from `{a.runs_dir}` (for "
                "`--tiny`, smoke-preset runs trained for seconds, which fall within a few steps). They show that "
                "the sweep runs, not how robust trained policies are; the full sweep needs the GPU-trained runs "
                "(`python experiments/robustness.py` after `python experiments/paper_tables.py --preset gpu`).**\n")
    md = ["# Robustness: success rate vs human gait force gain and vs push magnitude\n",
          "Beyond the paper (it reports returns under one force level). Success = the episode reaches the "
          f"time limit of {a.steps} control steps without a fall.\n{note}",
          f"Command: `{pt.command_line()}`\n",
          f"Machine: {machine}. Device: {eval_device}. {cache_at_start}; XLA_FLAGS "
          f"`{os.environ.get('XLA_FLAGS', '')}`.\n",
          f"Policies: {', '.join(f'{n} (seeds {list(b)})' for n, b in results.items())}, from `{a.runs_dir}`"
          + "".join(f", {v} seed {s} from `{d}`" for (v, s), d in sorted(a.run_overrides.items()))
          + (f" and {', '.join(f'{l}={p}' for l, p in a.extra)}" if a.extra else "")
          + (f"; missing: {', '.join(missing)}" if missing else "") + ". " + pt.config_note(*config_diffs) + "\n",
          f"Evaluation: {a.episodes} episodes x {a.steps} control steps per point, deterministic policy, evaluation "
          f"seed {a.eval_seed} (the same episodes for every policy and point), domain randomisation "
          f"{'on' if a.dr else 'off'}. Gait sweep: the held-out people's gait force at the harness, gain x scale, no pushes. "
          f"Push sweep: random pushes, magnitude band U(5, 40) N x scale, no gait force. Each point equals "
          "`evaluate_policy(..., perturb='gait', gait_gain_scale=g)` or `(..., perturb='random', push_scale=p)`; "
          "all points come from one jitted function (perturbation `both`, the scales traced; "
          f"{len(evaluators)} compiled function(s) in all).\n",
          f"Wall time: {total:.0f} s in all; per policy " + ", ".join(f"{k} {v:.0f} s" for k, v in walls.items()) + ".\n",
          "## Success rate vs gait-force gain scale (mean +- std over seeds)\n",
          md_table(results, "gait", a.gain_scales, "success", 2) + "\n",
          "## Success rate vs push magnitude scale (mean +- std over seeds)\n",
          md_table(results, "push", a.push_scales, "success", 2) + "\n",
          "## Normalised return vs gait-force gain scale\n",
          md_table(results, "gait", a.gain_scales, "normalized_return", 3) + "\n",
          "## Normalised return vs push magnitude scale\n",
          md_table(results, "push", a.push_scales, "normalized_return", 3) + "\n",
          "![robustness](robustness.png)\n"]
    pt.write_atomic(a.out_dir / "robustness.md", "\n".join(md))
    blob = {"command": pt.command_line(), "machine": machine, "device": eval_device, "compile_cache": cache_at_start, "episodes": a.episodes,
            "steps": a.steps, "eval_seed": a.eval_seed, "dr": a.dr, "tiny": a.tiny,
            "gain_scales": a.gain_scales, "push_scales": a.push_scales, "sources": sources,
            "results": {n: {str(s): {sw: {str(k): v for k, v in r[sw].items()} for sw in r} for s, r in b.items()}
                        for n, b in results.items()},
            "wall_time_s": {"total": total, "per_policy": walls}}
    pt.write_atomic(a.out_dir / "robustness.json", json.dumps(blob, indent=2))
    print("\n".join(md))
    print(f"wrote {a.out_dir}/robustness.md, robustness.png, robustness.json ({total:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
