"""Command line: `python -m mjx_guidedog.train --stage pretrain` (no other flag needed).

    --stage {pretrain,classifier,finetune,residual}
    --preset NAME        a named config of the stage (default: sized to this machine: "gpu" when
                         JAX sees an accelerator, else "cpu", a ~10-minute run on 2 cores)
    --perturb {none,gait,random,both}   external perturbations during training
    --steps N            total environment steps
    --seed N
    --workdir DIR        the run directory (default runs/<stage>-<perturb>-s<seed>); the same command
                         with the same workdir resumes from its last complete checkpoint
    --set key=value      dotted config overrides, repeatable (e.g. --set redq.batch_size=1024)
    --init PATH          the run (or policy) a stage starts from: pretrain continues it (curriculum),
                         finetune / residual fine-tune on it, classifier drives the robot with it
    --classifier PATH    a trained classifier.msgpack (finetune input, residual starting point)
    --devices N          local devices to split the training over (default: all)
    --coordinator HOST:PORT|auto, --num-processes N, --process-id I
                         several processes / hosts (jax.distributed; see mjx_guidedog/distributed.py):
                         every process runs the same command with its own --process-id
    --allow-config-change  continue a workdir whose saved config differs
    --print-config       print the resolved config and exit

Bad input (an unknown key, a malformed value, a foreign workdir) prints one line and exits 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
from pathlib import Path

from . import config as config_lib
from . import distributed
from .errors import GuidedogInputError, cli_main
from .stages import check_env_inputs, prepare_run_dir

STAGES = ("pretrain", "classifier", "finetune", "residual")


def _stage_module(name: str):
    return importlib.import_module(f"mjx_guidedog.stages.{name}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m mjx_guidedog.train", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stage", choices=STAGES, default="pretrain")
    p.add_argument("--preset", default=None)
    p.add_argument("--perturb", choices=("none", "gait", "random", "both"), default=None)
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--workdir", type=Path, default=None)
    p.add_argument("--devices", type=int, default=None,
                   help="local devices to split envs, replay buffer and minibatches over (default: all; "
                        "the REDQ stages: pretrain, finetune, residual)")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT|auto",
                   help="join a multi-process JAX cluster (process 0 serves HOST:PORT; auto: SLURM/MPI detection)")
    p.add_argument("--num-processes", type=int, default=None)
    p.add_argument("--process-id", type=int, default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--init", type=Path, default=None,
                   help="run or policy to start from (pretrain: a curriculum; finetune/residual: the pre-trained "
                        "base) or to drive the robot (classifier)")
    p.add_argument("--classifier", type=Path, default=None,
                   help="a trained classifier.msgpack (finetune: observation input; residual: starting point)")
    p.add_argument("--allow-config-change", action="store_true")
    p.add_argument("--print-config", action="store_true")
    return p


def _trains_on_a_mesh(cfg) -> bool:
    """The REDQ stages (their LoopConfig has `devices`) split over devices and processes."""
    return hasattr(getattr(cfg, "train", None), "devices")


def resolve_config(args):
    mod = _stage_module(args.stage)
    preset = args.preset or mod.default_preset()
    if preset not in mod.PRESETS:
        raise GuidedogInputError("--preset", f"{preset!r} is not a preset of stage {args.stage} "
                                 f"(choose from {sorted(mod.PRESETS)})")
    cfg = mod.apply_cli(mod.PRESETS[preset], args)
    if args.devices is not None:
        if args.devices < 0:
            raise GuidedogInputError("--devices", f"must be >= 0 (0 = all local devices), got {args.devices}")
        if not _trains_on_a_mesh(cfg):
            raise GuidedogInputError("--devices", f"stage {args.stage} trains on one device")
        import jax

        if args.devices > jax.local_device_count():
            raise GuidedogInputError("--devices", f"asks for {args.devices} devices, JAX sees {jax.local_device_count()} "
                                     f"({jax.default_backend()})")
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, devices=args.devices))
    cfg = config_lib.override(cfg, args.overrides)
    return mod, cfg


def _enable_compile_cache() -> None:
    """Persistent XLA compilation cache (~/.cache/mjx_guidedog/jax unless JAX_COMPILATION_CACHE_DIR
    is set): a resumed or repeated run skips most of its compile time."""
    import os

    import jax

    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        path = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mjx_guidedog" / "jax"
        jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


@cli_main
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    _enable_compile_cache()
    if args.steps is not None and args.steps <= 0:
        raise GuidedogInputError("--steps", f"must be a positive number of env steps, got {args.steps}")
    distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    mod, cfg = resolve_config(args)
    if distributed.process_count() > 1 and not _trains_on_a_mesh(cfg):
        raise GuidedogInputError("--coordinator", f"stage {args.stage} trains in one process")
    if args.print_config:
        print(json.dumps(config_lib.to_dict(cfg), indent=2, sort_keys=True))
        return 0
    if hasattr(cfg, "env"):
        check_env_inputs(cfg.env)  # bad files fail here, before anything is written
    if hasattr(mod, "check_inputs"):
        mod.check_inputs(cfg)
    run_dir = args.workdir or Path("runs") / mod.default_run_name(cfg)
    if distributed.process_count() > 1:
        # every process checks the workdir before any writes (so a refusal stops them all alike),
        # then process 0 writes it and the others wait for that
        distributed.barrier("run_dir_check")
        prepare_run_dir(run_dir, cfg, args.allow_config_change, write=False)
        distributed.barrier("run_dir_checked")
        if distributed.is_primary():
            prepare_run_dir(run_dir, cfg, args.allow_config_change)
        distributed.barrier("run_dir_ready")
    else:
        prepare_run_dir(run_dir, cfg, args.allow_config_change)
    return mod.run(cfg, run_dir)


if __name__ == "__main__":
    sys.exit(main())
