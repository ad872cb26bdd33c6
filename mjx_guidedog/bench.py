"""Benchmarks that print a table (and write it as markdown under experiments/).

    python -m mjx_guidedog.bench env  [--sizes 1,16,64,256] [--steps 20] [--out FILE]
        control steps/s and physics steps/s of the full batched env step vs num_envs, the
        overhead ratio (full env step time / bare vmapped mjx.step x substeps, same model, same
        batch) and the first compile time of reset + step.
    python -m mjx_guidedog.bench redq [--batches 512,4096,16384] [--heads 10] [--critic-dtype float32|bfloat16] [--out FILE]
        critic updates/s and gradient samples/s (batch x updates/s) of one REDQ critic update
        (target from M = 2 heads, regression of all N heads, Polyak), the vmapped stacked
        ensemble vs a Python loop over per-head jitted updates, in the same run, with the update's
        dense-layer FLOPs and the TFLOP/s each path reaches. --critic-dtype: the critics' hidden
        layers compute in that dtype in both paths (redq.critic_dtype).
Timings: warm-up call first (compile excluded), then the median of repeated timed calls, each
ended with block_until_ready.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .errors import GuidedogInputError, cli_main


def _device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{d.device_kind}"


def _timeit(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def _ints(flag: str, text: str) -> list[int]:
    try:
        vals = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise GuidedogInputError(flag, f"{text!r} is not a comma-separated list of integers") from None
    if not vals or min(vals) < 1:
        raise GuidedogInputError(flag, "needs positive integers")
    return vals


# ----------------------------------------------------------------------------------------- env
def bench_env(sizes: list[int], steps: int, repeats: int = 3) -> tuple[list[dict], float]:
    from ._mjx import mjx

    from .env import BatchedEnv, EnvConfig, GuideDogEnv, PerturbConfig, RandomizationConfig

    cfg = EnvConfig(perturb=PerturbConfig(mode="both"), dr=RandomizationConfig(enabled=True))
    rows, compile_s = [], None
    for n in sizes:
        env = GuideDogEnv(cfg, num_envs=n)
        be = BatchedEnv(env, n)
        t0 = time.perf_counter()
        s = jax.block_until_ready(be.reset(jax.random.PRNGKey(0)))
        a = jnp.zeros((n, 12))
        s = jax.block_until_ready(be.step(s, a))
        first = time.perf_counter() - t0
        compile_s = first if compile_s is None else compile_s

        @jax.jit
        def many(s):
            return jax.lax.scan(lambda s, _: (jax.vmap(env.step)(s, a), None), s, None, length=steps)[0]

        s = jax.block_until_ready(many(s))
        t_env = _timeit(lambda: many(s), repeats) / steps

        mx = env.mx
        data = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), env.data0)
        ctrl = jnp.asarray(env.init_torque)

        @jax.jit
        def bare(d):
            def one(d):
                def sub(d, _):
                    return mjx.step(mx, d.replace(ctrl=ctrl)), None
                return jax.lax.scan(sub, d, None, length=env.n_substeps)[0]
            return jax.lax.scan(lambda d, _: (jax.vmap(one)(d), None), d, None, length=steps)[0]

        d = jax.block_until_ready(bare(data))
        t_bare = _timeit(lambda: bare(d), repeats) / steps
        rows.append(dict(num_envs=n, ctrl_steps_s=n / t_env, phys_steps_s=n * env.n_substeps / t_env,
                         bare_phys_steps_s=n * env.n_substeps / t_bare, overhead=t_env / t_bare,
                         first_compile_s=first))
        print(f"  num_envs={n}: {rows[-1]['ctrl_steps_s']:.0f} control steps/s, overhead {rows[-1]['overhead']:.3f}",
              flush=True)
    return rows, compile_s


def env_table(rows, compile_s, device: str) -> str:
    lines = [f"device: {device}; jax {jax.__version__}; env: perturb=both, DR on, 15 substeps of 0.0022 s",
             "", "| num_envs | control steps/s | physics steps/s | bare mjx.step physics steps/s | overhead ratio | first reset+step (s) |",
             "|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['num_envs']} | {r['ctrl_steps_s']:,.0f} | {r['phys_steps_s']:,.0f} | "
                     f"{r['bare_phys_steps_s']:,.0f} | {r['overhead']:.3f} | {r['first_compile_s']:.1f} |")
    lines += ["", f"first compile of reset + step (smallest batch): {compile_s:.1f} s"]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- redq
def _mlp_flops(sizes: list[int]) -> int:
    """Multiply-add FLOPs (2 per weight) of one forward pass of one sample through dense layers."""
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))


def critic_update_flops(heads: int, batch: int, obs_dim: int, act_dim: int, critic_hidden, actor_hidden,
                        subset: int = 2) -> int:
    """Dense-layer FLOPs of one REDQ critic update (the same arithmetic in both benchmarked paths):
    the actor's forward pass on the next observations, `subset` target heads forward, and all
    `heads` critics forward + backward (backward = 2x forward: the gradients of weights and of
    layer inputs). Bias adds, activations and the Adam step (~10 FLOPs per parameter, < 0.1% here)
    are left out, so achieved FLOP/s from it are a slight underestimate."""
    critic = _mlp_flops([obs_dim + act_dim, *critic_hidden, 1])
    actor = _mlp_flops([obs_dim, *actor_hidden, 2 * act_dim])
    return batch * (actor + subset * critic + 3 * heads * critic)


def bench_redq(batches: list[int], heads: int, updates: int = 10, repeats: int = 5,
               critic_dtype: str = "float32") -> list[dict]:
    import optax

    from .agents import networks as nets
    from .agents.redq import REDQ, REDQConfig
    from .agents.replay import Transition

    obs_dim, act_dim = 160, 12
    rows = []
    for B in batches:
        agent = REDQ(REDQConfig(num_critics=heads, batch_size=B, critic_dtype=critic_dtype), obs_dim, act_dim)
        st = agent.init(jax.random.PRNGKey(0))
        k = jax.random.PRNGKey(1)
        batch = Transition(obs=jax.random.normal(k, (B, obs_dim)), action=jax.random.uniform(k, (B, act_dim), minval=-1, maxval=1),
                           reward=jax.random.uniform(k, (B,)), next_obs=jax.random.normal(jax.random.fold_in(k, 1), (B, obs_dim)),
                           discount=jnp.ones(B))

        @jax.jit
        def vmapped(st, key):
            def body(st, k):
                return agent.critic_step(st, batch, k)[0], None
            return jax.lax.scan(body, st, jax.random.split(key, updates))[0]

        st = jax.block_until_ready(vmapped(st, k))
        t_v = _timeit(lambda: vmapped(st, k), repeats) / updates

        # the same update with a Python list of per-head parameter trees and per-head jitted calls
        critic, actor_net = agent.critic_net, agent.actor_net
        head_params = [jax.tree_util.tree_map(lambda x: x[i], st.critic) for i in range(heads)]
        target_params = [jax.tree_util.tree_map(lambda x: x[i], st.critic_target) for i in range(heads)]
        tx = optax.adam(3e-4)
        head_opt = [tx.init(p) for p in head_params]

        @jax.jit
        def next_action(actor, key):
            return nets.sample_action(actor_net, actor, batch.next_obs, key)

        @jax.jit
        def q_head(p, a):
            return critic.apply(p, batch.next_obs, a)

        @jax.jit
        def head_update(p, tp, o, y):
            loss, g = jax.value_and_grad(lambda p: jnp.mean(jnp.square(critic.apply(p, batch.obs, batch.action) - y)))(p)
            u, o = tx.update(g, o, p)
            p = optax.apply_updates(p, u)
            return p, optax.incremental_update(p, tp, 5e-3), o

        rng = np.random.default_rng(0)

        def loop_update():
            nonlocal head_params, target_params, head_opt
            a, logp = next_action(st.actor, k)
            idx = rng.choice(heads, 2, replace=False)
            q = jnp.minimum(q_head(target_params[idx[0]], a), q_head(target_params[idx[1]], a))
            y = batch.reward + 0.95 * batch.discount * (q - 0.1 * logp)
            out = [head_update(head_params[i], target_params[i], head_opt[i], y) for i in range(heads)]
            head_params = [o[0] for o in out]
            target_params = [o[1] for o in out]
            head_opt = [o[2] for o in out]
            return head_params[-1]

        jax.block_until_ready(loop_update())
        t_l = _timeit(lambda: [loop_update() for _ in range(updates)][-1], repeats) / updates
        flops = critic_update_flops(heads, B, obs_dim, act_dim, agent.cfg.critic_hidden, agent.cfg.actor_hidden,
                                    agent.cfg.subset_size)
        rows.append(dict(batch=B, heads=heads, vmapped_ups=1 / t_v, loop_ups=1 / t_l, ratio=t_l / t_v, flops=flops,
                         critic_hidden=list(agent.cfg.critic_hidden), critic_dtype=critic_dtype))
        print(f"  batch {B}: vmapped {1 / t_v:.1f} updates/s, loop {1 / t_l:.1f} updates/s", flush=True)
    return rows


def _sig(x: float, digits: int = 3) -> str:
    """x to `digits` significant figures, no exponent: a CPU's 0.002 TFLOP/s must not print as 0.00."""
    if x <= 0 or not math.isfinite(x):
        return f"{x:.2f}"
    return f"{x:,.{max(0, digits - 1 - math.floor(math.log10(x)))}f}"


