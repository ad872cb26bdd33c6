"""A picture of the A1 + harness model (offscreen MuJoCo rendering): experiments/model_harness.png.

    MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa python experiments/render_model.py   # CPU (libosmesa6)
    MUJOCO_GL=egl python experiments/render_model.py                               # GPU machine
The handle site (red) is where the person's force acts.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from mjx_guidedog import robot  # noqa: E402

OUT = Path(__file__).resolve().parent / "model_harness.png"


def main() -> int:
    m, spec = robot.default_robot()
    d = mujoco.MjData(m)
    d.qpos[:] = m.key_qpos[0]
    mujoco.mj_forward(m, d)
    try:
        r = mujoco.Renderer(m, 480, 720)
    except Exception as e:  # no OpenGL backend on this machine
        print(f"rendering unavailable ({type(e).__name__}: {e}); install libosmesa6 or use MUJOCO_GL=egl",
              file=sys.stderr)
        return 1
    import PIL.Image

    views = []
    for az, el in ((135, -15), (90, -5)):
        cam = mujoco.MjvCamera()
        cam.lookat[:] = [-0.08, 0, 0.33]
        cam.distance, cam.azimuth, cam.elevation = 1.5, az, el
        opt = mujoco.MjvOption()
        opt.sitegroup[:] = 1
        r.update_scene(d, cam, opt)
        views.append(r.render())
    r.close()
    PIL.Image.fromarray(np.concatenate(views, 1)).save(OUT)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
