cd /work/main
python3 -m mjx_guidedog.train --stage pretrain --preset gpu --perturb random --seed 0 --workdir /tmp/chain/pretrain --set train.checkpoint_buffer=false --set train.max_wall_s=390 --set env.episode.reference_init_prob=0.5 --set redq.mirror_weight=0.1 --set env.episode.reference_yaw_rate=[-0.4,0.4] --set env.episode.reference_rate=[0.7,1.2] --set env.episode.reference_range_env_steps=12000000 --set env.episode.anchors_per_cycle=2 --set env.episode.hold_heading_max_rad=0.15 > /tmp/chain/pretrain.log 2>&1
echo "pretrain exit $? at $(date +%T)" >> /tmp/chain/status.txt
python3 -m mjx_guidedog.evaluate /tmp/chain/pretrain --perturb none --out /tmp/chain/eval_none > /tmp/chain/eval_none.log 2>&1
python3 -m mjx_guidedog.train --stage residual --preset gpu --init /tmp/chain/pretrain --classifier experiments/results/classifier_gpu_h100_2x_rollouts/classifier.msgpack --workdir /tmp/chain/residual --set train.checkpoint_buffer=false --set train.max_wall_s=330 --set env.episode.reference_command=true --set env.episode.reference_yaw_rate=[-0.4,0.4] --set env.episode.reference_rate=[0.7,1.2] --set env.perturb.feedback_force_n=[3,3] --set obs_window=16 --set residual_scale=0.1 --set env.reward.w_follow_vel=1 > /tmp/chain/residual.log 2>&1
echo "residual exit $? at $(date +%T)" >> /tmp/chain/status.txt
touch /tmp/chain/done
