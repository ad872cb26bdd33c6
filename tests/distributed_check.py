"""Run by tests/test_distributed.py. Two modes:

    distributed_check.py single OUT.npz              one process, 4 forced CPU devices
    distributed_check.py worker PID PORT OUT.npz WORKDIR
                                                     one of 2 processes (jax.distributed over
                                                     localhost:PORT), 2 forced CPU devices each

A worker first runs the train CLI's smoke pretrain as one process of the cluster (WORKDIR shared
by both), then both modes run two training iterations of the same tiny trainer on a 4-device mesh
(2 x 2 across processes, or 4 in one) and process 0 saves the whole gathered TrainState to OUT.
Prints one RESULT line of JSON."""

import os
import sys

MODE = sys.argv[1]
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count="
                           + ("4" if MODE == "single" else "2"))
os.environ["JAX_PLATFORMS"] = "cpu"

import dataclasses  # noqa: E402
import json  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from mjx_guidedog import distributed  # noqa: E402

if MODE == "worker":  # join before the imports below: importing the env package starts a JAX backend
    distributed.initialize(f"localhost:{sys.argv[3]}", 2, int(sys.argv[2]))

from mjx_guidedog import train as train_cli  # noqa: E402
from mjx_guidedog.agents.redq import REDQConfig  # noqa: E402
from mjx_guidedog.env import EnvConfig  # noqa: E402
from mjx_guidedog.stages.offpolicy import LoopConfig, OffPolicyTrainer  # noqa: E402


def main():
    out = {"mode": MODE}
    if MODE == "worker":
        pid, port, path, workdir = int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], sys.argv[5]
        out["cli_rc"] = train_cli.main(["--stage", "pretrain", "--preset", "smoke", "--workdir", workdir,
                                        "--coordinator", f"localhost:{port}", "--num-processes", "2",
                                        "--process-id", str(pid)])
    else:
        path = sys.argv[2]
    redq = REDQConfig(variant="redq", num_critics=3, critic_hidden=(16, 16), actor_hidden=(16, 16), batch_size=16,
                      critic_updates_per_actor_update=2)
    loop = LoopConfig(total_env_steps=64, num_envs=8, steps_per_iter=2, critic_updates_per_iter=2,
                      initial_random_steps=0, replay_capacity=32, eval_episodes=2, eval_steps=10)
    trainer = OffPolicyTrainer(EnvConfig(), redq, dataclasses.replace(loop, devices=0))
    ts = trainer.init(jax.random.PRNGKey(0))
    for _ in range(2):  # collection, normaliser, buffer insert, minibatch sampling, REDQ updates
        ts, m = trainer.iterate(ts)
    host = distributed.to_host(ts)
    out.update(processes=jax.process_count(), mesh_devices=int(trainer.mesh.devices.size),
               local_devices=jax.local_device_count(), env_steps=int(ts.env_steps), updates=int(ts.updates),
               reward=float(jax.device_get(m["reward"])),
               env_sharding=str(jax.tree_util.tree_leaves(ts.env)[0].sharding))
    if distributed.is_primary():
        np.savez(path, *[np.asarray(x) for x in jax.tree_util.tree_leaves(host)])
    print("RESULT " + json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
