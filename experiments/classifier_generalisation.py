"""A trained classifier on new rollouts of its training people and of the held-out people.

    python experiments/classifier_generalisation.py --classifier experiments/results/classifier_gpu_h100_features/classifier.msgpack \
        --windows 8000 --set data.num_envs=512 --out-dir experiments/results/classifier_gpu_h100_features_generalisation

Rebuilds the classifier's own datasets' conditions (its config travels in classifier.msgpack) for
two fresh sets of `--windows` windows each: "seen" (the training people, seed stream 2, which the
classifier never trained on) and "test" (the held-out people, seed stream 1, as the stage's test
set but of this size), and evaluates the model on both. Held-out accuracy well below seen
accuracy means new people are the problem; both alike and below train accuracy means new
rollouts are. `--set` overrides the collection config (e.g. fewer envs on a CPU: the windows'
distribution does not depend on how many envs run side by side, only the PRNG draws do).
Writes generalisation.json and generalisation.md in --out-dir.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from mjx_guidedog import classifier_data as cd  # noqa: E402
from mjx_guidedog import config as config_lib  # noqa: E402
from mjx_guidedog.agents import classifier as clf  # noqa: E402
from mjx_guidedog.errors import GuidedogInputError, cli_main  # noqa: E402
from mjx_guidedog.stages import classifier as stage  # noqa: E402

from classifier_report import _pct  # noqa: E402  (experiments/ is this script's folder)

SETS = ("seen", "test")


@cli_main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--classifier", required=True, help="classifier.msgpack (or its run directory)")
    p.add_argument("--windows", type=int, default=8000, help="windows per set (>= 2)")
    p.add_argument("--set", dest="sets", action="append", default=[], help="collection config override key=value")
    p.add_argument("--out-dir", type=Path, required=True)
    p.add_argument("--machine", default="2-core CPU dev machine")
    args = p.parse_args(argv)
    if args.windows < 2:
        raise GuidedogInputError("--windows", f"must be >= 2, got {args.windows}")
    params, meta = clf.load_classifier(args.classifier)
    cfg = config_lib.from_dict(stage.Config, meta["config"], str(args.classifier))
    cfg = config_lib.override(cfg, args.sets)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, seen_windows=args.windows, test_windows=args.windows))
    t0 = time.time()
    collectors, out = {}, {}
    for split in SETS:
        data = cd.build_split(cfg.data, cfg.env, split, collectors=collectors)
        m = stage.evaluate(params, data, meta["window"])
        h = data["header"]
        out[split] = {"metrics": m, "people": list(dict.fromkeys(h["people"])), "gait_split": h["gait_split"],
                      "rng_fold": h["rng_fold"], "env_steps": h["env_steps"], "windows": int(len(data["labels"])),
                      "build_s": h["wall_s"]}
    blob = {"classifier": str(args.classifier), "window": meta["window"], "features": meta["features"],
            "classifier_test_accuracy": meta.get("test_accuracy"), "overrides": args.sets, "windows": args.windows,
            "machine": args.machine, "wall_s": round(time.time() - t0, 1), "sets": out}
    kinds = list(out["test"]["metrics"]["per_kind_accuracy"])
    cmd = shlex.join(["python", "experiments/classifier_generalisation.py", "--classifier", str(args.classifier),
                      "--windows", str(args.windows), *[x for s in args.sets for x in ("--set", s)],
                      "--out-dir", str(args.out_dir)])  # pastes into a shell as it stands
    lines = ["# Classifier on new rollouts: seen people vs held-out people", "",
             f"Command: `{cmd}`", "",
             f"Machine: {args.machine}; {blob['wall_s']} s. Classifier: `{args.classifier}` (window {meta['window']}, "
             f"features {', '.join(meta['features'])}; its own held-out test accuracy {_pct(meta.get('test_accuracy'))}).", "",
             "| set | people | seed stream | windows | accuracy | precision | recall | " + " | ".join(kinds) + " |",
             "|---|---|---|---|---|---|---|" + "---|" * len(kinds)]
    for split in SETS:
        o, m = out[split], out[split]["metrics"]
        lines.append(f"| {split} | {o['gait_split']} ({len(o['people'])}) | {o['rng_fold']} | {o['windows']} | {_pct(m['accuracy'])} | "
                     f"{_pct(m['precision'])} | {_pct(m['recall'])} | "
                     + " | ".join(_pct(m["per_kind_accuracy"].get(k)) for k in kinds) + " |")
    lines += ["", "Gait-window accuracy per person: "
              + "; ".join(f"{s}: " + ", ".join(f"{k} {_pct(v)}" for k, v in out[s]["metrics"]["per_person_gait_accuracy"].items())
                          for s in SETS), ""]
    args.out_dir.mkdir(parents=True, exist_ok=True)
    (args.out_dir / "generalisation.json").write_text(json.dumps(blob, indent=2, sort_keys=True) + "\n")
    (args.out_dir / "generalisation.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
