"""Training stages (pretrain | classifier | finetune | residual), each a module with

    PRESETS: dict[str, Config]               named configs ("cpu", "gpu", "smoke", ...)
    Config:  frozen dataclass                 the whole stage config (env config nested)
    def default_preset() -> str               sized to the machine (e.g. "gpu" when JAX sees one)
    def apply_cli(cfg, args) -> Config        --perturb/--steps/--seed into the config
    def run(cfg, run_dir: Path) -> int        trains (resuming from run_dir if it holds a checkpoint)

`mjx_guidedog.train` is the thin CLI over them.
"""

from __future__ import annotations

import json
from pathlib import Path

from .. import config as config_lib
from ..errors import GuidedogInputError


def backend_is_accelerator() -> bool:
    import jax

    return jax.default_backend() in ("gpu", "tpu", "cuda", "rocm")


def check_env_inputs(env_cfg) -> None:
    """Read every file an EnvConfig names (model, motion clip, gait recordings when used) so that
    a bad one is reported before a run directory is created."""
    from .. import robot
    from ..motion import default_clip_path, load_clip

    model = robot.load_model(env_cfg.model_file or None)
    robot.robot_spec(model, env_cfg.model_file or None)
    load_clip(env_cfg.motion_file or default_clip_path())
    if env_cfg.perturb.mode in ("gait", "both"):
        from ..gait import load_bank

        load_bank(env_cfg.perturb.gait_split, dt=env_cfg.control.ctrl_dt)


def prepare_run_dir(run_dir: Path, cfg, allow_config_change: bool, write: bool = True) -> bool:
    """Create run_dir with config.json, or check an existing one. Returns True when resuming.
    write=False only checks (the same refusals, nothing written).

    A workdir whose saved config differs from this run's is refused (one line listing what
    differs) unless `allow_config_change`; then the new config replaces the old one and training
    resumes from the old checkpoints (useful to extend `steps`)."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    if cfg_path.is_file():
        try:
            old = json.loads(cfg_path.read_text())
        except json.JSONDecodeError:
            raise GuidedogInputError(cfg_path, "corrupt config.json in the workdir") from None
        try:  # keys added to the code since that run take their defaults, so old runs still resume
            old = config_lib.to_dict(config_lib.from_dict(type(cfg), old, str(cfg_path)))
        except GuidedogInputError:
            pass  # a key the code no longer has: compare as saved (the diff then names it)
        changes = config_lib.diff(old, config_lib.to_dict(cfg))
        if changes and not allow_config_change:
            shown = "; ".join(changes[:4]) + (f"; ... ({len(changes)} in all)" if len(changes) > 4 else "")
            raise GuidedogInputError(run_dir, f"workdir holds a run with a different config ({shown}); "
                                     "use another --workdir, or --allow-config-change to continue it")
        if changes and write:
            config_lib.save_json(cfg, cfg_path)
        return True
    if run_dir.exists() and any(run_dir.iterdir()):
        raise GuidedogInputError(run_dir, "workdir exists, is not empty and holds no config.json")
    if not write:
        return False
    run_dir.mkdir(parents=True, exist_ok=True)
    config_lib.save_json(cfg, cfg_path)
    return False
