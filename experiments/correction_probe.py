"""Can a correction of the residual's size move the base the way the person asks at all?

    python experiments/correction_probe.py [--run RESIDUAL_RUN] [--base POLICY] [--scale 0.1] [--basis constant|phase] [--population 24]
        [--episodes-per-candidate 32] [--iterations 8] [--episodes 100] [--steps 165] [--seed 0]
        [--out-dir DIR] [--tiny]

Every residual trained at the 3 N cap with its correction capped at 0.1 action units learned the
same intent-blind correction (slow down, turn right), even when it was given the true intent
(experiments/results/STAGE3_LOG.md). This script asks whether the fault is in the learning or in
the authority: it searches, open loop, for the best *constant* correction per intent and measures
what that is worth. While a feedback force acts, the controller adds scale * delta[intent] to the
frozen base's action (controllers.compose, clipped to [-1, 1]; delta in [-1, 1]^12, so at most
`--scale` per joint, the residual's cap), reading the intent from the simulator's perturbation state
and gating on the feedback interval itself: an oracle no deployed residual has, and a restricted
one, so what it reaches is a lower bound on what a residual of that size could reach with perfect
input. `--basis constant`: the same offset at every phase of the stride (12 numbers per intent);
`--basis phase`: delta = d0 + d1 sin(phi) + d2 cos(phi), phi the phase of the reference clip (one
0.633 s pace stride per clip loop, GuideDogEnv.clip_time), clipped to [-1, 1] (36 numbers per
intent): legged robots turn by timing their steps, which a constant offset cannot do.

Search: the cross-entropy method, per intent. Each iteration samples `--population` candidates
(candidate 0 is the current mean), runs `--episodes-per-candidate` follow episodes per candidate
(the intent is drawn per episode, so about a quarter of them score each intent's delta), scores
(candidate, intent) by the mean motion along the command minus FALL_PENALTY per episode that ends
early, and refits the mean and std to the best quarter. Episodes: the follow evaluation
(mjx_guidedog/follow_eval.py: 1 s walking, then 4 s of one reactive intent, DR off, deterministic
base) in the residual run's env (`--run`: its config.json, as experiments/follow_compare.py reads it;
default the 3 N cap run), new episodes every iteration. `--base`: another pre-trained policy (a
policy.msgpack with the same 160-D observation) in place of the run's own base, to ask the same
question of another gait in the same episodes.

Then the final evaluation, on the same `--episodes` episodes (key `--seed`, those of
follow_compare.py) for: the base alone; "constant per intent" (the search's mean delta for the
acting intent); "constant, intent-blind" (one delta for every intent: the mean of the four,
what a residual that cannot tell the intents apart could do at best with a constant); and
"twists mirrored" (each twist gets the mirror image of the other twist's delta: left and right legs
swapped, hip abduction negated, and for the phase basis half a stride later, the pace gait's
left-right shift): whether the authority found for one turn direction exists for the other; and
"the base's mirror image" (M pi(M s), no correction): in a symmetric env its twist rows are the
base's swapped, so where they are not, the asymmetry is the env's, not the gait's.

Outputs in OUT_DIR: correction_probe.md (command, machine, device, wall time, tables),
correction_probe.png (search progress per intent; the final per-intent motion; the deltas per
joint), correction_probe.json. --tiny (CI, CPU): 4 candidates x 2 episodes, 1 iteration, 60 steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_tables as pt  # noqa: E402

RUN = pt.HERE / "results" / "residual_cpu_walking_w16_cap3_vel1_scale01_oracle"
FULL = {"population": 24, "episodes_per_candidate": 32, "iterations": 8, "episodes": 100, "steps": 165,
        "out_dir": pt.HERE / "results" / "correction_probe"}
TINY = {"population": 4, "episodes_per_candidate": 2, "iterations": 1, "episodes": 4, "steps": 60,
        "out_dir": Path("runs") / "correction_probe_tiny"}
INTENTS = ("pull_back", "push_forward", "twist_left", "twist_right")
# per episode that ends early, in the intent's own units of motion along the command (m/s or rad):
# larger than any along-command value seen in the follow evaluations (|along| < 1), so no amount of
# motion buys a fall
FALL_PENALTY = 1.0
ELITE_FRACTION = 0.25
STD_FLOOR = 0.05  # keeps the search from collapsing on noise (delta units, of [-1, 1])


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--tiny", action="store_true", help="CPU-sized CI version")
    p.add_argument("--run", type=Path, default=RUN,
                   help="a --stage residual run directory whose env (and base policy) the probe uses")
    p.add_argument("--base", type=Path, default=None,
                   help="a policy.msgpack to probe instead of the run's own base policy (same env)")
    p.add_argument("--scale", type=float, default=None, help="largest correction per joint (action units; 0.1)")
    p.add_argument("--basis", choices=("constant", "phase"), default=None,
                   help="constant offset per intent, or phase-locked to the reference stride (see above)")
    p.add_argument("--init-std", type=float, default=0.5, help="the search's first std (delta units)")
    p.add_argument("--population", type=int, default=None, help="candidates per iteration (>= 4)")
    p.add_argument("--episodes-per-candidate", type=int, default=None)
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--episodes", type=int, default=None, help="episodes of the final evaluation")
    p.add_argument("--steps", type=int, default=None, help="control steps per episode (165 = 1 s + 4 s feedback)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--from-json", type=Path, default=None,
                   help="skip the search: evaluate the deltas of an earlier correction_probe.json (its run, basis "
                        "and scale; leave --run, --basis, --scale out)")
    p.add_argument("--final-cap", type=float, default=None,
                   help="feedback force cap (N) of the final evaluation only (default: the run's; 0 = the intents' "
                        "timing and the gate with no force at all)")
    p.add_argument("--out-dir", type=Path, default=None)
    a = p.parse_args(argv)
    pt.fill_unset(a, TINY if a.tiny else FULL)
    a.source = None
    if a.from_json is not None:
        if a.basis is not None or a.scale is not None or a.run != RUN:
            p.error("--from-json takes the run, basis and scale from the file: leave --run, --basis, --scale out")
        try:
            src = json.loads(a.from_json.read_text())
            a.basis, a.scale, a.run, a.source = src["basis"], float(src["scale"]), pt.REPO / src["run"], src
            if src["basis"] not in ("constant", "phase"):
                raise ValueError(f"unknown basis {src['basis']!r}")
            if np.asarray(src["mean_delta"]).shape != (4, basis_size(a.basis), 12):
                raise ValueError("mean_delta has the wrong shape")
        except (OSError, ValueError, KeyError, TypeError) as e:
            p.error(f"--from-json: {a.from_json} is not a readable correction_probe.json ({type(e).__name__}: {e})")
    a.basis = a.basis or "constant"
    a.scale = 0.1 if a.scale is None else a.scale
    if a.base is not None and not a.base.is_file():
        p.error(f"--base: {a.base} is not a file (a policy.msgpack)")
    if a.final_cap is not None and not 0 <= a.final_cap <= 100:
        p.error("--final-cap must be in [0, 100] N")
    if not 0 < a.scale <= 1:
        p.error("--scale must be in (0, 1] (action units)")
    if not 0 < a.init_std <= 2:
        p.error("--init-std must be in (0, 2]")
    if a.population < 4 or a.episodes_per_candidate < 1 or a.iterations < 1 or a.episodes < 1:
        p.error("--population must be >= 4 and --episodes-per-candidate, --iterations, --episodes >= 1")
    if a.steps < 40:
        p.error("--steps must be >= 40 (the feedback begins after 1 s = 30 steps)")
    if not (a.run / "config.json").is_file():  # only its env and base are read, not its weights
        p.error(f"--run: {a.run} has no config.json (a --stage residual run directory)")
    return a


class OracleCorrection:
    """Base policy + scale * delta[env, intent](phase) while the feedback acts (the oracle gate).
    table (E, 4, B, 12): B = 1 a constant offset, B = 3 the coefficients of [1, sin phi, cos phi]
    with phi the reference clip's phase."""

    def __init__(self, env, policy, table, scale: float):
        self.env, self.policy, self.table, self.scale = env, policy, table, scale

    def init(self, num_envs):
        return None

    def base_action(self, carry, state):
        return self.policy.act(state.obs[..., : self.policy.obs_dim])

    def act(self, carry, state, key):
        import jax.numpy as jnp

        from mjx_guidedog.controllers import compose

        ex = state.info["env"]
        fb = ex.perturb.feedback
        coef = jnp.take_along_axis(self.table, fb.intent[:, None, None, None], 1)[:, 0]  # (E, B, 12)
        phi = 2 * jnp.pi * self.env.clip_time(ex, state.info["steps"]) / self.env.clip_duration
        basis = jnp.stack([jnp.ones_like(phi), jnp.sin(phi), jnp.cos(phi)], -1)[:, : coef.shape[1]]
        delta = jnp.clip(jnp.einsum("eb,ebj->ej", basis, coef), -1.0, 1.0)
        return compose(self.base_action(carry, state), delta, fb.interval.active.astype(jnp.float32), self.scale, True)

    def observe(self, carry, state):
        return carry, state


