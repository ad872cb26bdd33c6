"""Write a finished residual run's follow evaluation (follow_eval.json) again: the residual stage's
own report step, for a run whose training finished but whose device call ended before the report.

    python experiments/follow_report.py RUN_DIR [--base POLICY] [--episodes N]

The run's config.json names the base policy (init) and the classifier; they must exist at those
paths, or give --base: the base policy (a pretrain run directory or policy file) in place of the
config's init, for a run directory copied from the machine that trained it
(experiments/gpu/pretrain_finetune_chain.sh names its base /tmp/chain/pretrain). --episodes N:
feedback and push episodes per controller (default: the config's follow_episodes, or the stage's
default 100 where the run had its report off). Then
`python experiments/summarize_follow.py RUN_DIR ...` turns the JSON into markdown.
"""

import argparse
import dataclasses
import sys
from pathlib import Path

from mjx_guidedog.errors import cli_main
from mjx_guidedog.stages import residual


@cli_main
def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--base", type=Path, default=None, help="the base policy, in place of the config's init")
    p.add_argument("--episodes", type=int, default=None, help="episodes per controller (default: the config's)")
    a = p.parse_args(argv)
    if a.base is not None and not a.base.exists():
        p.error(f"--base {a.base}: not found (a pretrain run directory or policy file)")
    if a.episodes is not None and a.episodes < 1:
        p.error("--episodes must be >= 1")
    cfg = residual.run_config(a.run_dir)
    episodes = a.episodes or cfg.follow_episodes or residual.ResidualConfig.follow_episodes
    cfg = dataclasses.replace(cfg, follow_episodes=episodes, init=str(a.base) if a.base is not None else cfg.init)
    residual.write_follow_report(cfg, a.run_dir)
    print(f"wrote {a.run_dir / 'follow_eval.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