def redq_table(rows, device: str) -> str:
    hidden = rows[0]["critic_hidden"] if rows else []
    dtype = rows[0]["critic_dtype"] if rows else "float32"
    lines = [f"device: {device}; jax {jax.__version__}; critic MLP {hidden} (hidden layers compute in {dtype}, both "
             f"paths), obs 160, action 12, target min over M = 2",
             "", "| N heads | batch | vmapped critic updates/s | vmapped gradient samples/s | Python-loop updates/s | "
                 "Python-loop samples/s | speed-up | GFLOP per update | vmapped TFLOP/s | Python-loop TFLOP/s |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['heads']} | {r['batch']} | {r['vmapped_ups']:,.1f} | {r['vmapped_ups'] * r['batch']:,.0f} | "
                     f"{r['loop_ups']:,.1f} | {r['loop_ups'] * r['batch']:,.0f} | {r['ratio']:.1f}x | {r['flops'] / 1e9:,.2f} | "
                     f"{_sig(r['vmapped_ups'] * r['flops'] / 1e12)} | {_sig(r['loop_ups'] * r['flops'] / 1e12)} |")
    lines += ["", "FLOPs: dense layers only (`bench.critic_update_flops`: actor forward on the next observations, "
              "M target heads forward, N critics forward + backward at 2x forward), the same arithmetic in both paths; "
              "where the Python loop already runs at a large fraction of the device's matmul rate, no fusion over "
              "heads can be many times faster."]
    return "\n".join(lines)


