#!/usr/bin/env bash
# The reward fine-tune WITH the pre-training run's own critics (experiments/results/finetune_warmup/
# says why): pretrain, then `--stage finetune --init <that run dir>` on the same machine, so
# agent.msgpack (critics, too large to come back from the device) never has to leave it. The same
# chain can train the residual stage on that fresh base (STAGES="residual finetune").
# The chain runs in the background (setsid) and outlives the call, so it can span two device calls:
#   MODE=start   bash experiments/gpu/pretrain_finetune_chain.sh   # starts it, waits WAIT s, packs
#   MODE=collect bash experiments/gpu/pretrain_finetune_chain.sh   # next call, while the machine is
#                                                                  # still warm: waits, packs
# Knobs: VARIANT (random), SEED (0), WALL (pretrain wall s, 440), PRE_SET (extra pretrain flags,
# e.g. --init a policy for a curriculum), STAGES (what follows the pretrain, in order: finetune
# and/or residual; default finetune), FT_WALL / RES_WALL (their wall s, 240 each), FT_SET / RES_SET
# (their extra flags), CLS (the classifier both read), PRESET (gpu; smoke for a dry run),
# WAIT (s to wait for the chain, 540), SKIP_SETUP=1 (dev machine: the package is installed).
# Everything lands in $OUT/chain.tgz; without agent.msgpack files, which stay on the machine. The
# stages' configs name their base $CHAIN/pretrain, a path on that machine: evaluate them here with
# `--base <the unpacked pretrain/>` (experiments/follow_compare.py, experiments/follow_report.py).
set -u
[ -n "${SKIP_SETUP:-}" ] || source experiments/gpu/setup.sh
source experiments/gpu/device_info.sh
MODE=${MODE:-start}
VARIANT=${VARIANT:-random}
SEED=${SEED:-0}
PRESET=${PRESET:-gpu}
CLS=${CLS:-experiments/results/classifier_gpu_h200_hidden256/classifier.msgpack}
CHAIN=${CHAIN:-/tmp/chain}
if [ "$MODE" = start ]; then
  for stage in ${STAGES:-finetune}; do  # checked before anything is removed or started
    case $stage in finetune|residual) ;; *) echo "STAGES: '$stage' is not finetune or residual" >&2; exit 2 ;; esac
  done
  rm -rf $CHAIN && mkdir -p $CHAIN
  device_info > $CHAIN/device.txt
  {
    echo "cd $PWD"
    echo "python3 -m mjx_guidedog.train --stage pretrain --preset $PRESET --perturb $VARIANT --seed $SEED --workdir $CHAIN/pretrain" \
         "--set train.checkpoint_buffer=false --set train.max_wall_s=${WALL:-440} ${PRE_SET:-} > $CHAIN/pretrain.log 2>&1"
    echo "echo \"pretrain exit \$? at \$(date +%T)\" >> $CHAIN/status.txt"
    echo "python3 -m mjx_guidedog.evaluate $CHAIN/pretrain --perturb none --out $CHAIN/eval_none > $CHAIN/eval_none.log 2>&1"
    for stage in ${STAGES:-finetune}; do
      if [ $stage = finetune ]; then wall=${FT_WALL:-240}; extra=${FT_SET:-}; else wall=${RES_WALL:-240}; extra=${RES_SET:-}; fi
      echo "python3 -m mjx_guidedog.train --stage $stage --preset $PRESET --init $CHAIN/pretrain --classifier $CLS" \
           "--workdir $CHAIN/$stage --set train.checkpoint_buffer=false --set train.max_wall_s=$wall $extra > $CHAIN/$stage.log 2>&1"
      echo "echo \"$stage exit \$? at \$(date +%T)\" >> $CHAIN/status.txt"
    done
    echo "touch $CHAIN/done"
  } > $CHAIN/chain.sh
  echo "chain started at $(date +%T)" > $CHAIN/status.txt
  setsid nohup bash $CHAIN/chain.sh > $CHAIN/chain.out 2>&1 < /dev/null &
fi
end=$((SECONDS + ${WAIT:-540}))
while [ ! -e $CHAIN/done ] && [ $SECONDS -lt $end ]; do sleep 5; done
cd $CHAIN && tar czf $OUT/chain.tgz --exclude='agent.msgpack' --exclude='checkpoints' --exclude='tb' \
  $(ls -d device.txt status.txt chain.sh *.log eval_none pretrain finetune residual 2>/dev/null)
cat status.txt; [ -e done ] && echo "chain done" || echo "chain still running: MODE=collect in the next call"
