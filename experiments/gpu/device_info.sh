# Sourced (by setup.sh, and by pretrain_finetune_chain.sh, which may skip setup.sh): defines
# device_info, nothing else.
# The device line every script writes into its results (device.txt): the card, and the versions
# a result depends on. mujoco-mjx's was not recorded before 2026-12-24, and a rerun could then
# not tell a package change from a code change (results/pretrain_gpu_h100_random_critic_dtype).
device_info() {
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"
  python3 -c "import jax, mujoco; from importlib.metadata import version as v; print('jax', jax.__version__, 'mujoco', mujoco.__version__, 'mujoco-mjx', v('mujoco-mjx'), jax.devices())" 2>&1 | grep -v warp
}
