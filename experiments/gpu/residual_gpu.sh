#!/usr/bin/env bash
# One device call: the residual stage's gpu preset on top of the committed walking H100 policy and
# the committed 96.4% H100 classifier, train.max_wall_s=WALL s (compile included), then the stage's
# own follow report (100 feedback + 100 push episodes per controller: leave ~3 min of LIMIT for
# it). Everything in one tarball under $OUT, re-packed every minute, so what exists comes back if
# the call runs out of time (experiments/follow_report.py redoes the report on a copied run
# directory). Give the device call timeout_s >= LIMIT + 90 (setup and the last pack). With
# `--set train.snapshot_every=N` in SETS the run's snapshots/ (1.6 MB each) come back in the
# tarball too, for experiments/follow_checkpoints.py on the CPU.
set -u
source experiments/gpu/setup.sh
BASE=${BASE:-experiments/results/pretrain_gpu_h100_random_rsi/policy.msgpack}
CLS=${CLS:-experiments/results/classifier_gpu_h100_2x_rollouts/classifier.msgpack}
RUN=/tmp/residual-gpu-s0
device_info > /tmp/device.txt
# the tarball is re-packed every 60 s while the stage runs, so a call the device tool ends early
# (a tool limit under LIMIT + setup, or too little device time left) still returns the newest files
pack() { (cd /tmp && tar czf $OUT/residual_gpu.tgz.part residual.log device.txt \
  $(cd /tmp && ls -d residual-gpu-s0/{config.json,metrics.jsonl,final_eval.json,random_policy_eval.json,follow_eval.json,residual.msgpack,classifier.msgpack,learning_curve.png,snapshots} 2>/dev/null) \
  && mv $OUT/residual_gpu.tgz.part $OUT/residual_gpu.tgz); }
(while sleep 60; do pack; done) & PACKER=$!
timeout ${LIMIT:-560} python3 -m mjx_guidedog.train --stage residual --preset gpu --init $BASE --classifier $CLS \
  --workdir $RUN --set train.max_wall_s=${WALL:-330} --set train.checkpoint_buffer=false ${SETS:-} > /tmp/residual.log 2>&1
echo "residual exit $? at ${SECONDS}s" >> /tmp/residual.log
kill $PACKER 2>/dev/null; wait $PACKER 2>/dev/null
pack
grep -v "\[#*-*\]" /tmp/residual.log | tail -5
