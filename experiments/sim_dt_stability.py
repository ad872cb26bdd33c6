"""Is the physics step stable? Standing and open-loop replay at several (sim_dt, substeps).

For each choice of physics step (the control period stays 0.033 s):
  * standing: zero action (PD to the default pose through the full control pipeline) for 10 s in
    MJX: trunk height drift and final height;
  * open-loop replay: the clip's joint angles as targets through the pipeline, from the settled
    default pose, at 32 start phases spread over one cycle; time until a non-foot part touches the
    ground (knee or trunk, env termination "contact"), capped at 6 s; any NaN/explosion counted.
An open-loop pace is passively unstable (nothing balances the roll), so replay falls eventually
at any step size; what matters is how a step compares with FT's fine step (0.001 s x 33). The
project's default, 0.0022 s x 15, was chosen from this table.

    python experiments/sim_dt_stability.py      # writes experiments/sim_dt_stability.md
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjx_guidedog.env import ControlConfig, EnvConfig, EpisodeConfig, GuideDogEnv, control
from mjx_guidedog.motion import frame_at

CHOICES = [(0.0033, 10), (0.0022, 15), (0.00165, 20), (0.001, 33)]
PHASES = 32
HORIZON = 182  # control steps = 6.0 s


def run(sim_dt: float, n: int):
    # root position/rotation limits off: only physical falls end the replay here
    cfg = EnvConfig(control=ControlConfig(sim_dt=sim_dt, n_substeps=n),
                    episode=EpisodeConfig(max_steps=10_000, max_root_pos_error=1e9, max_root_rot_error=1e9))
    env = GuideDogEnv(cfg, num_envs=PHASES)
    clip_t = env.clip_duration
    phases = jnp.linspace(0.0, clip_t, PHASES, endpoint=False)

    def replay_action(s):
        ex = s.info["env"]
        return control.target_to_action(frame_at(env.clip, ex.t_ref0 + (s.info["steps"] + 1) * env.ctrl_dt).joints)

    @jax.jit
    def rollouts(key):
        s = jax.vmap(lambda k, p: env.reset(k, start_phase=p))(jax.random.split(key, PHASES), phases)

        def body(s, _):
            s = jax.vmap(env.step)(s, jax.vmap(replay_action)(s))
            return s, (s.metrics["fail/contact"], s.metrics["unstable"])

        _, (contact, unstable) = jax.lax.scan(body, s, None, length=HORIZON)
        return contact, unstable

    @jax.jit
    def stand(key):
        s = env.reset(key)

        def body(s, _):
            s = env.step(s, jnp.zeros(12))
            return s, s.pipeline_state.qpos[2]

        _, z = jax.lax.scan(body, s, None, length=int(round(10.0 / env.ctrl_dt)))
        return z

    t0 = time.time()
    contact, unstable = jax.block_until_ready(rollouts(jax.random.PRNGKey(0)))
    z = np.asarray(stand(jax.random.PRNGKey(1)))
    wall = time.time() - t0
    contact = np.asarray(contact)
    first = np.where(contact.any(0), contact.argmax(0) + 1, HORIZON) * env.ctrl_dt
    return dict(sim_dt=sim_dt, n=n, stand_final=float(z[-1]), stand_drift=float(z[30:].max() - z[30:].min()),
                survival=first, unstable=int(np.asarray(unstable).sum()), wall=wall)


def main() -> int:
    rows = [run(dt, n) for dt, n in CHOICES]
    out = Path(__file__).with_suffix(".md")
    lines = [
        "# Physics step stability: standing and open-loop replay",
        "",
        f"Command: `python experiments/sim_dt_stability.py` on the 2-core CPU dev machine "
        f"({platform.processor() or platform.machine()}, jax {jax.__version__}, CPU backend). "
        "Control period 0.033 s in every row.",
        "",
        "| sim_dt (s) x substeps | standing: final trunk height (m) | standing: height range after 1 s (mm) "
        "| replay: time to first non-foot contact, 32 start phases (s) | median (s) | >= 2 s | NaN/explosions | wall (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        s = r["survival"]
        lines.append(f"| {r['sim_dt']} x {r['n']} | {r['stand_final']:.4f} | {1000 * r['stand_drift']:.2f} | "
                     f"{' '.join(f'{v:.1f}' for v in s)} | {np.median(s):.2f} | {int((s >= 2.0).sum())}/32 | "
                     f"{r['unstable']} | {r['wall']:.0f} |")
    lines += ["", "Survival is capped at 6.0 s (the rollout length). Default: 0.0022 s x 15 "
              "(mjx_guidedog/env/config.py).", ""]
    out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
