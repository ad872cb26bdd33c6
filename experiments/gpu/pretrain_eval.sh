#!/usr/bin/env bash
# One device call: one pretrain run (VARIANT, SEED, extra flags in SET) for WALL seconds of wall time
# (train.max_wall_s, compile included), then the evaluate CLI on its policy under no perturbation and
# under the held-out people's gait force (100 episodes x 600 steps, DR off); results in $OUT.
# Example with several reference speeds: SET='--set env.episode.reference_rate=[0.6,1.2]' REFSPEED=1
# (YAWS="-0.4 -0.2 0 0.2 0.4" with REFSPEED=1 also sweeps turning references, for runs with
# env.episode.reference_yaw_rate). MIRROR_PROBE=1 adds experiments/mirror_probe.py on the policy.
set -u
source experiments/gpu/setup.sh
VARIANT=${VARIANT:-both}
SEED=${SEED:-0}
WALL=${WALL:-480}
RUN=/tmp/pretrain-$VARIANT-s$SEED  # paper_tables.py's run name: the result can go into its RUNS_DIR
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > $OUT/device.txt
python3 -c "import jax; print('jax', jax.__version__, jax.devices())" >> $OUT/device.txt
python3 -m mjx_guidedog.train --stage pretrain --preset gpu --perturb $VARIANT --seed $SEED --workdir $RUN \
  --set train.checkpoint_buffer=false --set train.max_wall_s=$WALL ${SET:-} > $OUT/train.log 2>&1
echo "train exit $?" >> $OUT/train.log
for f in config.json metrics.jsonl final_eval.json random_policy_eval.json policy.msgpack agent.msgpack; do
  cp $RUN/$f $OUT/ 2>/dev/null
done
python3 -m mjx_guidedog.evaluate $RUN --perturb none --out $OUT/eval_none > $OUT/eval_none.log 2>&1
python3 -m mjx_guidedog.evaluate $RUN --perturb gait --gait-split heldout --out $OUT/eval_gait_heldout > $OUT/eval_gait.log 2>&1
# REFSPEED=1: also the policy on its clip played at 0.5-1.2x (for runs with env.episode.reference_rate)
if [ -n "${REFSPEED:-}" ]; then
  python3 experiments/reference_speed.py --policy $RUN/policy.msgpack --out-dir $OUT/reference_speed ${YAWS:+--yaw-rates $YAWS} > $OUT/reference_speed.log 2>&1
fi
# MIRROR_PROBE=1: also the policy's gait symmetry and mirror blend (for runs with redq.mirror_weight)
if [ -n "${MIRROR_PROBE:-}" ]; then
  python3 experiments/mirror_probe.py --policy $RUN/policy.msgpack --out-dir $OUT/mirror_probe > $OUT/mirror_probe.log 2>&1
fi
tail -3 $OUT/train.log; cat $OUT/eval_gait_heldout/eval.md 2>/dev/null | head -20
