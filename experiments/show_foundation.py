"""Write the foundation figures the README shows (runs the three scripts):

    experiments/reference_motion.png   the pace clip's joint trajectories and foot heights
    experiments/gait_force.png         one person's harness force over a treadmill speed change
    experiments/model_harness.png      the model with its harness (offscreen rendering, if available)

    JAX_PLATFORMS=cpu python experiments/show_foundation.py
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent

if __name__ == "__main__":
    rc = 0
    for script in ("plot_reference_motion.py", "plot_gait_force.py", "render_model.py"):
        rc |= subprocess.call([sys.executable, str(HERE / script)])
    sys.exit(rc)
