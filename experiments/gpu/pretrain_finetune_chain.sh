#!/usr/bin/env bash
# The reward fine-tune WITH the pre-training run's own critics (experiments/results/finetune_warmup/
# says why): pretrain, then `--stage finetune --init <that run dir>` on the same machine, so
# agent.msgpack (critics, too large to come back from the device) never has to leave it.
# The chain runs in the background (setsid) and outlives the call, so it can span two device calls:
#   MODE=start   bash experiments/gpu/pretrain_finetune_chain.sh   # starts it, waits WAIT s, packs
#   MODE=collect bash experiments/gpu/pretrain_finetune_chain.sh   # next call, while the machine is
#                                                                  # still warm: waits, packs
# Knobs: VARIANT (random), SEED (0), WALL (pretrain wall s, 440), FT_WALL (fine-tune wall s, 240),
# CLS (the classifier input), FT_SET (extra fine-tune flags), PRESET (gpu; smoke for a dry run),
# WAIT (s to wait for the chain, 540), SKIP_SETUP=1 (dev machine: the package is installed).
# Everything lands in $OUT/chain.tgz; without agent.msgpack files, which stay on the machine.
set -u
[ -n "${SKIP_SETUP:-}" ] || source experiments/gpu/setup.sh
MODE=${MODE:-start}
VARIANT=${VARIANT:-random}
SEED=${SEED:-0}
PRESET=${PRESET:-gpu}
CLS=${CLS:-experiments/results/classifier_gpu_h200_hidden256/classifier.msgpack}
CHAIN=${CHAIN:-/tmp/chain}
if [ "$MODE" = start ]; then
  rm -rf $CHAIN && mkdir -p $CHAIN
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $CHAIN/device.txt 2>/dev/null || echo "no nvidia-smi" > $CHAIN/device.txt
  python3 -c "import jax; print('jax', jax.__version__, jax.devices())" >> $CHAIN/device.txt
  cat > $CHAIN/chain.sh <<EOF
cd $PWD
python3 -m mjx_guidedog.train --stage pretrain --preset $PRESET --perturb $VARIANT --seed $SEED --workdir $CHAIN/pretrain \
  --set train.checkpoint_buffer=false --set train.max_wall_s=${WALL:-440} > $CHAIN/pretrain.log 2>&1
echo "pretrain exit \$? at \$(date +%T)" >> $CHAIN/status.txt
python3 -m mjx_guidedog.evaluate $CHAIN/pretrain --perturb none --out $CHAIN/eval_none > $CHAIN/eval_none.log 2>&1
python3 -m mjx_guidedog.train --stage finetune --preset $PRESET --init $CHAIN/pretrain --classifier $CLS \
  --workdir $CHAIN/finetune --set train.checkpoint_buffer=false --set train.max_wall_s=${FT_WALL:-240} ${FT_SET:-} \
  > $CHAIN/finetune.log 2>&1
echo "finetune exit \$? at \$(date +%T)" >> $CHAIN/status.txt
touch $CHAIN/done
EOF
  echo "chain started at $(date +%T)" > $CHAIN/status.txt
  setsid nohup bash $CHAIN/chain.sh > $CHAIN/chain.out 2>&1 < /dev/null &
fi
end=$((SECONDS + ${WAIT:-540}))
while [ ! -e $CHAIN/done ] && [ $SECONDS -lt $end ]; do sleep 5; done
cd $CHAIN && tar czf $OUT/chain.tgz --exclude='agent.msgpack' --exclude='checkpoints' --exclude='tb' \
  $(ls -d device.txt status.txt *.log eval_none pretrain finetune 2>/dev/null)
cat status.txt; [ -e done ] && echo "chain done" || echo "chain still running: MODE=collect in the next call"
