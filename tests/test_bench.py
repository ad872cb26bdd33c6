"""The benchmark CLI (python -m mjx_guidedog.bench): the REDQ table's FLOP count and a tiny run."""

import subprocess
import sys

from mjx_guidedog.bench import _sig, critic_update_flops


def test_rates_keep_three_significant_figures():
    # a 2-core CPU does ~0.002 TFLOP/s at the tiny batches: two decimals printed 0.00, a rate of zero
    assert [_sig(x) for x in (0.00213, 3.14159, 123.456, 1234.5, 0.0)] == ["0.00213", "3.14", "123", "1,234", "0.00"]


def test_critic_update_flops_by_hand():
    # obs 3 + action 1 -> critic [4, 5, 1]: 2 * (4*5 + 5*1) = 50 FLOPs forward per sample;
    # actor [3, 5, 2]: 2 * (3*5 + 5*2) = 50; per sample: actor 50 + 2 target heads x 50 + 3 heads x 3 x 50
    assert critic_update_flops(3, 7, 3, 1, (5,), (5,), subset=2) == 7 * (50 + 100 + 450)


def _bench(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "mjx_guidedog.bench", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def test_bench_redq_tiny_run_writes_the_table(tmp_path):
    out = tmp_path / "b" / "bench_redq.md"
    r = _bench("redq", "--batches", "8,16", "--heads", "2", "--out", out)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [l for l in out.read_text().splitlines() if l.startswith("| 2 |")]
    assert [l.split("|")[2].strip() for l in rows] == ["8", "16"]
    for l in rows:
        cells = [c.strip() for c in l.strip("|").split("|")]
        assert len(cells) == 10 and cells[6].endswith("x")
        gflop = float(cells[7].replace(",", ""))
        assert abs(gflop - critic_update_flops(2, int(cells[1]), 160, 12, (512, 256), (512, 256)) / 1e9) < 0.01
        assert float(cells[8].replace(",", "")) > 0 and float(cells[9].replace(",", "")) > 0


def test_bench_rejects_bad_flags_without_writing(tmp_path):
    out = tmp_path / "bench.md"
    r = _bench("redq", "--heads", "1", "--out", out)
    assert r.returncode == 2 and "--heads" in r.stderr and not out.exists()
    r = _bench("redq", "--batches", "8,x", "--out", out)
    assert r.returncode == 2 and "--batches" in r.stderr and not out.exists()


def test_bench_redq_bfloat16_critics_run_and_are_named(tmp_path):
    out = tmp_path / "bench_bf16.md"
    r = _bench("redq", "--batches", "8", "--heads", "2", "--critic-dtype", "bfloat16", "--out", out)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "compute in bfloat16" in out.read_text()
    r = _bench("redq", "--critic-dtype", "float16", "--out", tmp_path / "x.md")
    assert r.returncode == 2 and "--critic-dtype" in r.stderr and not (tmp_path / "x.md").exists()
