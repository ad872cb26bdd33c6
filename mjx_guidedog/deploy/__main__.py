"""`python -m mjx_guidedog.deploy build|run`: see mjx_guidedog/deploy/__init__.py."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from ..errors import cli_main
from . import BuildError, build, run_args, subject_mass


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m mjx_guidedog.deploy",
                                description="Build and run the MuJoCo C deployment loop.")
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="compile guidedog_deploy (cached per user)")
    b.add_argument("--out", type=Path, default=None, help="directory for the binary (default: the user cache)")
    b.add_argument("--asan", action="store_true", help="AddressSanitizer + UBSan build")
    b.add_argument("--cc", default=None, help="C compiler (default: $CC, cc, gcc)")
    b.add_argument("--force", action="store_true", help="rebuild even if cached")
    r = sub.add_parser("run", help="run one closed-loop episode of an export")
    r.add_argument("--export", required=True, type=Path, help="directory written by python -m mjx_guidedog.export")
    r.add_argument("--steps", type=int, default=None, help="control steps (default: the export's episode.max_steps)")
    r.add_argument("--start-phase", type=float, default=None, help="reference start phase in s (default 0)")
    r.add_argument("--gait", type=Path, default=None, help="gait_data CSV: human gait force at the handle")
    r.add_argument("--mass", type=float, default=None,
                   help="person's mass in kg (default: subjects.csv beside the CSV, else the export's)")
    r.add_argument("--csv", type=Path, default=None, help="per-step CSV to write")
    r.add_argument("--model", type=Path, default=None,
                   help="the scene, if it moved since the export (its files must still match the digests)")
    r.add_argument("--binary", type=Path, default=None, help="a built guidedog_deploy (default: build/cached)")
    r.add_argument("extra", nargs=argparse.REMAINDER, help="further guidedog_deploy flags after --")
    return p


@cli_main
def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.cmd == "build":
        try:
            path = build(args.out, sanitize=args.asan, cc=args.cc, force=args.force)
        except BuildError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        print(path)
        return 0
    binary = args.binary
    if binary is None:
        try:
            binary = build()
        except BuildError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
    extra = [x for x in args.extra if x != "--"]
    if args.model is not None:
        extra = ["--model", str(args.model), *extra]
    if args.gait is not None and args.mass is None and subject_mass(args.gait) is None:
        print(f"note: no subjects.csv entry for {args.gait.stem}: using the export's gait mass", file=sys.stderr)
    cmd = [str(binary), *run_args(args.export, args.steps, args.start_phase, args.gait, args.mass, args.csv, extra)]
    return subprocess.run(cmd).returncode


if __name__ == "__main__":
    sys.exit(main())
