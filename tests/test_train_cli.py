"""The train CLI end to end (subprocesses, tiny budget): outputs, resume after SIGKILL, refusals."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
from subprocess_env import ENV  # one compile cache: the resumed process reuses the first one's iteration

CMD = [sys.executable, "-m", "mjx_guidedog.train", "--stage", "pretrain", "--preset", "smoke"]


def _run(args, timeout=900):
    return subprocess.run(CMD + args, env=ENV, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    wd = tmp_path_factory.mktemp("smoke") / "run"
    r = _run(["--workdir", str(wd), "--perturb", "random"])
    assert r.returncode == 0, r.stderr[-3000:]
    return wd, r


def test_smoke_run_writes_everything(smoke_run):
    wd, r = smoke_run
    cfg = json.loads((wd / "config.json").read_text())
    assert cfg["env"]["perturb"]["mode"] == "random" and cfg["train"]["total_env_steps"] == 384
    rows = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
    assert rows and rows[-1]["env_steps"] == 384 and "eval_return" in rows[-1]
    assert any("critic_loss" in r for r in rows) and any("sample_reuse" in r for r in rows)
    steps = sorted(int(p.name) for p in (wd / "checkpoints").iterdir() if p.name.isdigit())
    assert steps and steps[-1] == 12  # 384 / (4 envs x 8 steps)
    assert (wd / "policy.msgpack").stat().st_size > 0 and (wd / "learning_curve.png").stat().st_size > 0
    assert any((wd / "tb").iterdir())
    final = json.loads((wd / "final_eval.json").read_text())
    assert final["episodes"] == 2
    assert "env steps/s" in r.stderr  # the progress bar


def test_policy_bundle_loads(smoke_run):
    from mjx_guidedog import checkpoint

    wd, _ = smoke_run
    actor, norm, meta = checkpoint.load_policy(wd / "policy.msgpack")
    assert meta["obs_dim"] == 160 and meta["actor_hidden"] == [32, 32]
    a2, n2, m2 = checkpoint.load_policy(wd)  # the run dir: its latest orbax checkpoint
    assert set(n2) == {"mean", "var", "count"}


def test_resume_after_sigkill(tmp_path, smoke_run):
    wd = tmp_path / "run"
    args = ["--workdir", str(wd), "--steps", "768", "--set", "train.checkpoint_every=2"]
    p = subprocess.Popen(CMD + args, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 600
    ck = wd / "checkpoints"
    while time.time() < deadline:
        done = [d for d in ck.iterdir() if d.name.isdigit()] if ck.is_dir() else []
        if len(done) >= 2 or p.poll() is not None:
            break
        time.sleep(0.5)
    assert p.poll() is None, "run ended before it could be killed"
    p.send_signal(signal.SIGKILL)
    p.wait()
    killed_at = max(int(d.name) for d in ck.iterdir() if d.name.isdigit())
    r = _run(args)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"resuming {wd} from iteration" in r.stdout
    resumed_from = int(r.stdout.split("from iteration ")[1].split()[0])
    assert resumed_from >= killed_at - 2  # at most one checkpoint interval lost
    rows = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
    steps = [row["step"] for row in rows if "reward" in row]
    assert steps == sorted(steps) and len(steps) == len(set(steps))  # no repeated/interleaved rows
    assert rows[-1]["env_steps"] == 768


def test_workdir_with_another_config_is_refused(smoke_run):
    wd, _ = smoke_run
    before = (wd / "config.json").read_text()
    r = _run(["--workdir", str(wd), "--perturb", "random", "--set", "redq.batch_size=64"])
    assert r.returncode == 2
    assert "different config" in r.stderr and "redq.batch_size" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert (wd / "config.json").read_text() == before  # nothing overwritten


@pytest.mark.parametrize("args,needle", [
    (["--set", "redq.nonsense=1"], "unknown config key"),
    (["--set", "redq.batch_size=abc"], "not an integer"),
    (["--set", "train.num_envs"], "key=value"),
    (["--preset", "huge"], "not a preset"),
    (["--steps", "-5"], "--steps"),
    (["--set", "redq.subset_size=20"], "subset_size"),
    (["--set", "redq.mirror_weight=-1"], "mirror_weight"),
    (["--devices", "-1"], "--devices"),
    (["--devices", "64"], "JAX sees"),
    (["--stage", "classifier", "--devices", "2"], "one device"),
])
def test_bad_flags_give_one_line_and_exit_2(tmp_path, args, needle):
    r = _run(["--workdir", str(tmp_path / "x"), "--print-config"] + args, timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_bad_motion_file_fails_before_the_run_dir_exists(tmp_path):
    bad = tmp_path / "bad_clip.txt"
    bad.write_text('{"LoopMode": "Wrap", "FrameDuration": 0.0167, "Frames": [[0, 0, 0.3]]}')
    wd = tmp_path / "run"
    r = _run(["--workdir", str(wd), "--set", f"env.motion_file={bad}"], timeout=180)
    assert r.returncode == 2 and "bad_clip.txt" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not wd.exists()


def test_restoring_a_checkpoint_of_another_state_structure_is_a_clear_error(tmp_path):
    """A run written by a version whose training state had other fields (e.g. before
    EnvExtras.ref_rate) is refused with the path and what to do, not orbax's tree dump."""
    import numpy as np

    from mjx_guidedog import checkpoint
    from mjx_guidedog.errors import GuidedogInputError

    mgr = checkpoint.manager(tmp_path)
    checkpoint.save(mgr, 3, {"a": np.zeros(3), "b": np.ones(2)}, {"step": 3})
    mgr.wait_until_finished()
    state, meta = checkpoint.restore(checkpoint.manager(tmp_path),
                                     target={"a": np.zeros(3), "b": np.zeros(2)})
    assert meta == {"step": 3} and np.array_equal(state["b"], np.ones(2))
    with pytest.raises(GuidedogInputError, match="different training state") as e:
        checkpoint.restore(checkpoint.manager(tmp_path),
                           target={"a": np.zeros(3), "b": np.zeros(2), "c": np.zeros(1)})
    assert str(tmp_path.resolve() / "checkpoints" / "3") in str(e.value)


