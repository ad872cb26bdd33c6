"""The paper-reproduction scripts end to end at their --tiny size (subprocesses, CPU):
experiments/paper_tables.py, experiments/robustness.py, experiments/filmstrip.py.

One pre-training run with paper_tables' tiny training settings (the train CLI, smoke preset) is
copied into the run directory of every variant x seed, so paper_tables.py skips training (the
reuse path) and evaluates 8 policies; robustness.py reads the same run directories (and its
gain-x1 / gain-x0 points are checked against paper_tables' evaluate_policy numbers); filmstrip.py
renders the committed H100 policy and skips cleanly where offscreen rendering is unavailable.
"""

from __future__ import annotations

import importlib
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from subprocess_env import ENV

REPO = Path(__file__).resolve().parents[1]
EXP = REPO / "experiments"
VARIANTS = ("none", "gait", "random", "both")
SEEDS = (0, 1)
EVAL_STEPS = "50"  # the smoke policy falls within ~10 steps: longer episodes would only cost time
PAPER_II = {"none": "169.3", "random": "228.9", "gait": "204.2", "both": "221.1"}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _script(name, *args, timeout=900):
    return subprocess.run([sys.executable, str(EXP / name), *map(str, args)], env=ENV, cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def _png_ok(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 2000 and path.read_bytes()[:8] == PNG_MAGIC


def _experiment_module(name: str):
    sys.path.insert(0, str(EXP))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(EXP))


def _paper_tables_module():
    return _experiment_module("paper_tables")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("experiments")
    smoke = root / "smoke"
    pt = _paper_tables_module()
    sets = [x for kv in pt.TINY["sets"] for x in ("--set", kv)]
    r = subprocess.run([sys.executable, "-m", "mjx_guidedog.train", "--stage", "pretrain", "--preset", "smoke",
                        "--workdir", str(smoke), "--perturb", "both", *sets],
                       env=ENV,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    runs = root / "runs"
    for v in VARIANTS:
        for s in SEEDS:
            d = runs / f"pretrain-{v}-s{s}"
            d.mkdir(parents=True)
            for f in ("policy.msgpack", "metrics.jsonl", "final_eval.json", "config.json"):
                shutil.copy(smoke / f, d / f)
    return root, runs


@pytest.fixture(scope="module")
def tables(tiny):
    root, runs = tiny
    out = root / "paper_tables"
    r = _script("paper_tables.py", "--tiny", "--runs-dir", runs, "--out-dir", out, "--eval-steps", EVAL_STEPS)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    return out, r


def _rows(md: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip().strip("|").split("|")] for line in md.splitlines()
            if line.startswith("|") and not line.startswith("|---")]


NUM_CI = re.compile(r"^(-?\d+\.\d+) \+- (\d+\.\d+) \[\+-(\d+\.\d+)\]$")


def test_paper_tables_reuse_runs_and_write_tables(tables, tiny):
    out, r = tables
    _, runs = tiny
    assert "training" not in r.stdout.split("evaluating")[0]  # every run dir had policy.msgpack: nothing trained
    assert not (runs / "logs" / "pretrain-none-s0.log").exists()
    for name in ("table1.md", "table2.md"):
        md = (out / name).read_text()
        for key in ("Command: `python experiments/paper_tables.py --tiny", "Machine:", "Evaluation device:",
                    "seeds 0, 1", "wall", "do not reproduce the paper"):
            assert key in md, (name, key)
    md2, runs_md = (out / "table2.md").read_text().split("\n## Runs\n")
    rows2 = _rows(md2)
    header, body = rows2[0], rows2[1:]
    assert header[1] == "paper (Table II)" and "normalised" in header[3]
    assert len(body) == 4
    labels = {"none": "baseline", "gait": "human gait", "random": "random pushes", "both": "random pushes + human gait"}
    for row, v in zip(body, VARIANTS):
        assert row[0].startswith(labels[v]) and row[1] == PAPER_II[v]
        m = NUM_CI.match(row[2])
        assert m, row[2]
        ret = float(m.group(1))
        norm = float(NUM_CI.match(row[3]).group(1))
        assert 0 <= norm <= 1 and 0 <= ret <= float(EVAL_STEPS)
        assert abs(norm - ret / float(EVAL_STEPS)) < 2e-3  # max step reward 1 in pre-training
        assert 0 <= float(NUM_CI.match(row[4]).group(1)) <= 1  # fall rate
    rows1 = _rows((out / "table1.md").read_text())
    assert [r[1] for r in rows1[1:]] == ["337.1", "329.3"]
    assert all(NUM_CI.match(r[2]) for r in rows1[1:])
    blob = json.loads((out / "paper_tables.json").read_text())
    assert set(blob["table_II"]) == set(VARIANTS)
    for v in VARIANTS:
        agg = blob["table_II"][v]
        assert agg["seeds"] == list(SEEDS) and agg["return"]["n"] == 2 and agg["return"]["ci95"] is not None
        assert set(blob["evaluations"][v]["0"]) >= {"gait_heldout"}
        assert blob["evaluations"][v]["0"]["gait_heldout"]["settings"]["gait_split"] == "heldout"
    assert blob["evaluations"]["none"]["0"]["none"]["settings"]["perturb"] == "none"
    assert blob["paper"]["table_II"]["random"] == 228.9
    assert _png_ok(out / "learning_curves.png")
    assert set(blob["learning_curves"]) == set(VARIANTS)
    # one row per run with its training facts; every tiny run is a copy of one smoke run's files
    run_rows = _rows(runs_md)[1:]
    assert len(run_rows) == len(VARIANTS) * len(SEEDS)
    smoke = json.loads((runs / "pretrain-none-s0" / "final_eval.json").read_text())
    first = next(json.loads(l) for l in (runs / "pretrain-none-s0" / "metrics.jsonl").read_text().splitlines()
                 if "wall_time_s" in json.loads(l))
    for row in run_rows:
        assert (row[5], row[6]) == (f"{smoke['env_steps']:,}", f"{smoke['updates']:,}")
        assert row[7] == f"{first['step']} at {first['wall_time_s']:.0f}" and float(row[8]) > 0
    assert "The runs' configs differ only in variant and seed" in md2 and blob["config_differences"] == {}


def test_robustness_tiny(tiny, tables):
    root, runs = tiny
    out = root / "robustness"
    r = _script("robustness.py", "--tiny", "--runs-dir", runs, "--out-dir", out, "--steps", EVAL_STEPS)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    md = (out / "robustness.md").read_text()
    assert "Command: `python experiments/robustness.py --tiny" in md and "Wall time:" in md
    assert "The runs' configs differ only in variant and seed" in md
    tables_md = md.split("## ")[1:]
    assert len(tables_md) == 4
    for t in tables_md:
        rows = _rows(t)
        assert rows[0][2:] == ["x0", "x1", "x3"]
        assert len(rows) == 5  # header + four variants
        for row in rows[1:]:
            for cell in row[2:]:
                mean, sd = (float(x) for x in cell.split(" +- "))
                assert -1e-9 <= mean <= 1 + 1e-9 and sd >= 0
    assert _png_ok(out / "robustness.png")
    blob = json.loads((out / "robustness.json").read_text())
    assert set(blob["results"]) == set(VARIANTS) and blob["gain_scales"] == [0.0, 1.0, 3.0]
    # each sweep point is evaluate_policy's evaluation: gain x1 (no pushes) is Table II's held-out gait
    # evaluation and gain x0 is Table I's unperturbed one (same episodes, steps and evaluation seed)
    pt = json.loads((tables[0] / "paper_tables.json").read_text())
    for v in VARIANTS:
        for s in map(str, SEEDS):
            sweep = blob["results"][v][s]["gait"]
            ref = pt["evaluations"][v][s]["gait_heldout"]
            for k in ("episode_return", "episode_length", "success"):
                assert sweep["1.0"][k]["mean"] == pytest.approx(ref[k]["mean"], rel=1e-4, abs=1e-5), (v, s, k)
    ref0 = pt["evaluations"]["none"]["0"]["none"]
    assert blob["results"]["none"]["0"]["gait"]["0.0"]["episode_return"]["mean"] == pytest.approx(
        ref0["episode_return"]["mean"], rel=1e-4, abs=1e-5)


def test_filmstrip_tiny(tiny):
    root, _ = tiny
    png = root / "filmstrip" / "strip.png"
    r = _script("filmstrip.py", "--tiny", "--out", png)
    if r.returncode == 3:
        pytest.skip(f"offscreen rendering unavailable: {r.stderr.strip()[-300:]}")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert _png_ok(png)
    blob = json.loads(png.with_suffix(".json").read_text())
    assert 1 <= len(blob["frame_steps"]) <= 4 and blob["mujoco_gl"] in ("osmesa", "egl", "glfw")
    assert len(blob["force_trace_n"]) == blob["frame_steps"][-1] + 1
    assert all(len(f) == 3 for f in blob["frame_force_n"])
    md = png.with_suffix(".md").read_text()
    assert "MUJOCO_GL=" in md and "Command:" in md and "Wall time" in md


def test_scripts_without_policies_fail_clearly(tmp_path):
    r = _script("robustness.py", "--runs-dir", tmp_path, "--out-dir", tmp_path / "o", timeout=300)
    assert r.returncode == 1 and "no policies" in r.stderr
    r = _script("paper_tables.py", "--no-train", "--runs-dir", tmp_path, "--out-dir", tmp_path / "o", timeout=300)
    assert r.returncode == 1 and "no policies" in r.stderr
    assert not (tmp_path / "o").exists()


def test_summarize_pretrain_rebuilds_a_committed_summary(tmp_path):
    """summarize_pretrain.py on a committed run's three input files writes the same summary.md (and
    a curves PNG); a missing or broken input is one line and exit 2, with nothing written."""
    src = EXP / "results" / "paper_tables_runs" / "pretrain-none-s2"
    run = tmp_path / "run"
    run.mkdir()
    for f in ("metrics.jsonl", "final_eval.json", "random_policy_eval.json"):
        shutil.copy(src / f, run)
    head = (src / "summary.md").read_text().splitlines()
    flags = ["--title", head[0].removeprefix("# "), "--command", head[2].removeprefix("Command: `").removesuffix("`"),
             "--machine", head[4].removeprefix("Machine: ")]
    r = _script("summarize_pretrain.py", run, *flags, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (run / "summary.md").read_text() == (src / "summary.md").read_text() and _png_ok(run / "learning_curve.png")
    for broken, text in (("final_eval.json", None), ("random_policy_eval.json", "{not json"),
                         ("final_eval.json", '{"episodes": 3}'), ("metrics.jsonl", '{"env_steps": 1}\n')):
        bad = tmp_path / f"bad_{broken}_{text is None}"
        shutil.copytree(run, bad)
        (bad / "summary.md").unlink()
        (bad / "learning_curve.png").unlink()
        (bad / broken).unlink() if text is None else (bad / broken).write_text(text)
        r = _script("summarize_pretrain.py", bad, timeout=300)
        assert r.returncode == 2 and broken in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not (bad / "summary.md").exists() and not (bad / "learning_curve.png").exists()


def test_paper_tables_run_overrides(tmp_path):
    """--run VARIANT:SEED=DIR points one variant and seed at a run trained elsewhere."""
    pt = _paper_tables_module()
    runs, elsewhere = tmp_path / "runs", tmp_path / "pretrain_gpu_random"
    for d in (runs / "pretrain-none-s0", runs / "pretrain-random-s0", elsewhere):
        d.mkdir(parents=True)
        (d / "policy.msgpack").write_bytes(b"x")
    a = pt.parse_args(["--runs-dir", str(runs), "--run", f"random:0={elsewhere}"])
    got = pt.read_policy_runs(a.runs_dir, pt.VARIANTS, [0, 1], a.run_overrides)
    assert got == {"none": {0: runs / "pretrain-none-s0"}, "random": {0: elsewhere}}
    for bad in (f"walk:0={elsewhere}", f"random={elsewhere}", f"random:x={elsewhere}", f"random:0={tmp_path}"):
        with pytest.raises(SystemExit):
            pt.parse_args(["--runs-dir", str(runs), "--run", bad])
    with pytest.raises(SystemExit):
        pt.parse_args(["--run", f"random:0={elsewhere}", "--run", f"random:0={elsewhere}"])
    # robustness.py reads the same runs the same way
    rob = _experiment_module("robustness")
    a = rob.parse_args(["--runs-dir", str(runs), "--seeds", "0", "1", "--run", f"random:0={elsewhere}"])
    assert pt.read_policy_runs(a.runs_dir, a.variants, a.seeds, a.run_overrides) == got
    with pytest.raises(SystemExit):
        rob.parse_args(["--runs-dir", str(runs), "--run", f"random:0={tmp_path}"])


def test_paper_tables_names_what_else_differs_between_the_runs(tmp_path):
    """The tables say which config keys differ between their runs beyond variant and seed: a key a
    run's config.json lacks compares as its default (runs from before the key existed), a config
    this version cannot read is named, not a crash after the evaluation."""
    pt = _paper_tables_module()
    base = json.loads((EXP / "results" / "paper_tables_runs" / "pretrain-none-s2" / "config.json").read_text())
    older = json.loads(json.dumps(base))
    del older["train"]["snapshot_every"]  # absent from runs made before it existed: its default, 0
    longer = json.loads(json.dumps(base))
    longer["train"]["max_wall_s"], longer["seed"], longer["env"]["perturb"]["mode"] = 470.0, 1, "both"
    broken = json.loads(json.dumps(base))
    broken["train"]["no_such_key"] = 1
    runs = {}
    for (v, s), cfg in {("none", 0): base, ("none", 1): older, ("both", 1): longer, ("gait", 0): broken}.items():
        d = tmp_path / f"pretrain-{v}-s{s}"
        d.mkdir()
        (d / "config.json").write_text(json.dumps(cfg))
        runs.setdefault(v, {})[s] = d
    runs["random"] = {0: tmp_path / "no-config"}
    diffs, unreadable = pt.run_config_differences(runs)
    assert diffs == {"train.max_wall_s": {"pretrain-none-s0": base["train"]["max_wall_s"],
                                          "pretrain-none-s1": base["train"]["max_wall_s"],
                                          "pretrain-both-s1": 470.0}}
    assert sorted(unreadable) == ["pretrain-gait-s0", "pretrain-random-s0"]
    note = pt.config_note(diffs, unreadable)
    assert note.startswith("The runs' configs differ in more than variant and seed: `train.max_wall_s` 440.0 in "
                           "pretrain-none-s0 and pretrain-none-s1, 470.0 in pretrain-both-s1")
    assert "no readable config.json in pretrain-gait-s0, pretrain-random-s0" in note
    assert pt.config_note({}, []).startswith("The runs' configs differ only in variant and seed")
    # the commonest value is counted, a few other runs are named (more than four: counted too)
    steps = {**{f"pretrain-none-s{s}": 60 for s in range(9)}, **{f"pretrain-gait-s{s}": 32 for s in range(3)}}
    assert pt.config_note({"train.total_env_steps": steps}, []).endswith(
        "`train.total_env_steps` 60 in 9 runs, 32 in pretrain-gait-s0, pretrain-gait-s1 and pretrain-gait-s2.")
    steps.update({f"pretrain-both-s{s}": 32 for s in range(2)})
    assert "32 in 5 runs" in pt.config_note({"train.total_env_steps": steps}, [])


def test_paper_tables_check_runs(tmp_path, capsys):
    """--check-runs prints the runs section and the config check without evaluating or writing:
    exit 0 for a complete set of runs that differ only in variant and seed, 1 once one differs in
    another key or a run is missing."""
    pt = _paper_tables_module()
    src = EXP / "results" / "paper_tables_runs" / "pretrain-none-s2"
    runs = tmp_path / "runs"
    for v in VARIANTS:
        for s in (0, 1):
            d = runs / f"pretrain-{v}-s{s}"
            d.mkdir(parents=True)
            cfg = json.loads((src / "config.json").read_text())
            cfg["seed"], cfg["env"]["perturb"]["mode"] = s, v
            (d / "config.json").write_text(json.dumps(cfg))
            for f in ("final_eval.json", "metrics.jsonl"):
                shutil.copy(src / f, d / f)
            (d / "policy.msgpack").write_bytes(b"not read")
    args = ["--check-runs", "--runs-dir", str(runs), "--seeds", "0", "1", "--out-dir", str(tmp_path / "out")]
    assert pt.main(args) == 0
    out = capsys.readouterr().out
    assert len([l for l in out.splitlines() if l.startswith("| ")]) == 1 + len(VARIANTS) * 2  # header + runs
    assert "32,063,488" in out and "The runs' configs differ only in variant and seed" in out
    cfg = json.loads((runs / "pretrain-gait-s1" / "config.json").read_text())
    cfg["train"]["max_wall_s"] = 470.0
    (runs / "pretrain-gait-s1" / "config.json").write_text(json.dumps(cfg))
    assert pt.main(args) == 1 and "470.0 in pretrain-gait-s1" in capsys.readouterr().out
    assert pt.main(["--check-runs", "--runs-dir", str(runs), "--seeds", "0", "2", "--out-dir", str(tmp_path / "out")]) == 1
    assert "missing (no policy.msgpack): pretrain-none-s2" in capsys.readouterr().out
    assert not (tmp_path / "out").exists()


def test_feedback_tolerance_tiny(tmp_path):
    """The force cap reaches the handle: the walking policy does not follow, so with a 5 N cap the
    person feels at most 5 N, with 30 N more than that; with --no-intent (the hand walks on at the
    onset pace) the same episodes give less force than with the intents (under the arm filter)."""
    out = tmp_path / "ft"
    r = _script("feedback_tolerance.py", "--tiny", "--no-intent", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    blob = json.loads((out / "feedback_tolerance.json").read_text())
    res = blob["results"]["walking_h100"]
    lo, hi = res["5.0"], res["30.0"]
    assert lo["episodes_with_feedback"] > 0 and hi["episodes_with_feedback"] > 0
    assert lo["force"]["mean"] <= 5.0 + 1e-3 < hi["force"]["mean"]
    assert sum(lo["fall_causes"].values()) == round(lo["fell_rate"] * lo["episodes"])
    assert blob["arm_tau_s"] == 0.5 and blob["results"]["walking_h100 (no intent)"]["30.0"]["force"]["mean"] < hi["force"]["mean"]
    md = (out / "feedback_tolerance.md").read_text()
    # two tables, each a header and 2 policy rows x 2 caps; the per-intent cells render the JSON's
    # counts, and the early endings they count (of episodes that got feedback) are within the total
    rows = _rows(md)
    assert "Command: `python experiments/feedback_tolerance.py --tiny" in md and len(rows) == 10
    from mjx_guidedog.follow_eval import INTENT_NAMES as intents
    cells = next(r for r in rows[5:] if r[:2] == ["walking_h100", "5"])[2:]
    assert [c.split(",")[0] for c in cells] == [f"{sum(lo[f'{n}_falls'].values())}/{lo[f'{n}_episodes']}" for n in intents]
    assert sum(int(c.split("/")[0]) for c in cells) <= sum(lo["fall_causes"].values())
    assert _png_ok(out / "feedback_tolerance.png")
    r = _script("feedback_tolerance.py", "--caps", "0", "--policy", "x=nope.msgpack")
    assert r.returncode != 0 and "--caps" in r.stderr


def test_heading_hold_tiny(tmp_path):
    """The bound reaches the env: the walking policy, trained with the heading re-anchored, walks
    the tiny episodes at bound 0 and earns less per step when the reference keeps the whole heading
    error (pi), which the root-pose term now sees; the table renders the JSON."""
    out = tmp_path / "hh"
    r = _script("heading_hold.py", "--tiny", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    blob = json.loads((out / "heading_hold.json").read_text())
    res = blob["results"]["walking_h100"]
    off, full = res["0.0"], res[repr(math.pi)]
    assert off["ended_early"] == 0.0 and off["episode_length"]["mean"] == 40
    assert full["return_per_step"] < off["return_per_step"]
    rows = _rows((out / "heading_hold.md").read_text())
    assert len(rows) == 3 and rows[1][:3] == ["walking_h100", "0", "0.00"]
    assert rows[2][1] == "3.14" and rows[2][2] == f"{full['ended_early']:.2f}"
    assert _png_ok(out / "heading_hold.png")
    r = _script("heading_hold.py", "--bounds", "4", "--policy", "x=nope.msgpack")
    assert r.returncode != 0 and "--bounds" in r.stderr
    (tmp_path / "junk.msgpack").write_bytes(b"not a policy")
    r = _script("heading_hold.py", "--policy", f"x={tmp_path / 'junk.msgpack'}", "--out-dir", tmp_path / "none")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "junk.msgpack" in r.stderr
    assert not (tmp_path / "none").exists()


def test_reference_speed_tiny(tmp_path):
    """The clip really is played at each rate: the reference speed scales with it, and the walking
    policy on its own clip (rate 1) stays up for the whole tiny episode."""
    out = tmp_path / "rs"
    r = _script("reference_speed.py", "--tiny", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads((out / "reference_speed.json").read_text())
    rows = {row["rate"]: row for row in res["rows"]}
    assert set(rows) == {0.8, 1.0}
    assert res["anchors_per_cycle"] == 1 and res["hold_heading_max_rad"] == 0.0  # the walking policy's own
    assert abs(rows[0.8]["reference_speed"] - 0.8 * rows[1.0]["reference_speed"]) < 1e-3
    assert rows[1.0]["fell"] == 0.0 and rows[1.0]["episode_length"] == 20
    # the turning sweep: one row per yaw rate, the robot's yaw rate measured (rad/s)
    (yaw,) = res["yaw_rows"]
    assert yaw["yaw_rate_ref"] == 0.4 and abs(yaw["yaw_rate"]) < 5.0 and yaw["summary"]["settings"]["reference_yaw_rate"] == 0.4
    md = (out / "reference_speed.md").read_text()
    assert "Command: `python experiments/reference_speed.py --tiny" in md and len(_rows(md)) == 5
    assert "| +0.40 |" in md
    assert _png_ok(out / "reference_speed.png")
    # --stride-share 1: the env's stride-scaled reference at speed factor 0.8 (the same reference
    # speed as the clip at rate 0.8, the walking criterion's speed with it)
    r = _script("reference_speed.py", "--tiny", "--stride-share", "1", "--rates", "0.8", "--yaw-rates",
                "--out-dir", tmp_path / "stride")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    st = json.loads((tmp_path / "stride" / "reference_speed.json").read_text())
    (row,) = st["rows"]
    assert st["stride_share"] == 1.0 and row["summary"]["settings"]["reference_rate"] == 0.8
    assert abs(row["reference_speed"] - rows[0.8]["reference_speed"]) < 2e-3
    assert "stride scaled by k^1" in (tmp_path / "stride" / "reference_speed.md").read_text()
    for bad in (["--rates", "0"], ["--policy", str(tmp_path / "nope.msgpack")], ["--stride-share", "1.5"]):
        r = _script("reference_speed.py", "--tiny", "--out-dir", tmp_path / "x", *bad)
        assert r.returncode == 2 and bad[0] in r.stderr and not (tmp_path / "x").exists()


def test_experiment_scripts_keep_the_policys_own_anchoring(tmp_path):
    """A base trained with two re-anchorings per cycle and stride-scaled speeds is probed with them
    unless told otherwise: the command oracle and the reference-speed sweep read
    episode.anchors_per_cycle and reference_stride_share from the policy. (Also the oracle's
    --mirror rows.)"""
    sys.path.insert(0, str(EXP))
    try:
        import paper_tables as pt
    finally:
        sys.path.pop(0)
    from mjx_guidedog import checkpoint

    actor, normalizer, meta = checkpoint.load_policy(pt.WALKING)
    meta["env"]["episode"]["anchors_per_cycle"] = 2
    meta["env"]["episode"]["reference_stride_share"] = 1.0
    meta["env"]["episode"]["hold_progress_max_m"] = 0.1
    two = tmp_path / "anchors2.msgpack"
    checkpoint.save_policy(two, actor, normalizer, meta)
    r = _script("command_oracle.py", "--tiny", "--policy", two, "--episodes", 2, "--steps", 40, "--mirror",
                "--out-dir", tmp_path / "co")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads((tmp_path / "co" / "command_oracle.json").read_text())
    assert res["anchors_per_cycle"] == 2 and res["hold_heading_max_rad"] == 0.0  # the policy's own
    assert res["reference_stride_share"] == 1.0 and res["hold_progress_max_m"] == 0.1
    assert "(speed factor: clip rate k^0, stride k^1)" in (tmp_path / "co" / "command_oracle.md").read_text()
    # --mirror: the mirror image alone and with the oracle's commands, a different policy in the same episodes
    res = res["results"]
    assert set(res) == {"base", "oracle x1", "mirror image", "mirror image oracle x1"}
    assert res["mirror image"]["along_command"]["mean"] != res["base"]["along_command"]["mean"]
    assert res["mirror image oracle x1"]["along_command"]["mean"] != res["mirror image"]["along_command"]["mean"]
    assert "2 re-anchoring(s) per cycle" in (tmp_path / "co" / "command_oracle.md").read_text()
    # the reference-speed sweep: the policy's own anchoring unless told (test_reference_speed_tiny
    # checks the one-anchor walking policy's own), and each flag overrides it
    out = tmp_path / "rs_own"
    r = _script("reference_speed.py", "--tiny", "--policy", two, "--rates", "1.0", "--yaw-rates", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads((out / "reference_speed.json").read_text())
    assert res["anchors_per_cycle"] == 2 and res["hold_heading_max_rad"] == 0.0  # the policy's own
    assert res["stride_share"] == 1.0 and res["hold_progress_max_m"] == 0.1
    out = tmp_path / "rs_set"
    r = _script("reference_speed.py", "--tiny", "--policy", two, "--rates", "1.0", "--yaw-rates", "--anchors-per-cycle", "1",
                "--hold-heading", "0.3", "--hold-progress", "0", "--stride-share", "0", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads((out / "reference_speed.json").read_text())
    assert res["anchors_per_cycle"] == 1 and res["hold_heading_max_rad"] == 0.3 and res["stride_share"] == 0.0
    assert res["hold_progress_max_m"] == 0.0
    assert "keeping up to 0.3 rad of heading error" in (out / "reference_speed.md").read_text()
    for bad in (["--anchors-per-cycle", "0"], ["--hold-heading", "4"], ["--hold-progress", "0.6"], ["--stride-share", "-1"]):
        r = _script("reference_speed.py", "--tiny", *bad, "--out-dir", tmp_path / "x")
        assert r.returncode == 2 and bad[0] in r.stderr and not (tmp_path / "x").exists()


def test_mirror_probe_tiny(tmp_path):
    """The symmetric clip measures as symmetric (so the asymmetry reported for the base is the
    base's); beta 0 is the base, which stays up, and beta 1 acts differently; bad flags refused."""
    out = tmp_path / "mp"
    r = _script("mirror_probe.py", "--tiny", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads((out / "mirror_probe.json").read_text())
    assert max(res["clip_asymmetry"]) < 1e-3
    sym = res["symmetry"]["action"]
    assert len(sym["asymmetry"]) == 12 and min(sym["spread"]) > 0 and max(sym["asymmetry"]) > 1e-3
    rows = {row["beta"]: row for row in res["blend"]}
    assert set(rows) == {0.0, 1.0} and rows[0.0]["survived"] == 1.0
    assert rows[0.0]["yaw_rate"] != rows[1.0]["yaw_rate"]
    md = (out / "mirror_probe.md").read_text()
    assert "Command: `python experiments/mirror_probe.py --tiny" in md and _png_ok(out / "mirror_probe.png")
    for bad in (["--betas", "3"], ["--steps", "50"], ["--policy", str(tmp_path / "nope.msgpack")]):
        r = _script("mirror_probe.py", "--tiny", "--out-dir", tmp_path / "x", *bad)
        assert r.returncode == 2 and bad[0] in r.stderr and not (tmp_path / "x").exists()


def test_command_oracle_tiny(tmp_path):
    """The oracle really commands the reference: on the same episodes its motion differs from the
    base policy's; one row per controller; bad ranges are refused before anything is written."""
    out = tmp_path / "co"
    r = _script("command_oracle.py", "--tiny", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads((out / "command_oracle.json").read_text())["results"]
    assert set(res) == {"base", "oracle x1"}
    assert res["base"]["episodes_with_feedback"] > 0
    assert res["base"]["along_command"]["mean"] != res["oracle x1"]["along_command"]["mean"]
    md = (out / "command_oracle.md").read_text()
    assert "Command: `python experiments/command_oracle.py --tiny" in md and len(_rows(md)) == 3
    assert _png_ok(out / "command_oracle.png")
    # --net: every row's motion net of the base alone in the force-free twin of the same episodes
    r = _script("command_oracle.py", "--tiny", "--net", "--hold-heading", "0.3", "--perturb-set", "feedback_arm_relative=true",
                "--out-dir", tmp_path / "net")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    net = json.loads((tmp_path / "net" / "command_oracle.json").read_text())
    assert net["net_of_base_twin"] and net["hold_heading_max_rad"] == 0.3 and net["perturb_set"] == ["feedback_arm_relative=true"]
    base = net["results"]["base"]
    shown = [n for n in ("pull_back", "push_forward", "twist_left", "twist_right") if base[f"{n}_episodes"]]
    assert shown and all(0.0 <= s["net_followed_rate"] <= 1.0 for s in net["results"].values())
    # the twin moved by itself, so the net differs from the raw motion
    assert any(base[f"{n}_net_along"] != base[f"{n}_along"] for n in shown)
    assert all(0.0 <= base[f"{n}_net_followed"] <= 1.0 for n in shown)
    assert re.search(r"\([+-]\d\.\d\d, \d+%\)", (tmp_path / "net" / "command_oracle.md").read_text())
    assert "net of the base's twin" in (tmp_path / "net" / "command_oracle.md").read_text()
    for bad in (["--rates", "1.1", "1.2"], ["--yaw-rates", "0.1", "0.4"], ["--gains", "0"], ["--force-cap", "0"],
                ["--anchors-per-cycle", "0"], ["--hold-heading", "-0.1"]):
        r = _script("command_oracle.py", "--tiny", "--out-dir", tmp_path / "x", *bad)
        assert r.returncode == 2 and bad[0] in r.stderr and not (tmp_path / "x").exists()


def test_intent_decoder_tiny(tmp_path):
    """The off-line decoder trains, is saved in a file load_decoder accepts, and command_oracle.py
    --decoder evaluates its command on the same episodes as the others (a row with the share of
    feedback steps it names); bad flags and a bad decoder file are refused before anything is
    written."""
    from mjx_guidedog.agents import intent as intent_lib

    out = tmp_path / "id"
    r = _script("intent_decoder.py", "--tiny", "--perturb-set", "feedback_stiffness=6", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    _, meta = intent_lib.load_decoder(out / "decoder.msgpack")
    assert meta["window"] == 16 and meta["features"] == ["torque", "joint_vel", "imu"]
    res = json.loads((out / "intent_decoder.json").read_text())
    assert set(res["results"]) == {"all", "policy alone", "true intent's command"}
    assert sum(r["samples"] for k, r in res["results"].items() if k != "all") == res["results"]["all"]["samples"] > 0
    assert len(res["curve"]) == 20 and res["train_steps"] == 40  # 50 rounded down to 20 chunks of 2
    assert res["perturb_set"] == ["feedback_stiffness=6"]  # the person the episodes were walked with
    md = (out / "intent_decoder.md").read_text()
    assert "Command: `python experiments/intent_decoder.py --tiny" in md and "N, feedback_stiffness=6, DR" in md and _png_ok(out / "intent_decoder.png")
    co = tmp_path / "co"
    r = _script("command_oracle.py", "--tiny", "--decoder", out / "decoder.msgpack", "--push", 40, "--dr", "--out-dir", co)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert json.loads((co / "command_oracle.json").read_text())["dr"] is True
    assert "DR on" in (co / "command_oracle.md").read_text()
    push = json.loads((co / "command_oracle.json").read_text())["random_push"]
    assert set(push) == {"base", "decoder x1"} and all(0.0 <= s["fell_rate"] <= 1.0 for s in push.values())
    assert "Random pushes, no person (4 episodes of 40 steps, DR on" in (co / "command_oracle.md").read_text()
    rows = json.loads((co / "command_oracle.json").read_text())["results"]
    assert set(rows) == {"base", "oracle x1", "decoder x1"}
    assert 0.0 <= rows["decoder x1"]["intent_decoded"] <= 1.0 and "intent_decoded" not in rows["oracle x1"]
    assert "decoder's most probable class is the acting intent: decoder x1" in (co / "command_oracle.md").read_text()
    for bad in (["--oracle-share", "2"], ["--episodes", "3"], ["--window", "0"]):
        r = _script("intent_decoder.py", "--tiny", "--out-dir", tmp_path / "x", *bad)
        assert r.returncode == 2 and bad[0] in r.stderr and not (tmp_path / "x").exists()
    junk = tmp_path / "junk.msgpack"
    junk.write_bytes(b"junk")
    for bad, msg in ((["--decoder", tmp_path / "none.msgpack"], "--decoder"), (["--decoder", junk], "not an intent decoder file"),
                     (["--push", 10], "--push")):
        r = _script("command_oracle.py", "--tiny", *bad, "--out-dir", tmp_path / "x")
        assert r.returncode == 2 and msg in r.stderr and not (tmp_path / "x").exists()


def test_correction_probe_tiny(tmp_path):
    """The constant correction acts only through its intent's row: on the same final episodes an
    intent whose searched delta is still zero moves exactly as the base does, one whose delta moved
    moves differently; deltas stay in [-1, 1]; bad flags are refused before anything is written."""
    out = tmp_path / "cp"
    r = _script("correction_probe.py", "--tiny", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads((out / "correction_probe.json").read_text())
    assert len(res["history"]) == 1 and len(res["mean_delta"]) == 4
    assert res["basis"] == "constant" and all(len(terms) == 1 for terms in res["mean_delta"])
    rows = [terms[0] for terms in res["mean_delta"]]
    assert all(len(row) == 12 and all(-1.0 <= v <= 1.0 for v in row) for row in rows)
    base, const = res["results"]["base"], res["results"]["constant per intent"]
    names = ("pull_back", "push_forward", "twist_left", "twist_right")
    checked = 0
    for name, row in zip(names, rows):
        if base[f"{name}_episodes"] == 0:
            continue
        moved = any(v != 0.0 for v in row)
        assert (const[f"{name}_along"] != base[f"{name}_along"]) == moved, name
        checked += 1
    assert checked > 0
    md = (out / "correction_probe.md").read_text()
    assert "Command: `python experiments/correction_probe.py --tiny" in md and _png_ok(out / "correction_probe.png")
    assert [r_[0] for r_ in _rows(md)[1:6]] == ["base", "constant per intent", "constant, intent-blind",
                                                "constant, twists mirrored", "the base's mirror image"]
    # the same deltas evaluated again with no force: nothing at the handle, the deltas kept
    # (on another base: --base is read, and recorded as the policy probed)
    other = EXP / "results" / "pretrain_gpu_h100_both_rsi" / "policy.msgpack"
    r = _script("correction_probe.py", "--tiny", "--from-json", out / "correction_probe.json", "--final-cap", "0",
                "--base", other, "--out-dir", tmp_path / "cp0")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res0 = json.loads((tmp_path / "cp0" / "correction_probe.json").read_text())
    assert res0["mean_delta"] == res["mean_delta"] and res0["final_cap"] == 0.0
    assert res["policy"].endswith("random_rsi/policy.msgpack") and res0["policy"].endswith("both_rsi/policy.msgpack")
    assert all(s["force"]["mean"] == 0.0 for s in res0["results"].values())
    (tmp_path / "junk.json").write_text("{}")
    for bad in (["--scale", "0"], ["--population", "3"], ["--run", str(tmp_path)], ["--final-cap", "-1"],
                ["--base", str(tmp_path / "none.msgpack")],
                ["--from-json", str(tmp_path / "junk.json")],
                ["--from-json", str(out / "correction_probe.json"), "--basis", "phase"]):
        r = _script("correction_probe.py", "--tiny", "--out-dir", tmp_path / "x", *bad)
        assert r.returncode == 2 and bad[0] in r.stderr and not (tmp_path / "x").exists()


def test_twist_symmetry_tiny(tmp_path):
    """Four rows (two of the force models x base / mirror image) in the same episodes; the standing robot
    under the constant twist turns equal and opposite ways (the model is symmetric); bad flags are
    refused before anything is written."""
    out = tmp_path / "ts"
    r = _script("twist_symmetry.py", "--tiny", "--models", "follow", "constant3", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads((out / "twist_symmetry.json").read_text())
    assert [(x["force"], x["policy"]) for x in res["rows"]] == [
        ("reactive, arm 0.5 s", "base"), ("reactive, arm 0.5 s", "mirror image"),
        ("constant 3 N", "base"), ("constant 3 N", "mirror image")]
    assert all(0.0 <= x["fell_rate"] <= 1.0 for x in res["rows"])
    left, right = res["standing_yaw"]["twist_left"], res["standing_yaw"]["twist_right"]
    assert left < -1e-3 and right == pytest.approx(-left, rel=0.1)  # the handle is behind the COM: turns away
    assert res["anchors_per_cycle"] == 1 and res["hold_heading_max_rad"] == 0.0  # the base's own, not the run's
    md = (out / "twist_symmetry.md").read_text()
    assert "Command: `python experiments/twist_symmetry.py --tiny" in md and len(_rows(md)) == 5
    for bad in (["--episodes", "3"], ["--policy", str(tmp_path / "none.msgpack")], ["--run", str(tmp_path)]):
        r = _script("twist_symmetry.py", "--tiny", "--out-dir", tmp_path / "x", *bad)
        assert r.returncode == 2 and bad[0] in r.stderr and not (tmp_path / "x").exists()


def test_twist_symmetry_phase_profile_tiny(tmp_path):
    """--phase-profile: the same episodes under twist left, twist right and no force, start phases
    over the whole cycle; per policy the shares and an onset-phase profile whose bins hold every
    kept episode; a plot. --anchors-per-cycle and --hold-heading reach the episodes' config and the
    outputs."""
    import numpy as np

    out = tmp_path / "pp"
    r = _script("twist_symmetry.py", "--tiny", "--phase-profile", "--anchors-per-cycle", "2", "--hold-heading", "0.1",
                "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads((out / "phase_profile.json").read_text())
    assert res["anchors_per_cycle"] == 2 and res["hold_heading_max_rad"] == 0.1 and set(res["stats"]) == {"base", "mirror image"}
    for who, st in res["stats"].items():
        data = res["episodes_data"][who]
        assert 0 < st["n"] == data["kept"] <= data["episodes"] == 8
        assert sum(b["n"] for b in st["bins"]) == st["n"]
        ph = np.asarray(data["onset_phase"])
        assert ((ph >= 0) & (ph < 1)).all() and np.ptp(ph) > 0.25  # spread over the stride, not 0-0.3 s
        assert st["left"] == pytest.approx(np.mean(data["share_left"]))
    md = (out / "phase_profile.md").read_text()
    assert "Command: `python experiments/twist_symmetry.py --tiny --phase-profile" in md and "phase 0 + k/2, keeping up to 0.1 rad" in md
    assert _png_ok(out / "phase_profile.png")
    for bad in (["--anchors-per-cycle", "0"], ["--hold-heading", "-0.1"]):
        r = _script("twist_symmetry.py", "--tiny", "--phase-profile", *bad, "--out-dir", tmp_path / "x")
        assert r.returncode == 2 and bad[0] in r.stderr and not (tmp_path / "x").exists()


def test_correction_probe_mirror():
    """mirror() swaps the left and right legs, negates the hip abduction and the phase terms, and
    is its own inverse."""
    import numpy as np

    sys.path.insert(0, str(EXP))
    try:
        import correction_probe as cp
    finally:
        sys.path.remove(str(EXP))
    c = np.arange(36.0).reshape(3, 12) + 1.0
    m = cp.mirror(c)
    np.testing.assert_array_equal(m[0], [-4, 5, 6, -1, 2, 3, -10, 11, 12, -7, 8, 9])  # FR <- FL, ...
    np.testing.assert_array_equal(m[1, 3:6], [13, -14, -15])  # FL <- FR, sin negated (hip twice)
    np.testing.assert_array_equal(cp.mirror(m), c)
    np.testing.assert_array_equal(cp.mirror(c[:1]), m[:1])  # the constant basis alone


def test_intent_probe_tiny(tmp_path):
    """One row per candidate input; "none" samples are exactly steps 10-29 of every episode (no
    episode falls before the onset in the tiny run); --force reaches the env; bad flags are
    refused before anything is written."""
    out = tmp_path / "ip"
    r = _script("intent_probe.py", "--tiny", "--force", "3", "3", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads((out / "intent_probe.json").read_text())
    assert res["class_counts"][0] == res["episodes"] * 20 and sum(res["class_counts"][1:]) > 0
    assert res["force_n"] == [3.0, 3.0]
    assert set(res["results"]) == {"residual input", "observation", "obs + gyro", "sensor window", "window + gyro",
                                   "handle force", "residual + force"}
    dims = {k: v["dim"] for k, v in res["results"].items()}
    assert dims["obs + gyro"] == dims["observation"] + 3 and dims["window + gyro"] == dims["sensor window"] + 3 * 16
    md = (out / "intent_probe.md").read_text()
    assert dims["handle force"] == 2 and dims["residual + force"] == dims["residual input"] + 2
    assert "Command: `python experiments/intent_probe.py --tiny" in md and len(_rows(md)) == 8 and "forces 3-3 N" in md
    assert _png_ok(out / "intent_probe.png")
    for bad in (["--episodes", "3"], ["--window", "0"], ["--policy", str(tmp_path / "none.msgpack")],
                ["--force", "5", "2"]):
        r = _script("intent_probe.py", "--tiny", "--out-dir", tmp_path / "x", *bad)
        assert r.returncode == 2 and bad[0] in r.stderr and not (tmp_path / "x").exists()


def test_intent_probe_fits_a_separable_problem():
    """The probe is a real classifier: 5 Gaussian blobs far apart are told apart on fresh samples,
    and the score's confusion matrix and per-class recall agree with a hand count."""
    import numpy as np
    import jax

    sys.path.insert(0, str(EXP))
    try:
        import intent_probe as ip
    finally:
        sys.path.remove(str(EXP))
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(5, 6)) * 6
    y_tr, y_te = rng.integers(0, 5, 500), rng.integers(0, 5, 200)
    x_tr = centres[y_tr] + rng.normal(size=(500, 6))
    x_te = centres[y_te] + rng.normal(size=(200, 6))
    pred = ip.fit_probe(x_tr.astype(np.float32), y_tr, x_te.astype(np.float32), 300, jax.random.PRNGKey(0))
    assert (pred == y_te).mean() > 0.97
    s = ip.score(np.array([0, 1, 1, 2]), np.array([0, 1, 2, 2]), np.array([-1, 3, 10, 40]), 1 / 30)
    assert s["confusion"][2] == [0, 1, 1, 0, 0] and s["per_class"][:3] == [1.0, 1.0, 0.5]
    assert s["feedback_accuracy"] == 2 / 3 and [s["accuracy_by_time"][i] for i in (0, 1, 3)] == [1.0, 0.0, 1.0]


def test_finetune_curves_from_committed_runs(tmp_path):
    """The pre-training vs fine-tuning page from committed metrics: one row per run with its last
    logged values (read back from metrics.jsonl), the PNG, and one-line errors (exit 2, nothing
    written) for a folder without metrics and a --run without a label."""
    res = EXP / "results"
    pre, ft = res / "pretrain_gpu_h100_both_rsi", res / "finetune_cpu"
    out = tmp_path / "fc"
    r = _script("finetune_curves.py", "--pretrain", pre, "--run", f"reward={ft}", "--out-dir", out, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = _rows((out / "finetune_curves.md").read_text())[1:]
    assert [row[0] for row in rows] == ["pre-training", "reward"]
    last = [json.loads(l) for l in (ft / "metrics.jsonl").read_text().splitlines()]
    ev = [row["eval_return"] for row in last if row.get("eval_return") is not None]
    assert rows[1][3] == f"{int(last[-1]['env_steps']):,}" and rows[1][5].endswith(f"/ {ev[-1]:.3g}")
    assert rows[1][7] == "0" and rows[1][8].startswith("- / ")  # no critic warm-up in that run
    assert _png_ok(out / "finetune_curves.png")
    # a run with train.actor_warmup_env_steps: where the actor starts, and its episode length then
    warm = res / "finetune_cpu_walking_warmup_ft"
    r = _script("finetune_curves.py", "--pretrain", res / "pretrain_gpu_h100_random_rsi", "--run", f"warm={warm}",
                "--out-dir", tmp_path / "fw", timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    row = _rows((tmp_path / "fw" / "finetune_curves.md").read_text())[2]
    wrows = [json.loads(l) for l in (warm / "metrics.jsonl").read_text().splitlines()]
    lengths = [(w["env_steps"], w["train_episode_length"]) for w in wrows if w.get("train_episode_length") is not None]
    then = [v for step, v in lengths if step <= 50000]
    assert row[7] == "50,000" and row[8] == f"{then[-1]:.3g} / {lengths[-1][1]:.3g}"
    r = _script("finetune_curves.py", "--pretrain", tmp_path, "--run", f"reward={ft}", "--out-dir", tmp_path / "bad")
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "metrics.jsonl" in r.stderr
    r = _script("finetune_curves.py", "--pretrain", pre, "--run", str(ft), "--out-dir", tmp_path / "bad")
    assert r.returncode == 2 and "LABEL=DIR" in r.stderr and not (tmp_path / "bad").exists()


def test_compare_runs_from_committed_runs(tmp_path):
    """Runs compared by setting, from committed pretrain runs: each run's row is its final_eval.json,
    each setting's row the mean over its runs, the config keys that differ are named, the PNG is
    written; one-line errors (exit 2, nothing written) for one run, a repeated directory and a
    folder that is not a run."""
    runs = EXP / "results" / "paper_tables_runs"
    given = [("gait", runs / "pretrain-gait-s1"), ("gait", runs / "pretrain-gait-s2"), ("none", runs / "pretrain-none-s1")]
    out = tmp_path / "cmp"
    r = _script("compare_runs.py", *[x for label, d in given for x in ("--run", f"{label}={d}")], "--out-dir", out,
                timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    md = (out / "compare_runs.md").read_text()
    rows = _rows(md)
    finals = [json.loads((d / "final_eval.json").read_text()) for _, d in given]
    per_run = {row[0]: row for row in rows if row[0].endswith(("-s1", "-s2"))}
    assert list(per_run) == ["gait-s1", "gait-s2", "none-s1"]
    for (name, row), f in zip(per_run.items(), finals):
        assert row[2] == str(f["env_steps"]) and row[6].startswith(f"{f['episode_return']['mean']:.2f} +- ")
    gait = next(row for row in rows if row[0] == "gait")
    mean = (finals[0]["episode_return"]["mean"] + finals[1]["episode_return"]["mean"]) / 2
    assert gait[1] == "2" and gait[2].startswith(f"{mean:.2f} +- ") and "[+-" in gait[2]
    # the variant and the seed are not named; gait-s2 ran on an H200 with a step cap (the README there)
    assert "`env.perturb.mode`" not in md
    assert "`train.total_env_steps` 60000000 in gait-s1 and none-s1, 32000000 in gait-s2." in md
    blob = json.loads((out / "compare_runs.json").read_text())
    assert blob["settings"]["none"]["runs"] == 1 and blob["runs"]["none-s1"]["seed"] == 1
    # one panel per logged curve, the evaluation's forward speed among them
    assert blob["curves"] == ["eval_return", "train_episode_return", "train_episode_length", "eval_forward_speed"]
    assert _png_ok(out / "compare_runs.png")
    bad = tmp_path / "bad"
    for args in ([f"a={given[0][1]}"], [f"a={given[0][1]}", f"b={given[0][1]}"], [f"a={given[0][1]}", f"b={tmp_path}"]):
        r = _script("compare_runs.py", *[x for a in args for x in ("--run", a)], "--out-dir", bad)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()[-1]) < 300 and not bad.exists(), r.stderr
    assert "no metrics.jsonl" in r.stderr


def test_run_diff_tells_a_copy_from_another_run(tmp_path):
    """Step-by-step metrics of committed GPU runs: a copy of a run (its policy file changed by one
    byte) is the same run at every step, the bf16 run of the same command differs from the first
    logged step on; one-line errors (exit 2, nothing written) for one run and a folder without
    metrics."""
    runs = EXP / "results" / "pretrain_gpu_h100_random_critic_dtype"
    f32, bf16 = runs / "float32", runs / "bfloat16"
    for name, d in (("a", f32), ("b", f32)):
        (tmp_path / name).mkdir()
        shutil.copy(d / "metrics.jsonl", tmp_path / name / "metrics.jsonl")
    (tmp_path / "a" / "policy.msgpack").write_bytes(b"\x00\x01")
    (tmp_path / "b" / "policy.msgpack").write_bytes(b"\x00\x02")
    out = tmp_path / "diff"
    r = _script("run_diff.py", "--run", tmp_path / "a", "--run", tmp_path / "b", "--run", bf16, "--out-dir", out, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    blob = json.loads((out / "run_diff.json").read_text())
    copy, other = blob["runs"]
    n = len((f32 / "metrics.jsonl").read_text().splitlines())
    assert copy["compare"]["identical"] and copy["compare"]["common_steps"] == n and copy["same_policy"] is False
    assert not other["compare"]["identical"] and other["same_policy"] is None
    first = json.loads((f32 / "metrics.jsonl").read_text().splitlines()[0])["step"]
    assert other["compare"]["first_differing_step"] == first
    assert all(t["metric"] not in ("wall_time_s", "env_steps_per_s") for t in other["compare"]["last_step_top"])
    rows = _rows((out / "run_diff.md").read_text())
    assert rows[1][2] == "yes" and rows[2][2] == "no" and rows[1][-1] == "no"
    bad = tmp_path / "bad"
    for args in ([f32], [f32, tmp_path]):
        r = _script("run_diff.py", *[x for a in args for x in ("--run", a)], "--out-dir", bad)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()[-1]) < 300 and not bad.exists(), r.stderr
    assert "metrics.jsonl" in r.stderr


def test_classifier_scaling_table_and_plot(tmp_path):
    """The scaling page from the committed CPU classifier runs: sorted by env steps, the seen set
    shown where a run has one, a clear error for a folder without results."""
    res = EXP / "results"
    runs = [res / "classifier_cpu_more_rollouts" / "x4", res / "classifier_cpu_features"]
    r = _script("classifier_scaling.py", *runs, "--out", tmp_path / "s", timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = _rows((tmp_path / "s" / "scaling.md").read_text())[1:]  # past the header
    assert len(rows) == 2
    steps = [int(row[0].replace(",", "")) for row in rows]
    assert steps == sorted(steps)
    want = json.loads((runs[0] / "results.json").read_text())["lstm"]
    assert rows[1][2:5] == [f"{100 * want[s]['accuracy']:.2f}%" for s in ("train", "seen", "test")]
    assert rows[0][3] == "-"  # no seen set in that run
    cfg = json.loads((runs[0] / "results.json").read_text())["config"]
    assert rows[1][-2].startswith(f"{cfg['model']['hidden']} units, batch {cfg['train']['batch_size']}, ")
    assert _png_ok(tmp_path / "s" / "scaling.png")
    r = _script("classifier_scaling.py", tmp_path, "--out", tmp_path / "bad", timeout=300)
    assert r.returncode == 2 and r.stderr.startswith("error: ") and not (tmp_path / "bad").exists()


CLASSIFIER = EXP / "results" / "classifier_gpu_h100_features" / "classifier.msgpack"


@pytest.mark.skipif(not CLASSIFIER.is_file(), reason="no committed classifier")
def test_classifier_generalisation_tiny(tmp_path):
    """The committed classifier on two tiny fresh sets: the seen set holds the training people on
    seed stream 2, the test set the held-out people on stream 1; accuracies are real numbers."""
    out = tmp_path / "gen"
    r = _script("classifier_generalisation.py", "--classifier", CLASSIFIER, "--windows", 16,
                "--set", "data.num_envs=16", "--set", "data.chunk_steps=100", "--set", "data.max_chunks=6",
                "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    blob = json.loads((out / "generalisation.json").read_text())
    from mjx_guidedog import gait

    seen, test = blob["sets"]["seen"], blob["sets"]["test"]
    assert seen["rng_fold"] == 2 and set(seen["people"]) == set(gait.bank_ids("train"))
    assert test["rng_fold"] == 1 and set(test["people"]) == set(gait.bank_ids("heldout"))
    for s in (seen, test):
        assert s["windows"] == 16 and 0.0 <= s["metrics"]["accuracy"] <= 1.0
    assert len(_rows((out / "generalisation.md").read_text())) == 3
    r = _script("classifier_generalisation.py", "--classifier", tmp_path / "none.msgpack", "--out-dir", tmp_path / "x")
    assert r.returncode == 2 and "classifier file not found" in r.stderr and not (tmp_path / "x").exists()


@pytest.mark.parametrize("run", ["classifier_cpu_features", "classifier_cpu_more_rollouts/x4", "classifier_gpu_h100_2x_rollouts"])
def test_classifier_report_with_and_without_a_seen_set(tmp_path, run):
    """The results page from a committed run's results.json: the seen-set table appears exactly
    when the run built a seen set (runs made before it existed, and the default, have none)."""
    src = EXP / "results" / run
    (tmp_path / "run").mkdir()
    shutil.copy(src / "results.json", tmp_path / "run" / "results.json")
    shutil.copy(src / "classifier_confusion.png", tmp_path / "run" / "confusion.png")
    shutil.copy(src / "classifier_window_length.png", tmp_path / "run" / "accuracy_vs_window.png")
    out = tmp_path / "page" / "classifier_results.md"
    r = _script("classifier_report.py", tmp_path / "run", "--out", out, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    md = out.read_text()
    lstm = json.loads((src / "results.json").read_text())["lstm"]
    assert ("| seen | train |" in md) == ("seen" in lstm)
    # per-person accuracy came with the seen set; older results.json files lack it
    assert ("windows per person" in md) == ("per_person_gait_accuracy" in lstm["test"])
    # a run without the per-length LSTMs says so instead of "separate models (0 updates each)"
    swept = json.loads((src / "results.json").read_text())["config"]["train"]["sweep_updates"] > 0
    assert ("Separate models (" in md) == swept and ("No LSTM per length" in md) == (not swept)


def test_summarize_follow_shows_the_correction_rows_only_where_recorded(tmp_path):
    """A follow_eval.json from before the correction was measured (a committed one with the
    correction_* keys taken out) gives no correction rows; with them, the rows appear with the
    residual's values and "-" for the base policy, which has no base action to be corrected against."""
    res = json.loads((EXP / "results" / "residual_cpu_walking_w16_cap3_vel_scale01" / "follow_eval.json").read_text())
    for ctrl in (v for v in res.values() if isinstance(v, dict)):
        for group, key in (("follow", "correction_feedback"), ("follow", "correction_free"), ("random_push", "correction")):
            ctrl[group].pop(key, None)
    old, new = tmp_path / "old", tmp_path / "new"
    old.mkdir()
    new.mkdir()
    (old / "follow_eval.json").write_text(json.dumps(res))
    r = _script("summarize_follow.py", old, "--command", "c", "--machine", "m", timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "correction" not in (old / "follow_summary.md").read_text()
    res["residual"]["follow"].update(correction_feedback=0.0123, correction_free=0.0045)
    res["residual"]["random_push"]["correction"] = 0.0067
    (new / "follow_eval.json").write_text(json.dumps(res))
    r = _script("summarize_follow.py", new, "--command", "c", "--machine", "m", timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = {row[0]: row[1:] for row in _rows((new / "follow_summary.md").read_text())}
    during = [k for k in rows if k.startswith("mean correction") and "during feedback" in k]
    assert len(during) == 1 and rows[during[0]] == ["-", "0.012"]
    assert [v for k, v in rows.items() if "under random pushes (deterministic)" in k] == [["-", "0.007"]]
    assert "net of their force-free twin" not in (new / "follow_summary.md").read_text()  # written before the twin was run
    for ctrl, net in (("pretrained", -0.25), ("residual", 0.125)):
        res[ctrl]["follow"].update(net_followed_rate=0.5, pull_back_net_along=net)
    (new / "follow_eval.json").write_text(json.dumps(res))
    r = _script("summarize_follow.py", new, "--command", "c", "--machine", "m", timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = {row[0]: row[1:] for row in _rows((new / "follow_summary.md").read_text())}
    assert [v for k, v in rows.items() if "net of their force-free twin" in k] == [["0.500", "0.500"]]
    assert "(net -0.250)" in rows["pull_back"][0] and "(net +0.125)" in rows["pull_back"][1]
    assert "(net" not in rows["push_forward"][0]
    assert "commanded way)" not in rows["pull_back"][0]  # a file written before the per-intent rate
    res["residual"]["follow"]["pull_back_net_followed"] = 0.75
    (new / "follow_eval.json").write_text(json.dumps(res))
    r = _script("summarize_follow.py", new, "--command", "c", "--machine", "m", timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = {row[0]: row[1:] for row in _rows((new / "follow_summary.md").read_text())}
    assert "(net +0.125, 75% the commanded way)" in rows["pull_back"][1] and "commanded way)" not in rows["pull_back"][0]


def test_device_scripts_parse():
    """Every device-call script is valid bash (`bash -n`): they run only on the device machine,
    where a syntax error is found after the machine's start and the wheels' install, at the cost
    of device time."""
    scripts = sorted((EXP / "gpu").glob("*.sh"))
    assert len(scripts) >= 5, scripts
    for path in scripts:
        r = subprocess.run(["bash", "-n", str(path)], capture_output=True, text=True)
        assert r.returncode == 0, f"{path.name}: {r.stderr}"


def test_force_floor_tiny(tmp_path):
    """The env's hand model on an idealised straight-moving robot: one that keeps walking feels
    the cap's force for the whole 4 s; matching the hand's speed change lowers it where the cap
    leaves room (30 N); a follower allowed a wider speed range feels less; a bad flag is one line."""
    out = tmp_path / "ff"
    r = _script("force_floor.py", "--tiny", "--force-cap", "30", "--out-dir", out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    res = json.loads((out / "force_floor.json").read_text())
    rows = res["rows"]
    assert len(rows) == 2 * (2 * 2 + 2 * 2 * 2)  # intents x (speed shares x delays + 2 loops x ranges x gains)

    def force(**want):
        (row,) = [x for x in rows if all(x[k] == v for k, v in want.items())]
        return row["mean_force_n"]

    for intent in ("pull_back", "push_forward"):
        walking = force(follower="speed", intent=intent, share=0.0, delay_s=0.0)
        assert 0.85 * 30 <= walking <= 30.0 + 1e-3, walking  # the hand runs away: the cap, nearly all along
        assert force(follower="speed", intent=intent, share=1.0, delay_s=0.0) < 0.75 * walking
        for kind, gain in (("admittance", 4.0), ("tracker", 1.0)):
            assert force(follower=kind, intent=intent, dv_max=0.8, gain=gain) < force(follower=kind, intent=intent, dv_max=0.1, gain=gain)
    assert all(abs(x["feedback_s"] - 4.0) < 0.05 for x in rows)  # 4 s of the intent, as in follow_eval
    md = (out / "force_floor.md").read_text()
    assert "Command: `python experiments/force_floor.py --tiny" in md and len(_rows(md)) == 3 * (1 + 4)
    assert _png_ok(out / "force_floor.png")
    bad = _script("force_floor.py", "--tiny", "--lag", "0", "--out-dir", tmp_path / "bad")
    assert bad.returncode == 2 and bad.stderr.strip() == "error: --lag: 0 must be > 0" and not (tmp_path / "bad").exists()
    # the relative arm with the hand's force law scaled by 0.1 (6 N/m, 3 N s/m): no lag of the
    # plain arm's dv x tau left, so matching the hand's speed change at once cuts far more
    r = _script("force_floor.py", "--tiny", "--force-cap", "30", "--arm-relative", "--stiffness", "6", "--damping", "3",
                "--out-dir", tmp_path / "rel")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    rel = json.loads((tmp_path / "rel" / "force_floor.json").read_text())
    assert rel["arm_relative"] is True and (rel["stiffness"], rel["damping"]) == (6.0, 3.0) and res["arm_relative"] is False
    for intent in ("pull_back", "push_forward"):
        (matched,) = [x["mean_force_n"] for x in rel["rows"]
                      if (x["follower"], x["intent"], x["share"], x["delay_s"]) == ("speed", intent, 1.0, 0.0)]
        assert matched < 0.5 * force(follower="speed", intent=intent, share=1.0, delay_s=0.0) * 0.1, matched
