"""The MJX guide-dog environment (see guidedog.py)."""

from .config import EnvConfig, ControlConfig, RewardConfig, EpisodeConfig, PerturbConfig, RandomizationConfig, ObsConfig, FINETUNE_PERTURB, FINETUNE_REWARD
from .guidedog import GuideDogEnv, BatchedEnv, EnvExtras, make_env, BASE_OBS_DIM

__all__ = ["EnvConfig", "ControlConfig", "RewardConfig", "EpisodeConfig", "PerturbConfig", "FINETUNE_PERTURB",
           "RandomizationConfig", "ObsConfig", "FINETUNE_REWARD", "GuideDogEnv", "BatchedEnv",
           "EnvExtras", "make_env", "BASE_OBS_DIM"]
