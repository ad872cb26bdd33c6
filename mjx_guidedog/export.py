"""Export a trained policy for the MuJoCo C deployment loop (DESIGN principle 9).

    python -m mjx_guidedog.export --checkpoint PATH --out DIR [--force]

PATH is anything `checkpoint.load_policy` accepts. DIR receives (written into a temporary sibling
directory, then renamed, so an error leaves nothing half-written):

    export.json   versioned description of everything the loop needs (FORMAT / FORMAT_VERSION):
                  the network (layer sizes, activations, where each tensor is in weights.bin), the
                  observation normaliser, the action scale/offset/box, default pose, PD gains, torque
                  and joint limits, filter coefficients, sim/control dt, latency, observation layout
                  (history, future steps), reward weights/scales, termination thresholds, the gait
                  force gain/mask, the MuJoCo version, the scene files with their sha256, the settled
                  start pose, and the full EnvConfig the policy was trained with.
    weights.bin   float32 little-endian: per dense layer the kernel (in, out) row-major, then the
                  bias (out,); offsets and the total count are in export.json (with its sha256).
    motion.txt    a copy of the reference clip (FT motion-file format), with its sha256.

The scene is referenced (absolute path + sha256 of the scene file and of every file it includes)
rather than copied: `deploy run --model` points a moved checkout at it, and the C loop refuses a
scene whose files changed. Nothing here is needed to read the export: it is plain JSON + floats.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import json
import os
import shutil
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from . import __version__
from . import config as config_lib
from .errors import GuidedogInputError, cli_main

FORMAT = "mjx_guidedog.export"
FORMAT_VERSION = 1
EXPORT_JSON = "export.json"
WEIGHTS_FILE = "weights.bin"
MOTION_FILE = "motion.txt"
DEFAULT_HUMAN_MASS_KG = 70.0  # our choice: used by the C loop's gait force when no --mass is given


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_files(scene: Path) -> list[Path]:
    """The scene file and every file it pulls in (<include file>, asset `file=` attributes),
    recursively; paths resolved the way MuJoCo does (relative to the main file's directory, asset
    files under compiler meshdir/texturedir/assetdir)."""
    scene = scene.resolve()
    root_dir = scene.parent
    out, todo = [], [scene]
    dirs = {"mesh": "", "texture": "", "asset": ""}
    while todo:
        f = todo.pop(0)
        if f in out:
            continue
        out.append(f)
        try:
            tree = ET.parse(f)
        except (ET.ParseError, OSError) as e:
            raise GuidedogInputError(f, f"cannot read the model file ({e})") from None
        for comp in tree.iter("compiler"):
            for k in dirs:
                if comp.get(f"{k}dir"):
                    dirs[k] = comp.get(f"{k}dir")
        for el in tree.iter():
            name = el.get("file")
            if not name:
                continue
            if el.tag == "include":
                p = root_dir / name
            else:
                sub = dirs["mesh"] if el.tag in ("mesh", "skin") else dirs["texture"] if el.tag in ("texture", "hfield") else ""
                p = root_dir / (sub or dirs["asset"]) / name
            if not p.is_file():
                raise GuidedogInputError(f, f"references {name!r}, not found at {p}")
            if el.tag == "include":
                todo.append(p.resolve())
            elif p.resolve() not in out:
                out.append(p.resolve())
    return out


def _floats(x) -> list[float]:
    return [float(v) for v in np.asarray(x, np.float64).reshape(-1)]


def build_export(bundle: dict, source: str) -> tuple[dict, bytes, Path]:
    """(export.json dict, weights bytes, motion file to copy) for a checked bundle (policy.check_bundle)."""
    from . import paths, robot
    from .env import control
    from .env.guidedog import FRAME_DIM, FUTURE_STEPS, HISTORY, SENSOR_DIM, GuideDogEnv
    from .gait import DEFAULT_GAIN, DEFAULT_MASK
    from .motion import default_clip_path

    cfg = bundle["env_config"]
    scene = Path(cfg.model_file) if cfg.model_file else paths.scene_xml()
    motion = Path(cfg.motion_file) if cfg.motion_file else default_clip_path()
    if not motion.is_file():
        raise GuidedogInputError(motion, "motion file not found")
    # Build the env once (no perturbation: no gait bank needed) to validate the files and get the
    # settled start pose and the spec exactly as training used them.
    plain = dataclasses.replace(cfg, perturb=dataclasses.replace(cfg.perturb, mode="none"))
    env = GuideDogEnv(plain)
    spec, cc, ec, rc, pc = env.spec, cfg.control, cfg.episode, cfg.reward, cfg.perturb
    m = env.mj_model
    b, a = control.butterworth2(cc.filter_cutoff_hz, 1.0 / cc.ctrl_dt)

    # weights: kernel (in, out) row-major then bias, per layer
    chunks, layers, offset = [], [], 0
    for i, (k, bias) in enumerate(bundle["layers"]):
        last = i == len(bundle["layers"]) - 1
        layers.append({"in": int(k.shape[0]), "out": int(k.shape[1]),
                       "activation": "none" if last else "relu",
                       "kernel_offset": offset, "bias_offset": offset + k.size})
        offset += k.size + bias.size
        chunks += [k.astype("<f4").tobytes(order="C"), bias.astype("<f4").tobytes()]
    weights = b"".join(chunks)
    assert len(weights) == 4 * offset

    files = model_files(scene)
    scene_dir = files[0].parent
    obs_layout = []
    pos = 0
    for name, size in (("joint_angles", 12 * HISTORY), ("imu", 4 * HISTORY), ("last_actions", 12 * HISTORY),
                       ("future_frames", len(FUTURE_STEPS) * FRAME_DIM)):
        obs_layout.append({"name": name, "offset": pos, "size": size})
        pos += size
    if cfg.obs.classifier_input:
        obs_layout.append({"name": "classifier", "offset": pos, "size": 1})
        pos += 1
    if cfg.obs.command_input:
        from .env.perturbations import NUM_INTENTS

        obs_layout.append({"name": "command", "offset": pos, "size": NUM_INTENTS})
        pos += NUM_INTENTS
    assert pos == bundle["obs_dim"]

    meta = bundle["meta"]
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "created_by": f"mjx_guidedog {__version__}",
        "created_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "mujoco_version": _mujoco_version(),
        "source": {"checkpoint": str(Path(source).resolve()), "stage": meta.get("stage", "")},
        "policy": {
            "obs_dim": bundle["obs_dim"], "action_dim": bundle["action_dim"], "hidden": bundle["hidden"],
            "layers": layers,
            "output": "action = tanh(first action_dim outputs of the last layer)",
            "weights_file": WEIGHTS_FILE, "weights_dtype": "float32-le", "weights_count": offset,
            "weights_sha256": hashlib.sha256(weights).hexdigest(),
        },
        "normalizer": {"mean": _floats(bundle["mean"]), "var": _floats(bundle["var"]),
                       "count": bundle["count"], "std_eps": 1e-2, "clip": 5.0,
                       "formula": "clip((obs - mean) / max(sqrt(var), std_eps), -clip, clip)"},
        "action": {"scale": _floats(robot.ACTION_BOX), "offset": _floats(robot.DEFAULT_POSE), "clip": 1.0,
                   "formula": "target = offset + scale * clip(action, -clip, clip) (rad)"},
        "robot": {
            "joint_names": list(robot.JOINT_NAMES), "default_pose": _floats(robot.DEFAULT_POSE),
            "kp": _floats(robot.KP), "kd": _floats(robot.KD), "torque_limit": float(robot.TORQUE_LIMIT),
            "joint_lower": _floats(spec.lower), "joint_upper": _floats(spec.upper),
            "foot_radius": float(robot.FOOT_RADIUS),
            "trunk_body": "trunk", "harness_body": "harness", "handle_site": "handle", "trunk_geom": "trunk_box",
            "hip_bodies": [f"{l}_hip" for l in robot.LEGS], "thigh_bodies": [f"{l}_thigh" for l in robot.LEGS],
            "calf_bodies": [f"{l}_calf" for l in robot.LEGS], "foot_bodies": [f"{l}_foot" for l in robot.LEGS],
        },
        "control": {
            "sim_dt": cc.sim_dt, "n_substeps": cc.n_substeps, "ctrl_dt": cc.ctrl_dt,
            "filter": {"type": "butterworth2", "cutoff_hz": cc.filter_cutoff_hz, "b": _floats(b), "a": _floats(a)},
            "max_target_delta": cc.max_target_delta, "latency": cc.latency, "warmup_s": ec.warmup_s,
            "reset_qpos": _floats(env.init_qpos),
        },
        "observation": {"dim": bundle["obs_dim"], "history": HISTORY, "sensor_dim": SENSOR_DIM,
                        "future_steps": list(FUTURE_STEPS), "frame_dim": FRAME_DIM, "layout": obs_layout},
        "reward": {k: getattr(rc, k) for k in ("w_pose", "w_joint_vel", "w_end_effector", "w_root_pose",
                                                "w_root_vel", "w_force", "w_height", "k_pose", "k_joint_vel",
                                                "k_end_effector", "k_root_pose", "k_root_vel", "force_lambda",
                                                "height_lambda")},
        "episode": {k: getattr(ec, k) for k in ("max_steps", "max_root_pos_error", "max_root_rot_error",
                                                 "joint_limit_margin", "trunk_clearance", "link_clearance",
                                                 "max_joint_vel", "hold_heading_max_rad", "hold_progress_max_m",
                                                 "anchor_phase", "anchors_per_cycle")},
        "gait": {"gain": float(DEFAULT_GAIN * pc.gait_gain_scale), "mask": _floats(DEFAULT_MASK),
                 "mass_kg": DEFAULT_HUMAN_MASS_KG},
        "model": {"scene": str(files[0]), "dir": str(scene_dir),
                  "files": [{"path": os.path.relpath(f, scene_dir), "sha256": sha256_file(f)} for f in files],
                  "nq": int(m.nq), "nv": int(m.nv), "nu": int(m.nu), "nbody": int(m.nbody)},
        "motion": {"file": MOTION_FILE, "sha256": sha256_file(motion), "source": str(motion.resolve()),
                   "trunk_com": _floats(robot.TRUNK_COM)},
        "env_config": config_lib.to_dict(cfg),
    }
    return doc, weights, motion


def _mujoco_version() -> str:
    import mujoco

    return mujoco.mj_versionString()


def write_export(out: Path, doc: dict, weights: bytes, motion: Path, force: bool = False) -> Path:
    """Write the export directory atomically (temporary sibling, then rename)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise GuidedogInputError(out, "exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise GuidedogInputError(out, "exists and is not empty (use --force to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    old = None
    try:
        (tmp / WEIGHTS_FILE).write_bytes(weights)
        shutil.copyfile(motion, tmp / MOTION_FILE)
        if sha256_file(tmp / MOTION_FILE) != doc["motion"]["sha256"]:
            raise GuidedogInputError(motion, "changed while it was being copied")
        (tmp / EXPORT_JSON).write_text(json.dumps(doc, indent=1) + "\n")
        os.chmod(tmp, 0o755)
        if out.exists():
            old = out.with_name(f".{out.name}.old{os.getpid()}")
            os.replace(out, old)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and not out.exists():
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return out


def export(checkpoint_path, out, force: bool = False) -> Path:
    """Library entry: validate the checkpoint, then write the export directory."""
    from . import checkpoint
    from .policy import check_bundle

    actor, norm, meta = checkpoint.load_policy(checkpoint_path)
    bundle = check_bundle(actor, norm, meta, checkpoint_path)
    doc, weights, motion = build_export(bundle, str(checkpoint_path))
    return write_export(Path(out), doc, weights, motion, force)


@cli_main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mjx_guidedog.export", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, type=Path,
                   help="policy.msgpack, a run directory or a checkpoint step directory")
    p.add_argument("--out", required=True, type=Path, help="export directory to write")
    p.add_argument("--force", action="store_true", help="replace an existing export directory")
    args = p.parse_args(argv)
    out = export(args.checkpoint, args.out, args.force)
    doc = json.loads((out / EXPORT_JSON).read_text())
    print(f"wrote {out}: {EXPORT_JSON} (format {FORMAT_VERSION}, MuJoCo {doc['mujoco_version']}), "
          f"{WEIGHTS_FILE} ({doc['policy']['weights_count']} float32), {MOTION_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
