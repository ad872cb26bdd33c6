#!/usr/bin/env bash
# One device call: the classifier stage's gpu preset (8192 envs collecting 960k windows, 40k LSTM
# updates: 553 s on an H200 with --set train.sweep_updates=0 in SETS, which a 10-minute call needs;
# --set train.window_lengths=[64] also drops ~40 s of baseline sweep; for an untried model size
# add --set train.max_wall_s=S, which stops the main model S s after the stage began and still
# leaves evaluation and export ~2 minutes),
# the robot driven by the committed pre-trained H100 policy (--init), then the results page.
# Everything in one tarball under $OUT; whatever exists is packed if the stage runs out of time.
set -u
source experiments/gpu/setup.sh
POLICY=${POLICY:-experiments/results/pretrain_gpu_h100_both_rsi/policy.msgpack}
RUN=/tmp/classifier-gpu-s0
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > /tmp/device.txt
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" >> /tmp/device.txt
timeout ${LIMIT:-540} python3 -m mjx_guidedog.train --stage classifier --preset gpu --init $POLICY --workdir $RUN ${SETS:-} \
  > /tmp/classifier.log 2>&1
echo "classifier exit $? at ${SECONDS}s" >> /tmp/classifier.log
cd /tmp && tar czf $OUT/classifier_gpu.tgz classifier.log device.txt \
  $(ls -d classifier-gpu-s0/{config.json,metrics.jsonl,results.json,sweep.json,classifier.msgpack,confusion.png,accuracy_vs_window.png} 2>/dev/null)
grep -v "\[#*-*\]" /tmp/classifier.log | tail -5; tail -c 400 /tmp/classifier.log
