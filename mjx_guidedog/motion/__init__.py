"""Reference motion: the FT clip format, the jittable clip sampler and the project's pace generator.

`load_clip(path) -> MotionClip`, `frame_at(clip, t) -> RefFrame` (jit / vmap), `duration(clip)`;
`default_clip_path()` is the project's own forward pace (made by `python -m
mjx_guidedog.motion.generate`).
"""

from .. import paths
from .clip import (MotionClip, RefFrame, duration, file_rows_to_mujoco, forward_speed, frame_at,
                   load_clip, make_clip, motion_json, mujoco_to_file_rows, parse_motion)

DEFAULT_CLIP_NAME = "pace_a1h.txt"


def default_clip_path():
    """The project's forward pace clip for the A1 + harness model."""
    return paths.motion_dir() / DEFAULT_CLIP_NAME


def load_default_clip() -> MotionClip:
    return load_clip(default_clip_path())


__all__ = ["MotionClip", "RefFrame", "duration", "forward_speed", "frame_at", "load_clip",
           "make_clip", "parse_motion", "motion_json", "file_rows_to_mujoco", "mujoco_to_file_rows",
           "DEFAULT_CLIP_NAME", "default_clip_path", "load_default_clip"]
