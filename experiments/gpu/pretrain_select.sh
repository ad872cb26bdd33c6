#!/usr/bin/env bash
# One device call: two pretrain configs of the random-push variant start together on the GPU; after
# SELECT_S seconds the one with the higher mean reward per step over its last log rows is kept and
# the other stopped (SIGTERM, it saves); the kept run goes on alone until its wall budget
# (train.max_wall_s, compile included) and then evaluates 100 episodes and saves its policy.
set -u
source experiments/gpu/setup.sh
WALL=${WALL:-540}
SELECT_S=${SELECT_S:-200}
common="--stage pretrain --preset gpu --perturb random --set train.checkpoint_buffer=false --set train.max_wall_s=$WALL"
python3 -m mjx_guidedog.train $common --workdir /tmp/runA $A_SET > $OUT/runA.log 2>&1 &
PA=$!
python3 -m mjx_guidedog.train $common --workdir /tmp/runB $B_SET > $OUT/runB.log 2>&1 &
PB=$!
sleep $SELECT_S
score() { python3 -c "
import json,sys
rows=[json.loads(l) for l in open('$1/metrics.jsonl')][-5:]
print(sum(r.get('reward',0)*r.get('train_episode_length',0) for r in rows)/max(len(rows),1))" 2>/dev/null || echo -1; }
SA=$(score /tmp/runA); SB=$(score /tmp/runB)
echo "selection scores (reward x episode length, last 5 logs): A=$SA B=$SB" | tee $OUT/selection.txt
if python3 -c "import sys; sys.exit(0 if float('$SA') >= float('$SB') else 1)"; then KEEP=A; kill -TERM $PB; else KEEP=B; kill -TERM $PA; fi
echo "kept $KEEP" | tee -a $OUT/selection.txt
wait
for r in A B; do
  cp /tmp/run$r/metrics.jsonl $OUT/metrics_$r.jsonl 2>/dev/null
done
cp /tmp/run$KEEP/final_eval.json $OUT/ 2>/dev/null; cp /tmp/run$KEEP/policy.msgpack $OUT/ 2>/dev/null
cp /tmp/run$KEEP/random_policy_eval.json $OUT/ 2>/dev/null
tail -5 $OUT/run$KEEP.log
