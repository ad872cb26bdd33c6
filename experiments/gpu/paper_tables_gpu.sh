#!/usr/bin/env bash
# One device call: experiments/paper_tables.py with the gpu preset, the four variants training
# together on the one GPU (--jobs 4) for WALL s of wall time each, then Tables I/II; everything in
# one tarball under $OUT (the device tool returns a limited number of files).
set -u
source experiments/gpu/setup.sh
WALL=${WALL:-300}
SEEDS=${SEEDS:-0}
timeout ${LIMIT:-550} python3 experiments/paper_tables.py --preset gpu --seeds $SEEDS --jobs ${JOBS:-4} \
  --runs-dir /tmp/pt_runs --out-dir /tmp/pt_out --set train.max_wall_s=$WALL --set train.checkpoint_buffer=false ${SETS:-} \
  > /tmp/paper_tables.log 2>&1
echo "paper_tables exit $? at ${SECONDS}s" >> /tmp/paper_tables.log
# robustness curves of the same runs with what is left of the call (BUDGET s in all)
LEFT=$(( ${BUDGET:-585} - SECONDS - 15 ))
if [ $LEFT -gt 60 ]; then
  timeout $LEFT python3 experiments/robustness.py --runs-dir /tmp/pt_runs --seeds $SEEDS --out-dir /tmp/pt_out/robustness \
    --gain-scales 0 1 2 3 --push-scales 0 1 2 3 > /tmp/robustness.log 2>&1
  echo "robustness exit $? at ${SECONDS}s" >> /tmp/robustness.log
fi
touch /tmp/robustness.log  # tar below needs it even when there was no time for robustness
cd /tmp && tar czf $OUT/paper_tables_gpu.tgz pt_out paper_tables.log robustness.log pt_runs/logs \
  $(ls -d pt_runs/pretrain-*/{config.json,metrics.jsonl,final_eval.json,policy.msgpack} 2>/dev/null)
tail -5 /tmp/paper_tables.log; cat /tmp/pt_out/table2.md 2>/dev/null | grep "^|"
