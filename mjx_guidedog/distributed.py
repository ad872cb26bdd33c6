"""Several processes (one per host, or several on one host) with JAX's own distributed runtime.

    python -m mjx_guidedog.train --stage pretrain --coordinator HOST:PORT --num-processes N --process-id I
    python -m mjx_guidedog.train --stage pretrain --coordinator auto     # SLURM / Open MPI / ... detected

Every process runs the same command (same config, same --workdir on a filesystem all of them see)
with its own --process-id; process 0 also hosts the coordinator at HOST:PORT. After
`jax.distributed.initialize`, `jax.devices()` lists the devices of every process: the trainer's
1-D mesh spans them all (`--devices` = devices per process), envs / replay buffer / minibatches are
split over the global mesh and gradients averaged across hosts by the same shard_map program as on
one host. Process 0 (the primary) writes the run directory (config, metrics, TensorBoard,
final policy, plots, progress bar); checkpoints gather the sharded state to every host and orbax
writes it once. On CPU the cross-process collectives go through gloo.

Gloo gives a process 30 s to join a collective the others have entered (not configurable), so a
host still compiling or evaluating would fail the job: every collective here is entered right
after a coordination-service barrier (`barrier`, minutes of patience), and the trainer compiles its
sharded iteration ahead of time and meets the others at a barrier before running it.
"""

from __future__ import annotations

import itertools
import re

import jax
import numpy as np

from .errors import GuidedogInputError

_HOSTPORT = re.compile(r"^[A-Za-z0-9_.:\[\]-]+:\d{1,5}$")


def check_args(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """Validate the three CLI flags (one-line errors naming the flag)."""
    if coordinator is None:
        if num_processes is not None or process_id is not None:
            raise GuidedogInputError("--num-processes/--process-id", "need --coordinator HOST:PORT (or auto)")
        return
    if coordinator == "auto":
        if num_processes is not None or process_id is not None:
            raise GuidedogInputError("--coordinator", "auto detects the process count and id; drop --num-processes/--process-id")
        return
    if not _HOSTPORT.match(coordinator) or not 0 < int(coordinator.rsplit(":", 1)[1]) < 65536:
        raise GuidedogInputError("--coordinator", f"expected HOST:PORT (port 1-65535) or auto, got {coordinator!r}")
    if num_processes is None or process_id is None:
        raise GuidedogInputError("--coordinator", "needs --num-processes N and --process-id I")
    if num_processes < 1:
        raise GuidedogInputError("--num-processes", f"must be >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise GuidedogInputError("--process-id", f"must be in [0, {num_processes - 1}], got {process_id}")


def initialize(coordinator: str | None, num_processes: int | None = None, process_id: int | None = None) -> None:
    """Join the JAX cluster. Must run before anything touches a JAX backend (importing the env
    package does: the CLI imports stages only after this). No-op without a coordinator or when
    already joined."""
    check_args(coordinator, num_processes, process_id)
    if coordinator is None or getattr(jax.distributed, "is_initialized", lambda: False)():
        return
    try:  # CPU backends need a collectives implementation for cross-process psum/all-gather
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except (AttributeError, KeyError, ValueError):  # a JAX without the option: its default is used
        pass
    if coordinator == "auto":
        jax.distributed.initialize()
    else:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)


def process_count() -> int:
    return jax.process_count()


def is_primary() -> bool:
    """Process 0 writes the run directory."""
    return jax.process_index() == 0


def mesh_devices(per_process: int) -> list:
    """The first `per_process` local devices of every process, process 0's first: the global mesh
    order (so device d of the mesh holds the d-th slice of envs wherever it lives)."""
    out = []
    for p in range(jax.process_count()):
        devs = sorted((d for d in jax.devices() if d.process_index == p), key=lambda d: d.id)
        if len(devs) < per_process:
            raise ValueError(f"process {p} has {len(devs)} devices, train.devices asks for {per_process} per process")
        out.extend(devs[:per_process])
    return out


def to_host(tree):
    """numpy copies of a pytree of (possibly multi-host sharded) arrays. Every process must call it:
    arrays with shards on other hosts are all-gathered (a collective)."""
    if jax.process_count() == 1:
        return jax.tree_util.tree_map(np.asarray, tree)
    from jax.experimental import multihost_utils

    barrier("to_host")

    def get(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree_util.tree_map(get, tree)


def local_copy(tree):
    """This process's own copy of replicated mesh arrays (a single-device array each), for code
    that runs on one device and closes over them (an evaluation); other leaves unchanged."""
    def get(x):
        if isinstance(x, jax.Array) and len(x.sharding.device_set) > 1 and x.is_fully_replicated:
            return x.addressable_data(0)
        return x

    return jax.tree_util.tree_map(get, tree)


def any_process(flag: bool) -> bool:
    """True on every process when `flag` is true on any (a stop request, a wall-clock limit)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    barrier("any_process")
    return bool(np.any(multihost_utils.process_allgather(np.int32(bool(flag)))))


_BARRIER_IDS = itertools.count()  # every process passes the same barriers in the same order


def barrier(name: str, timeout_s: float = 1800.0) -> None:
    """Wait until every process gets here (no-op in one process). The coordination service's
    barrier, not a device collective: it waits as long as `timeout_s` for a slow host."""
    if jax.process_count() > 1:
        from jax._src import distributed as jax_distributed

        jax_distributed.global_state.client.wait_at_barrier(f"mjx_guidedog/{name}/{next(_BARRIER_IDS)}",
                                                            int(timeout_s * 1000))
