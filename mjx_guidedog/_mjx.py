"""`mujoco.mjx`, imported without its start-up notice.

mujoco-mjx 3.17 prints "Failed to import warp: ..." to stdout when the optional Warp backend is not
installed (it is not needed: we use the JAX backend). That line would otherwise open every CLI's
output and every log; the import is done once here with stdout captured.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