TERMS = ("1", "sin", "cos")  # the phase basis, in OracleCorrection's order


def basis_size(basis: str) -> int:
    return 1 if basis == "constant" else len(TERMS)


def mirror(coef):
    """(..., B, 12) coefficients -> those of the mirror-image correction about the sagittal plane:
    FR <-> FL and RR <-> RL swapped, hip abduction negated (the A1's abduction axes all point
    forward and its default abduction is 0), and the sin / cos terms negated (phi + pi: in a pace
    the left legs move half a stride after the right ones)."""
    import numpy as np

    from mjx_guidedog.mirror import JOINT_SIGN, LEG_SWAP

    out = np.asarray(coef)[..., LEG_SWAP] * JOINT_SIGN
    out[..., 1:, :] *= -1.0
    return out


def scores(per: dict, cand, population: int, steps: int):
    """(population, 4) mean along-command - FALL_PENALTY * fell, NaN where no episode of that
    candidate reached that intent's feedback; and the episode counts."""
    import numpy as np

    has = per["feedback_steps"] > 0
    value = per["along_command"] - FALL_PENALTY * (per["episode_length"] < steps)
    s, n = np.zeros((population, 4)), np.zeros((population, 4))
    np.add.at(s, (cand[has], per["intent"][has]), value[has])
    np.add.at(n, (cand[has], per["intent"][has]), 1)
    with np.errstate(invalid="ignore"):
        return s / n, n


