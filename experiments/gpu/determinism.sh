#!/usr/bin/env bash
# One device call: does a GPU pretrain run repeat itself? Short runs of the gpu preset with the
# same seed, one after another (RUNS, default "default_a default_b"; a name starting with det_ runs
# with XLA_FLAGS=--xla_gpu_deterministic_ops=true), then experiments/run_diff.py on them against
# the first. Answers whether two runs of one command (a run that walked and its rerun that did
# not) can differ on the GPU alone. No compilation cache: each run compiles afresh, as a user's
# run on a fresh machine does, so a different choice of autotuned kernels counts too.
# One at a time, not side by side: four runs sharing the GPU and the 16 cores on 2026-12-25 had
# not finished compiling their first iteration after 88 s (alone it takes ~45 s), and nothing came
# back. On a freshly started H100 (2026-12-25) one run took 74 s to its first iteration (the
# random-policy evaluation and the collection step compiled), 138 s to the first with updates,
# 144 s to the last of STEPS (env steps, default 655360: 40 iterations of 2048 envs x 8 steps, 33
# of them with updates), and had not finished its final evaluation (16 episodes x 200 steps) and
# save at 225 s, when LIMIT=240 stopped it (the second run had 5 s): nothing was compared. So
# "default_a default_b" needs the whole of one call (the default LIMIT, 570 s) and
# RUNS="default_a default_b det_a det_b" two calls.
# LIMIT (s, default 570): each run gets an equal share of what is left of it (a run that overruns
# its share is stopped; the last runs then get what the earlier ones left), and what the runs
# logged is compared.
# What comes back: $OUT/determinism.tgz (device.txt, each run's metrics, config and log, run_diff).
set -u
source experiments/gpu/setup.sh
STEPS=${STEPS:-655360}
LIMIT=${LIMIT:-570}
RUNS=${RUNS:-default_a default_b}
RES=/tmp/determinism && rm -rf $RES && mkdir -p $RES
device_info > $RES/device.txt
pack() { (cd $RES && tar czf $OUT/determinism.tgz.part * && mv $OUT/determinism.tgz.part $OUT/determinism.tgz); }
args=()
left=$(wc -w <<< "$RUNS")  # runs still to go: each gets an equal share of what is left of LIMIT
for r in $RUNS; do
  flags=""; [[ $r == det_* ]] && flags=--xla_gpu_deterministic_ops=true
  share=$(( LIMIT - SECONDS > 40 ? (LIMIT - SECONDS - 25) / left : 5 )); left=$(( left - 1 ))
  XLA_FLAGS=$flags timeout -k 10 $share python3 -m mjx_guidedog.train \
    --stage pretrain --preset gpu --perturb random --seed 0 --steps $STEPS --workdir /tmp/det-$r \
    --set train.checkpoint_buffer=false --set train.eval_episodes=16 --set train.eval_steps=200 > $RES/$r.log 2>&1
  echo "exit $? at ${SECONDS}s" >> $RES/$r.log
  mkdir -p $RES/$r && cp /tmp/det-$r/{config.json,metrics.jsonl,policy.msgpack} $RES/$r/ 2>/dev/null
  args+=(--run $RES/$r)
done
python3 experiments/run_diff.py "${args[@]}" --out-dir $RES/run_diff --title "GPU runs of one command ($RUNS)" > /dev/null
rm -f $RES/*/policy.msgpack  # compared (hashes in run_diff.json); not worth the transfer
pack
grep "^| \`" $RES/run_diff/run_diff.md; for r in $RUNS; do tail -n 1 $RES/$r.log; done