@cli_main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mjx_guidedog.bench", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    pe = sub.add_parser("env")
    pe.add_argument("--sizes", default=None, help="num_envs list (default: CPU 1,16,64,256; GPU 1024,4096,8192,16384)")
    pe.add_argument("--steps", type=int, default=20)
    pe.add_argument("--out", type=Path, default=None)
    pr = sub.add_parser("redq")
    pr.add_argument("--batches", default="512,4096,16384")
    pr.add_argument("--heads", type=int, default=10)
    pr.add_argument("--critic-dtype", default="float32",
                    help="compute dtype of the critics' hidden layers in both paths: float32 or bfloat16")
    pr.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    dev = _device()
    gpu = jax.default_backend() != "cpu"
    if args.what == "env":
        sizes = _ints("--sizes", args.sizes or ("1024,4096,8192,16384" if gpu else "1,16,64,256"))
        if args.steps < 1:
            raise GuidedogInputError("--steps", "must be >= 1")
        rows, c = bench_env(sizes, args.steps)
        table = env_table(rows, c, dev)
    else:
        if args.heads < 2:
            raise GuidedogInputError("--heads", "must be >= 2 (the target uses 2 heads)")
        from .agents.redq import CRITIC_DTYPES

        if args.critic_dtype not in CRITIC_DTYPES:
            raise GuidedogInputError("--critic-dtype", f"must be one of {', '.join(CRITIC_DTYPES)}, not {args.critic_dtype!r}")
        table = redq_table(bench_redq(_ints("--batches", args.batches), args.heads,
                                      critic_dtype=args.critic_dtype), dev)
    cmd = "python -m mjx_guidedog.bench " + " ".join(argv if argv is not None else sys.argv[1:])
    text = f"# bench {args.what}\n\nCommand: `{cmd}`\n\n{table}\n"
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_name(args.out.name + ".tmp")
        tmp.write_text(text)
        tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
