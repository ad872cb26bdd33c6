#!/usr/bin/env bash
# One device call: the classifier stage's gpu preset (8192 envs collecting 960k windows, then a
# 256-unit LSTM for 41k updates at batch 2048: about 12 minutes on an H200, more than one call) and
# the robot driven by the committed pre-trained H100 policy (--init); everything in one tarball
# under $OUT, whatever exists is packed if the stage runs out of time.
# To fit the 10-minute limit put --set train.sweep_updates=0 --set train.window_lengths=[64] and
# --set train.max_wall_s=390 in SETS: the main model stops 390 s after the stage began (the rest
# takes ~40 s), checkpointed. A second call while the machine is still warm, with
# SETS="--allow-config-change ... --set train.max_wall_s=335" and LIMIT=415, reads the datasets
# back from /tmp and resumes the model (experiments/results/classifier_gpu_h200_hidden256/README.md
# has both calls, 443 s + 386 s).
set -u
source experiments/gpu/setup.sh
POLICY=${POLICY:-experiments/results/pretrain_gpu_h100_both_rsi/policy.msgpack}
RUN=/tmp/classifier-gpu-s0
device_info > /tmp/device.txt
timeout ${LIMIT:-540} python3 -m mjx_guidedog.train --stage classifier --preset gpu --init $POLICY --workdir $RUN ${SETS:-} \
  > /tmp/classifier.log 2>&1
echo "classifier exit $? at ${SECONDS}s" >> /tmp/classifier.log
cd /tmp && tar czf $OUT/classifier_gpu.tgz classifier.log device.txt \
  $(ls -d classifier-gpu-s0/{config.json,metrics.jsonl,results.json,sweep.json,classifier.msgpack,confusion.png,accuracy_vs_window.png} 2>/dev/null)
grep -v "\[#*-*\]" /tmp/classifier.log | tail -5; tail -c 400 /tmp/classifier.log