def search(a, env, pol, log):
    """CEM over (4, B, 12) coefficients; returns (mean (4, B, 12), history list)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_guidedog import follow_eval
    from mjx_guidedog.progress import Progress

    E = a.population * a.episodes_per_candidate
    cand = np.arange(E) % a.population

    @jax.jit
    def run(key, table):
        return follow_eval.make_follow_eval(env, OracleCorrection(env, pol, table, a.scale), E, a.steps)(key)

    rng = np.random.default_rng(a.seed)
    shape = (4, basis_size(a.basis), 12)
    mean, std = np.zeros(shape), np.full(shape, a.init_std)
    history = []
    n_elite = max(1, int(round(ELITE_FRACTION * a.population)))
    bar = Progress(a.iterations, unit="iterations", desc="correction search")
    for it in range(a.iterations):
        deltas = np.clip(mean + std * rng.standard_normal((a.population,) + shape), -1.0, 1.0)
        deltas[0] = mean
        per = jax.device_get(run(jax.random.PRNGKey(1000 + a.seed * 100 + it), jnp.asarray(deltas[cand], jnp.float32)))
        per = {k: np.asarray(v) for k, v in per.items()}
        sc, n = scores(per, cand, a.population, a.steps)
        entry = {"iteration": it, "mean_score": sc[0].tolist(), "best_score": np.nanmax(sc, 0).tolist(),
                 "mean_episodes": n[0].tolist(), "std": std.mean((1, 2)).tolist(),
                 "fell_rate": float((per["episode_length"] < a.steps).mean())}
        for i in range(4):
            ok = ~np.isnan(sc[:, i])
            elite = np.argsort(-np.where(ok, sc[:, i], -np.inf))[: min(n_elite, int(ok.sum()))]
            if len(elite):
                mean[i] = deltas[elite, i].mean(0)
                std[i] = np.maximum(deltas[elite, i].std(0), STD_FLOOR) if len(elite) > 1 else std[i]
        entry["new_mean"] = mean.tolist()
        history.append(entry)
        log(f"iteration {it}: mean-candidate score " + ", ".join(f"{n_}={s:+.3f}" for n_, s in zip(INTENTS, sc[0]))
            + "; best " + ", ".join(f"{s:+.3f}" for s in np.nanmax(sc, 0)) + f"; fell {entry['fell_rate']:.2f}")
        bar.update(1, fell=entry["fell_rate"])
    bar.close()
    return mean, history


class MirrorImage:
    """The base's mirror-image policy M_a pi(M_o s), no correction (mjx_guidedog.mirror): in a
    left-right symmetric env its twist-left row is the base's twist-right row and back, up to
    episode noise; where they are not, the env (or its force) is not symmetric."""

    def __init__(self, env, policy):
        self.env, self.policy = env, policy

    def init(self, num_envs):
        return None

    def act(self, carry, state, key):
        from mjx_guidedog.mirror import mirrored_act

        return mirrored_act(self.policy, state.obs)

    def observe(self, carry, state):
        return carry, state


def final_eval(a, env_cfg, pol, mean):
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_guidedog import follow_eval
    from mjx_guidedog.controllers import PolicyController
    from mjx_guidedog.env import GuideDogEnv

    if a.final_cap is not None:
        env_cfg = dataclasses.replace(env_cfg, perturb=dataclasses.replace(
            env_cfg.perturb, feedback_force_n=(a.final_cap, a.final_cap)))
    env = GuideDogEnv(follow_eval.follow_env_config(env_cfg, a.steps), num_envs=a.episodes)
    blind = np.broadcast_to(mean.mean(0), mean.shape)
    mirrored = mean.copy()
    mirrored[2], mirrored[3] = mirror(mean[3]), mirror(mean[2])  # twist left <- mirror(twist right) and back
    table = lambda m: jnp.broadcast_to(jnp.asarray(m, jnp.float32), (a.episodes,) + mean.shape)
    rollout = lambda make: follow_eval.make_params_follow_eval(env, make, a.episodes, a.steps)  # noqa: E731
    oracle = rollout(lambda t: OracleCorrection(env, pol, t, a.scale))  # the three tables: one compile
    runs = {"base": (rollout(lambda _: PolicyController(env, pol)), None),
            f"{a.basis} per intent": (oracle, table(mean)),
            f"{a.basis}, intent-blind": (oracle, table(blind)),
            f"{a.basis}, twists mirrored": (oracle, table(mirrored)),
            "the base's mirror image": (rollout(lambda _: MirrorImage(env, pol)), None)}
    out = {}
    for label, (run, params) in runs.items():  # the same episodes (key) for every controller
        per = jax.device_get(run(params, jax.random.PRNGKey(a.seed)))
        out[label] = follow_eval.finite(follow_eval.follow_summary(per, a.steps))
        per_intent = {}
        p = {k: np.asarray(v) for k, v in per.items()}
        has = p["feedback_steps"] > 0
        for i, name in enumerate(INTENTS):
            m = has & (p["intent"] == i)
            per_intent[name] = float(p["followed"][m].mean()) if m.any() else None
        out[label]["followed_by_intent"] = per_intent
    return out


def _num(x, fmt: str) -> str:
    return "n/a" if x is None else format(x, fmt)


def plot(history, results, mean, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from mjx_guidedog.metrics import save_figure
    from mjx_guidedog.robot import JOINT_NAMES

    nan = lambda x: float("nan") if x is None else x
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
    its = [h["iteration"] for h in history]
    for i, name in enumerate(INTENTS):
        line, = axes[0].plot(its, [h["mean_score"][i] for h in history], "o-", label=name.replace("_", " "))
        axes[0].plot(its, [h["best_score"][i] for h in history], ":", color=line.get_color())
    axes[0].set(title="search: mean candidate (solid), best (dotted)", xlabel="iteration",
                ylabel="along the command - fall penalty")
    axes[0].legend(fontsize=8)
    x = np.arange(len(INTENTS))
    width = 0.8 / len(results)
    for k, (label, s) in enumerate(results.items()):
        off = (k - (len(results) - 1) / 2) * width
        axes[1].bar(x + off, [nan(s[f"{n}_along"]) for n in INTENTS], width, label=label)
    axes[1].set_xticks(x, [n.replace("_", " ") for n in INTENTS])
    axes[1].axhline(0, color="k", lw=0.8)
    axes[1].set(title="final: motion along the command (m/s; twist: rad)")
    axes[1].legend(fontsize=8)
    b = mean.shape[1]  # rows: intent x basis term
    im = axes[2].imshow(mean.reshape(4 * b, 12), cmap="coolwarm", vmin=-1, vmax=1, aspect="auto")
    axes[2].set_yticks(np.arange(4 * b), [n.replace("_", " ") + (f" ({t})" if b > 1 else "")
                                          for n in INTENTS for t in TERMS[:b]], fontsize=7 if b > 1 else 10)
    axes[2].set_xticks(np.arange(12), [j.replace("_joint", "") for j in JOINT_NAMES], rotation=60, fontsize=7)
    axes[2].set(title="correction per intent (x scale)")
    fig.colorbar(im, ax=axes[2])
    for ax in axes[:2]:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure(fig, png)


def main(argv=None) -> int:
    t0 = time.time()
    a = parse_args(argv)
    from mjx_guidedog import follow_eval, policy as policy_lib
    from mjx_guidedog.env import GuideDogEnv
    from mjx_guidedog.robot import JOINT_NAMES

    import follow_compare

    machine, device = pt.machine_description(), pt.jax_description()
    env_cfg, init = follow_compare.residual_env(a.run)
    if a.source is not None and a.base is None and a.source.get("policy"):
        init = pt.REPO / a.source["policy"]  # the base the deltas were searched on
    try:
        pol = policy_lib.load(init if a.base is None else a.base)
        own = policy_lib.load(init) if a.base is not None else pol
    except Exception as e:  # noqa: BLE001 - any unreadable file: one line, exit 2
        print(f"error: base policy could not be loaded ({type(e).__name__}: {e})", file=sys.stderr)
        return 2
    if pol.obs_dim != own.obs_dim:
        print(f"error: --base {a.base} reads {pol.obs_dim} observations, the run's base {own.obs_dim}", file=sys.stderr)
        return 2
    init = init if a.base is None else a.base
    if a.source is None:
        env = GuideDogEnv(follow_eval.follow_env_config(env_cfg, a.steps),
                          num_envs=a.population * a.episodes_per_candidate)
        lines_log = []
        mean, history = search(a, env, pol, lambda s: (print(s, flush=True), lines_log.append(s)))
    else:  # the search of an earlier run, evaluated again (e.g. at another --final-cap)
        mean, history = np.asarray(a.source["mean_delta"], np.float64), a.source["history"]
        lines_log = a.source.get("search_log", [f"(the search of {pt.repo_path(a.from_json)})"])
    results = final_eval(a, env_cfg, pol, mean)
    wall = time.time() - t0
    a.out_dir.mkdir(parents=True, exist_ok=True)
    plot(history, results, mean, a.out_dir / "correction_probe.png")
    cap = env_cfg.perturb.feedback_force_n
    final_cap = "the same" if a.final_cap is None else f"feedback force {a.final_cap:g} N"
    searched = (f"{a.iterations} iterations x {a.population} candidates x {a.episodes_per_candidate} episodes"
                if a.source is None else f"the deltas of `{pt.repo_path(a.from_json)}` (not searched again)")
    kind = "constant" if a.basis == "constant" else "stride-phase-locked"
    lines = [f"# What a {kind} correction of the residual's size can do (open-loop probe)", "",
             *pt.run_header(machine, device, wall),
             f"Base `{pt.repo_path(Path(init))}`, env of `{pt.repo_path(a.run)}` (feedback force {cap[0]:g}-{cap[1]:g} N, "
             f"the person's arm filter {env_cfg.perturb.feedback_arm_tau_s} s, DR off). Correction: scale "
             f"{a.scale:g} x delta[intent] ({a.basis} basis) added to the base's action while the feedback acts (the "
             "intent and the gate read from the simulator: an oracle). Search: cross-entropy method, "
             f"{searched} (score = motion along the command - {FALL_PENALTY:g} per early ending). Final evaluation "
             f"({final_cap}): {a.episodes} episodes of {a.steps} steps, seed {a.seed}, the same episodes for every row "
             "(experiments/correction_probe.py).", "",
             "| controller | mean handle force (N) | moved the commanded way | ended early | "
             + " | ".join(f"{n.replace('_', ' ')}: along / followed" for n in INTENTS) + " |",
             "|---|---|---|---|" + "---|" * len(INTENTS)]
    for label, s in results.items():
        per_intent = " | ".join(f"{_num(s[f'{n}_along'], '+.3f')} / {_num(s['followed_by_intent'][n], '.2f')}"
                                for n in INTENTS)
        lines.append(f"| {label} | {_num(s['force']['mean'], '.2f')} | {_num(s['followed_rate'], '.2f')} | "
                     f"{_num(s['fell_rate'], '.2f')} | {per_intent} |")
    lines += ["", "Along the command: pull / push in m/s of velocity change the way the hand moves, twist in rad "
              "of heading change the way it pulls (> 0 = followed).", "",
              "Search log (score of the mean candidate per intent; best candidate):", "", "```", *lines_log, "```", "",
              "The correction per intent found (delta coefficients, x scale per joint"
              + ("" if a.basis == "constant" else "; delta = c1 + csin sin(phi) + ccos cos(phi)") + "):", "",
              "| intent | " + " | ".join(j.replace("_joint", "") for j in JOINT_NAMES) + " |", "|---|" + "---|" * 12]
    for i, n in enumerate(INTENTS):
        for k in range(mean.shape[1]):
            label = n if mean.shape[1] == 1 else f"{n} ({TERMS[k]})"
            lines.append(f"| {label} | " + " | ".join(f"{v:+.2f}" for v in mean[i, k]) + " |")
    lines += ["", "![correction probe](correction_probe.png)", ""]
    (a.out_dir / "correction_probe.md").write_text("\n".join(lines))
    (a.out_dir / "correction_probe.json").write_text(json.dumps(
        {"command": pt.command_line(), "machine": machine, "device": device, "wall_s": wall,
         "run": pt.repo_path(a.run), "policy": pt.repo_path(Path(init)), "scale": a.scale, "basis": a.basis, "init_std": a.init_std,
         "population": a.population, "episodes_per_candidate": a.episodes_per_candidate, "iterations": a.iterations,
         "episodes": a.episodes, "steps": a.steps, "seed": a.seed, "fall_penalty": FALL_PENALTY,
         "from_json": None if a.source is None else pt.repo_path(a.from_json), "final_cap": a.final_cap,
         "history": history, "search_log": lines_log, "mean_delta": mean.tolist(), "results": results}, indent=2))
    print(f"wrote {a.out_dir / 'correction_probe.md'} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
