"""Pre-training (PAPER III): imitate the pace clip with REDQ under a chosen perturbation variant.

    python -m mjx_guidedog.train --stage pretrain [--perturb none|gait|random|both] [--preset cpu|gpu|smoke]
                                 [--init RUN_OR_POLICY]

Presets (the default is sized to the machine: "gpu" when JAX sees an accelerator, else "cpu"):
  cpu    about 10 minutes on 2 CPU cores: 32 envs, smaller networks (256, 256), 10 critics, 200k env
         steps; enough to rise above a random policy, not to walk.
  gpu    one GPU: 2048 envs, FT's network sizes (512, 256), 10 critics, 64 critic updates of batch
         4096 per 16384 new transitions (sample reuse 16), half the episodes started in the reference
         state, 60M env steps (~13 min on an H100; the random-push variant walks after ~35M, 7.4 min).
  smoke  seconds, for CI: tiny networks and budget.
Domain randomisation (REFERENCE §7) is on in every preset except smoke, and the episode-length
curriculum (50 -> 600 steps, cubic) runs over the first half of the budget.

--init starts from an earlier run instead of from scratch: a curriculum, e.g. a walking policy
taken on to varied reference speeds or new forces. A run directory gives its actor, critics and
normaliser (agent.msgpack); a bare policy bundle gives the actor and normaliser, with fresh critics.
The normaliser keeps its statistics (it stays frozen if it was). With a walking actor you will
usually also want --set train.initial_random_steps=0 (no uniform-random warm-up transitions) and
--set env.episode.curriculum=false (full-length episodes from the start), and with fresh critics
--set train.actor_warmup_env_steps=N (the critics learn alone first) and perhaps
--set redq.anchor_weight=W (the actor pulled towards the one it started from). At CPU size 0.1
kept the walking actor walking in a reward fine-tune where 0.01 and 0 collapsed
(experiments/results/finetune_anchor/); in this stage, under feedback forces and widening
reference ranges, 0.1 only slowed the loss of the walk and 1 kept it but hardly let the actor move
(experiments/results/pretrain_cpu_curriculum/).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..agents.redq import REDQConfig
from ..env import EnvConfig, EpisodeConfig, PerturbConfig, RandomizationConfig
from . import backend_is_accelerator, pretrained
from .offpolicy import LoopConfig, OffPolicyTrainer, policy_meta, train


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    seed: int = 0
    init: str = ""  # an earlier run or policy bundle to start from ("" = from scratch); see above
    env: EnvConfig = EnvConfig()
    redq: REDQConfig = REDQConfig()
    train: LoopConfig = LoopConfig()

    def validate(self):
        G = self.redq.critic_updates_per_actor_update
        if self.train.critic_updates_per_iter % G:
            return (f"train.critic_updates_per_iter ({self.train.critic_updates_per_iter}) must be a multiple of "
                    f"redq.critic_updates_per_actor_update ({G})")
        if self.env.perturb.mode == "feedback":
            return "env.perturb.mode=feedback is for the fine-tuning stages"
        return None


def _env(curriculum_env_steps: int, dr: bool = True, reference_init_prob: float = 0.0) -> EnvConfig:
    return EnvConfig(episode=EpisodeConfig(curriculum=True, curriculum_env_steps=curriculum_env_steps,
                                           reference_init_prob=reference_init_prob),
                     dr=RandomizationConfig(enabled=dr))


PRESETS = {
    "cpu": PretrainConfig(
        env=_env(100_000),
        redq=REDQConfig(critic_hidden=(256, 256), actor_hidden=(256, 256), batch_size=256,
                        critic_updates_per_actor_update=4),
        train=LoopConfig(total_env_steps=200_000, num_envs=32, steps_per_iter=16, critic_updates_per_iter=16,
                         initial_random_steps=10_000, replay_capacity=200_000, log_every=5, eval_every=100,
                         eval_episodes=16, eval_steps=600, checkpoint_every=50),
    ),
    # The configuration of the H100 runs in experiments/results/pretrain_gpu_h100_{random,both}_rsi
    # (sample reuse 16). Half the episodes start in the reference state (RSI): with the same settings
    # and every episode from the default pose (FT's choice, experiments/results/pretrain_gpu_h100)
    # the random-push variant still fell in 98% of its evaluation episodes after 8 min; with RSI 0.5
    # it walks all 100 (7.4 min).
    "gpu": PretrainConfig(
        env=_env(10_000_000, reference_init_prob=0.5),
        redq=REDQConfig(batch_size=4096, critic_updates_per_actor_update=4),
        train=LoopConfig(total_env_steps=60_000_000, num_envs=2048, steps_per_iter=8, critic_updates_per_iter=64,
                         initial_random_steps=100_000, replay_capacity=2_000_000, log_every=10, eval_every=200,
                         eval_episodes=100, eval_steps=600, checkpoint_every=200),
    ),
    "smoke": PretrainConfig(
        env=_env(2_000, dr=False),
        redq=REDQConfig(num_critics=3, critic_hidden=(32, 32), actor_hidden=(32, 32), batch_size=32,
                        critic_updates_per_actor_update=2),
        train=LoopConfig(total_env_steps=384, num_envs=4, steps_per_iter=8, critic_updates_per_iter=2,
                         initial_random_steps=64, replay_capacity=512, log_every=2, eval_every=0,
                         eval_episodes=2, eval_steps=20, checkpoint_every=4),
    ),
}


def default_preset() -> str:
    return "gpu" if backend_is_accelerator() else "cpu"


def apply_cli(cfg: PretrainConfig, args) -> PretrainConfig:
    if args.perturb is not None:
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, perturb=PerturbConfig(mode=args.perturb)))
    if args.steps is not None:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, total_env_steps=args.steps))
    if args.seed is not None:
        cfg = dataclasses.replace(cfg, seed=args.seed)
    if getattr(args, "init", None) is not None:
        cfg = dataclasses.replace(cfg, init=str(args.init))
    return cfg


def check_inputs(cfg: PretrainConfig) -> None:
    if cfg.init:
        pretrained.check_actor_sizes(pretrained.load(cfg.init), cfg.redq.actor_hidden)


def initial_state(cfg: PretrainConfig, trainer: OffPolicyTrainer):
    """The train loop's init_state: None (fresh networks) or one that starts from cfg.init."""
    return pretrained.start_state(pretrained.load(cfg.init), trainer, cfg.seed) if cfg.init else None


def default_run_name(cfg: PretrainConfig) -> str:
    return f"pretrain-{cfg.env.perturb.mode}-s{cfg.seed}"


def run(cfg: PretrainConfig, run_dir: Path) -> int:
    trainer = OffPolicyTrainer(cfg.env, cfg.redq, cfg.train)
    meta = policy_meta("pretrain", cfg.env, cfg.redq, trainer.obs_dim, trainer.act_dim)
    return train(trainer, run_dir, cfg.seed, meta, init_state=initial_state(cfg, trainer),
                 desc=f"pretrain[{cfg.env.perturb.mode}]")
