#!/usr/bin/env bash
# The follow-the-human curriculum as one chain (README, "Not there yet"): pretrain_finetune_chain.sh
# with its flags filled in, so a device call is this line plus the time knobs, not 1.5 kB of --set.
#   1. pretrain FROM the walking random-push policy (INIT) under reactive feedback forces + random
#      pushes, the force cap growing from 5 N to 20 N over CAP_STEPS env steps, the reference clip
#      played at 0.6-1.2x with a -0.4..0.4 rad/s yaw rate (so the base learns the speeds and turns
#      the residual will command), those ranges too growing from (1x, 0 rad/s) over CAP_STEPS (the
#      walking policy falls at once at most of them); critics learn alone for the first 3 M env
#      steps (fresh critics, walking actor: an actor update from untrained critics undoes the walk),
#      then the actor is anchored to the walk with weight ANCHOR (0.1; CPU evidence for both in
#      experiments/results/pretrain_cpu_curriculum/);
#   2. then STAGES on that base: the residual commanding the reference (obs window 16) and / or the
#      reward fine-tune with the pre-training run's own critics.
#   MODE=start WAIT=545 WALL=360 RES_WALL=160 FT_WALL=130 bash experiments/gpu/commanded_chain.sh
#   MODE=collect bash experiments/gpu/commanded_chain.sh     # the next call, while the machine is warm
# First run: one H100, 2026-12-24 (experiments/results/commanded_chain_h100/): the base learned
# neither the ranges nor more force in 360 s, and the residual on it does not follow.
# BENCH=1 first runs `bench redq --critic-dtype bfloat16` into $OUT (before the chain: the two must
# not share the GPU). CPU dry run: PRESET=smoke SKIP_SETUP=1 OUT=/tmp/out EXTRA='--set
# redq.actor_hidden=[512,256]' (EXTRA: more flags for the pretrain and the fine-tune, which keep
# INIT's actor, larger than the smoke preset's; the residual has its own).
set -u
[ -n "${SKIP_SETUP:-}" ] || source experiments/gpu/setup.sh
if [ "${MODE:-start}" = start ] && [ -n "${BENCH:-}" ]; then
  timeout 90 python3 -m mjx_guidedog.bench redq --critic-dtype bfloat16 --out $OUT/bench_redq_bfloat16.md
fi
INIT=${INIT:-experiments/results/pretrain_gpu_h100_random_rsi/policy.msgpack}
CAP_STEPS=${CAP_STEPS:-15000000}
RANGES='--set env.episode.reference_rate=[0.6,1.2] --set env.episode.reference_yaw_rate=[-0.4,0.4]'
FORCE='--set env.perturb.feedback_force_n=[5,20]'  # every stage: the person pulls with 5-20 N
export PRE_SET="--init $INIT --set train.initial_random_steps=0 --set env.episode.curriculum=false \
--set train.actor_warmup_env_steps=3000000 --set env.perturb.mode=feedback+random \
--set env.perturb.feedback_model=reactive --set env.perturb.feedback_arm_tau_s=0.5 \
$FORCE --set env.perturb.feedback_cap_env_steps=$CAP_STEPS $RANGES \
--set env.episode.reference_range_env_steps=$CAP_STEPS --set redq.anchor_weight=${ANCHOR:-0.1} ${EXTRA:-}"
export RES_SET="--set env.episode.reference_command=true $RANGES $FORCE --set obs_window=16 \
--set follow_episodes=0"
export FT_SET="$FORCE --set follow_episodes=0 ${EXTRA:-}"
export STAGES=${STAGES:-residual finetune} SKIP_SETUP=1
[ -z "${WAIT:-}" ] || export WAIT=$((WAIT - SECONDS))  # WAIT counts from this script's start (the bench)
exec bash experiments/gpu/pretrain_finetune_chain.sh
