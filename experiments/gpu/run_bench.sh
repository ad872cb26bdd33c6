#!/usr/bin/env bash
# One device call: install the carried wheels, run both benchmarks and a short pretrain probe.
# Usage (device tool): bash experiments/gpu/run_bench.sh   (writes under $OUT)
set -u
source experiments/gpu/setup.sh
device_info | tee $OUT/device.txt
timeout ${BENCH_ENV_S:-260} python3 -m mjx_guidedog.bench env --sizes ${ENV_SIZES:-2048,8192,16384} --steps 10 --out $OUT/bench_env.md 2>&1 | grep -v warp
timeout ${BENCH_REDQ_S:-100} python3 -m mjx_guidedog.bench redq --out $OUT/bench_redq.md 2>&1 | grep -v warp
if [ -n "${PROBE_S:-}" ]; then
  timeout $PROBE_S python3 -m mjx_guidedog.train --stage pretrain --preset gpu --perturb random \
     --workdir /tmp/probe --set train.checkpoint_buffer=false --set train.checkpoint_every=100000 2>&1 | grep -v warp | tail -30
  cp /tmp/probe/metrics.jsonl $OUT/probe_metrics.jsonl 2>/dev/null
fi
ls -la $OUT