def test_init_starts_pretraining_from_an_earlier_run(tmp_path, smoke_run):
    """--init: the new run's first state holds the earlier run's actor, critics and normaliser
    (a run dir) or its actor and normaliser with fresh critics (a policy bundle), and the CLI
    trains on from there; a policy of other layer sizes is refused before any run dir exists."""
    import dataclasses

    import jax
    import numpy as np

    from mjx_guidedog.stages import pretrain, pretrained
    from mjx_guidedog.stages.offpolicy import OffPolicyTrainer

    wd, _ = smoke_run
    base = pretrain.PRESETS["smoke"]
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
    assert pretrain.initial_state(base, None) is None  # no --init: the loop's fresh networks
    for src, has_critics in ((wd, True), (wd / "policy.msgpack", False)):
        cfg = dataclasses.replace(base, init=str(src), env=dataclasses.replace(base.env, perturb=dataclasses.replace(
            base.env.perturb, mode="both")))
        trainer = OffPolicyTrainer(cfg.env, cfg.redq, cfg.train)
        ts = pretrain.initial_state(cfg, trainer)(jax.random.PRNGKey(3))
        pre = pretrained.load(src)
        assert same(ts.agent.actor, pre.actor) and same(ts.norm, pre.norm)
        fresh = trainer.agent.init(jax.random.PRNGKey(cfg.seed + 1)).critic
        assert same(ts.agent.critic, pre.agent.critic if has_critics else fresh)
        assert has_critics == (pre.agent is not None)

    run = tmp_path / "from_init"
    # with the symmetry loss on (redq.mirror_weight): the trainer's mirror maps reach the update
    r = _run(["--workdir", str(run), "--perturb", "both", "--init", str(wd), "--set", "train.initial_random_steps=0",
              "--set", "redq.mirror_weight=0.1"])
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads((run / "config.json").read_text())["init"] == str(wd)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any(row.get("mirror_dist", 0) > 0 for row in rows)
    bad = _run(["--workdir", str(tmp_path / "bad"), "--init", str(wd), "--set", "redq.actor_hidden=[16,16]"], timeout=180)
    assert bad.returncode == 2 and "actor_hidden" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()


def test_run_dirs_from_before_a_new_config_key_still_resume(tmp_path):
    """A saved config.json that lacks keys added to the code later (here init and
    train.actor_warmup_env_steps) resumes as long as they are at their defaults; a changed value
    and a key the code no longer has are still refused, by name."""
    import dataclasses

    from mjx_guidedog import config as config_lib
    from mjx_guidedog.errors import GuidedogInputError
    from mjx_guidedog.stages import prepare_run_dir
    from mjx_guidedog.stages.pretrain import PRESETS

    cfg = PRESETS["smoke"]
    old = config_lib.to_dict(cfg)
    del old["init"], old["train"]["actor_warmup_env_steps"]
    run = tmp_path / "old_run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(old))
    assert prepare_run_dir(run, cfg, allow_config_change=False, write=False) is True
    later = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, actor_warmup_env_steps=100))
    with pytest.raises(GuidedogInputError, match="actor_warmup_env_steps"):
        prepare_run_dir(run, later, allow_config_change=False, write=False)
    (run / "config.json").write_text(json.dumps({**old, "retired_key": 1}))
    with pytest.raises(GuidedogInputError, match="retired_key"):
        prepare_run_dir(run, cfg, allow_config_change=False, write=False)
