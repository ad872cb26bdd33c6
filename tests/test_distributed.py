"""Several processes with jax.distributed, on CPU: 2 processes x 2 forced devices on localhost
(gloo collectives) against one process with 4 devices, and the train CLI as a 2-process job."""

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from subprocess_env import ENV

CHECK = Path(__file__).with_name("distributed_check.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _result(stdout: str) -> dict:
    line = [l for l in stdout.splitlines() if l.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("dist")
    port = _free_port()
    workdir = d / "run"
    procs = [subprocess.Popen([sys.executable, str(CHECK), "worker", str(i), str(port), str(d / "multi.npz"), str(workdir)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV) for i in (0, 1)]
    single = subprocess.run([sys.executable, str(CHECK), "single", str(d / "single.npz")], capture_output=True,
                            text=True, env=ENV, timeout=1800)
    outs = []
    for p in procs:
        try:
            so, se = p.communicate(timeout=1800)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        assert p.returncode == 0, se[-3000:]
        outs.append(_result(so))
    assert single.returncode == 0, single.stderr[-3000:]
    return {"workers": outs, "single": _result(single.stdout), "dir": d, "workdir": workdir}


def test_two_processes_form_one_four_device_mesh(runs):
    for w in runs["workers"]:
        assert w["processes"] == 2 and w["local_devices"] == 2 and w["mesh_devices"] == 4
        assert "NamedSharding" in w["env_sharding"]
    assert runs["single"]["processes"] == 1 and runs["single"]["mesh_devices"] == 4


def test_multi_process_iterations_equal_one_process_on_the_same_mesh(runs):
    a, b = np.load(runs["dir"] / "single.npz"), np.load(runs["dir"] / "multi.npz")
    assert len(a.files) == len(b.files) > 10
    # float tolerance relative to each array's scale: the cross-process reductions and the per-process
    # CPU thread pools sum in other orders (parameters agree to ~1e-6; MJX's constraint forces, up to
    # ~1e3, to ~1e-3); a wrong shard placement would differ by the values' own size
    bad = {k: float(np.max(np.abs(a[k].astype(np.float64) - b[k].astype(np.float64))))
           for k in a.files if a[k].size}
    bad = {k: d for k, d in bad.items() if d > 1e-5 + 1e-4 * float(np.max(np.abs(a[k].astype(np.float64))))}
    assert not bad, bad
    s, w0, w1 = runs["single"], *runs["workers"]
    assert s["env_steps"] == w0["env_steps"] == w1["env_steps"] == 32 and s["updates"] == w0["updates"] > 0
    assert abs(s["reward"] - w0["reward"]) < 1e-6 and w0["reward"] == w1["reward"]  # metrics agree on every host


def test_cli_as_a_two_process_job_writes_the_run_directory_once(runs):
    wd = runs["workdir"]
    assert [w["cli_rc"] for w in runs["workers"]] == [0, 0]
    for f in ("config.json", "metrics.jsonl", "policy.msgpack", "agent.msgpack", "final_eval.json",
              "random_policy_eval.json", "learning_curve.png"):
        assert (wd / f).is_file(), f
    rows = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in rows if "eval_return" not in r]
    assert steps and len(steps) == len(set(steps))  # one writer: each logged iteration once
    assert sum("eval_return" in r for r in rows) == 1  # and one final evaluation row (smoke: no periodic ones)
    assert sorted(p.name for p in (wd / "checkpoints").iterdir() if p.name.isdigit())


@pytest.mark.parametrize("flags,msg", [
    (["--coordinator", "nohost"], "--coordinator: expected HOST:PORT"),
    (["--num-processes", "2"], "need --coordinator"),
    (["--coordinator", "localhost:1234", "--num-processes", "2", "--process-id", "2"], "--process-id: must be in [0, 1]"),
    (["--coordinator", "localhost:1234", "--num-processes", "2"], "needs --num-processes N and --process-id I"),
])
def test_bad_cluster_flags_fail_in_one_line(tmp_path, flags, msg):
    r = subprocess.run([sys.executable, "-m", "mjx_guidedog.train", "--workdir", str(tmp_path / "w"), *flags],
                       capture_output=True, text=True, env=ENV, timeout=300)
    assert r.returncode == 2 and msg in r.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "w").exists()
