"""Write a finished residual run's follow evaluation (follow_eval.json) again: the residual stage's
own report step, for a run whose training finished but whose device call ended before the report.

    python experiments/follow_report.py RUN_DIR

The run's config.json names the base policy (init) and the classifier; they must exist at those
paths. Then `python experiments/summarize_follow.py RUN_DIR ...` turns the JSON into markdown.
"""

import argparse
import json
from pathlib import Path

from mjx_guidedog import config as config_lib
from mjx_guidedog.stages import residual


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path)
    run_dir = p.parse_args().run_dir
    cfg = config_lib.from_dict(residual.ResidualConfig, json.loads((run_dir / "config.json").read_text()))
    residual.write_follow_report(cfg, run_dir)
    print(f"wrote {run_dir / 'follow_eval.json'}")


if __name__ == "__main__":
    main()
