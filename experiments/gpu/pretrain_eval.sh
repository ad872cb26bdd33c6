#!/usr/bin/env bash
# One device call: one pretrain run (VARIANT, SEED, extra flags in SET) for WALL seconds of wall time
# (train.max_wall_s, compile included), then the evaluate CLI on its policy under no perturbation and
# under the held-out people's gait force (100 episodes x 600 steps, DR off).
# Example with several reference speeds: SET='--set env.episode.reference_rate=[0.6,1.2]' REFSPEED=1
# (YAWS="-0.4 -0.2 0 0.2 0.4" with REFSPEED=1 also sweeps turning references, for runs with
# env.episode.reference_yaw_rate; REFSPEED_ARGS passes more flags to reference_speed.py, e.g.
# '--stride-share 1 --rates 0.6 0.8 1.0 1.2' for runs with env.episode.reference_stride_share). MIRROR_PROBE=1 adds experiments/mirror_probe.py on the policy.
# What comes back: $OUT/policy.msgpack and $OUT/results.tgz (everything else: device.txt, logs,
# config, metrics, evals, probes). EVAL_ONLY=1 skips the training and evaluates (and probes) the
# run this VARIANT / SEED left on the warm machine: for a WALL that leaves no time for them in
# its own call (WALL=520 LIMIT=595: the train CLI's ~40 s of start and final evaluation make
# that ~9.3 minutes in all, inside the walking target's 10).
# The device tool returns at most 8 files, so one tarball; it is
# packed even when a step runs out of time: every step after the training gets what is left of
# LIMIT (s, default 570, inside the tool's 600 s per call), the probes last.
set -u
source experiments/gpu/setup.sh
VARIANT=${VARIANT:-both}
SEED=${SEED:-0}
WALL=${WALL:-480}
LIMIT=${LIMIT:-570}
RUN=/tmp/pretrain-$VARIANT-s$SEED  # paper_tables.py's run name: the result can go into its RUNS_DIR
RES=/tmp/pretrain-eval-results && rm -rf $RES && mkdir -p $RES
# results.tgz is re-packed after every step, so a call the device tool cuts short (a session with
# less device time left than its limit) still returns what was done
pack() { (cd $RES && tar czf $OUT/results.tgz.part * && mv $OUT/results.tgz.part $OUT/results.tgz); }
left() { echo $(( LIMIT - SECONDS > 25 ? LIMIT - SECONDS - 20 : 5 )); }  # s for the next step: 15 s to be killed after a TERM, 5 s to pack
device_info > $RES/device.txt
if [ -z "${EVAL_ONLY:-}" ]; then
  # a training call starts a fresh run: a warm machine's earlier run in $RUN (another config, which
  # the train CLI refuses, or a finished one of the same, which it would only resume) moves aside
  # to $RUN.prev (on 2026-12-25 a refused call cost 177 s of device time re-evaluating the old one)
  [ -e $RUN ] && rm -rf $RUN.prev && mv $RUN $RUN.prev && echo "moved the earlier $RUN to $RUN.prev" >> $RES/train.log
  timeout -k 15 $(left) python3 -m mjx_guidedog.train --stage pretrain --preset gpu --perturb $VARIANT --seed $SEED --workdir $RUN \
    --set train.checkpoint_buffer=false --set train.max_wall_s=$WALL ${SET:-} >> $RES/train.log 2>&1
  echo "train exit $? at ${SECONDS}s" >> $RES/train.log
elif [ ! -f $RUN/policy.msgpack ]; then
  echo "EVAL_ONLY: $RUN has no policy.msgpack (a warm machine's finished run is needed)"; exit 2
fi
for f in config.json metrics.jsonl final_eval.json random_policy_eval.json learning_curve.png; do
  cp $RUN/$f $RES/ 2>/dev/null
done
cp $RUN/policy.msgpack $OUT/ 2>/dev/null
pack
timeout -k 15 $(left) python3 -m mjx_guidedog.evaluate $RUN --perturb none --out $RES/eval_none > $RES/eval_none.log 2>&1
pack
timeout -k 15 $(left) python3 -m mjx_guidedog.evaluate $RUN --perturb gait --gait-split heldout --out $RES/eval_gait_heldout > $RES/eval_gait.log 2>&1
pack
# MIRROR_PROBE=1: also the policy's gait symmetry and mirror blend (for runs with redq.mirror_weight)
if [ -n "${MIRROR_PROBE:-}" ]; then
  timeout -k 15 $(left) python3 experiments/mirror_probe.py --policy $RUN/policy.msgpack --out-dir $RES/mirror_probe > $RES/mirror_probe.log 2>&1
fi
# REFSPEED=1: also the policy on its clip played at 0.5-1.2x (for runs with env.episode.reference_rate)
if [ -n "${REFSPEED:-}" ]; then
  timeout -k 15 $(left) python3 experiments/reference_speed.py --policy $RUN/policy.msgpack --out-dir $RES/reference_speed ${YAWS:+--yaw-rates $YAWS} ${REFSPEED_ARGS:-} > $RES/reference_speed.log 2>&1
fi
echo "done at ${SECONDS}s" >> $RES/train.log
pack
tail -3 $RES/train.log; cat $RES/eval_none/eval.md $RES/eval_gait_heldout/eval.md 2>/dev/null | grep "^| /"
