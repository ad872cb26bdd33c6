"""Fine-tuning by reward (PAPER IV, eq. 2-4), the approach the paper reports fails.

    python -m mjx_guidedog.train --stage finetune --init runs/pretrain-random-s0 [--classifier C.msgpack]

Starts from the pre-trained actor, critics and normaliser (`--init`: a pretrain run directory;
a bare policy bundle gives fresh critics, which train.actor_warmup_env_steps can train alone first:
experiments/results/finetune_warmup/; redq.anchor_weight keeps the actor near the pre-trained one
while they are still poor: experiments/results/finetune_anchor/) and keeps training them with REDQ on
    r_fine = 0.45 r_pose + 0.04 r_vel + 0.2 r_ee + 0.15 r_root_pose + 0.1 r_root_vel
             + 0.05 r_f + 0.01 r_h
(r_f: joint torques vs those just before a feedback force began, r_h: torso height vs before;
lambdas in env/config.py RewardConfig), with the perturbation classifier's output as an extra
observation (the pre-trained networks are widened by one zero-weighted input, so they start
unchanged) and reactive feedback forces plus random pushes during training. FT's fine-tuning
settings (REFERENCE §8): lr 1e-4, batch 256, tau 1e-3. The run ends with the follow evaluation
(follow_eval.py) next to the pre-trained policy's.

Presets: cpu (minutes), gpu, smoke (CI).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax

from .. import distributed, follow_eval
from ..agents.redq import REDQConfig
from ..controllers import ClassifierHook, PolicyController
from ..env import FINETUNE_PERTURB, FINETUNE_REWARD, EnvConfig, EpisodeConfig, ObsConfig, RandomizationConfig
from ..errors import GuidedogInputError
from . import backend_is_accelerator, pretrained
from .offpolicy import LoopConfig, OffPolicyTrainer, policy_meta, train


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    seed: int = 0
    init: str = ""  # the pre-trained run (required)
    classifier: str = ""  # a classifier.msgpack; "" = the classifier input stays 0
    follow_episodes: int = 100  # episodes of each final evaluation
    env: EnvConfig = EnvConfig()
    redq: REDQConfig = REDQConfig()
    train: LoopConfig = LoopConfig()

    def validate(self):
        if not self.env.obs.classifier_input:
            return "finetune needs env.obs.classifier_input = true"
        if self.env.perturb.mode not in ("feedback", "feedback+random"):
            return "finetune trains under feedback forces: env.perturb.mode = feedback or feedback+random"
        G = self.redq.critic_updates_per_actor_update
        if self.train.critic_updates_per_iter % G:
            return "train.critic_updates_per_iter must be a multiple of redq.critic_updates_per_actor_update"
        return None


def finetune_env(dr: bool = True) -> EnvConfig:
    return EnvConfig(reward=FINETUNE_REWARD, episode=EpisodeConfig(max_steps=600),
                     perturb=FINETUNE_PERTURB,
                     dr=RandomizationConfig(enabled=dr), obs=ObsConfig(classifier_input=True))


_FT_REDQ = dict(critic_lr=1e-4, actor_lr=1e-4, tau=1e-3)
PRESETS = {
    "cpu": FinetuneConfig(env=finetune_env(), redq=REDQConfig(**_FT_REDQ, critic_hidden=(256, 256), actor_hidden=(256, 256),
                                                              batch_size=256, critic_updates_per_actor_update=2),
                          train=LoopConfig(total_env_steps=100_000, num_envs=32, steps_per_iter=16, critic_updates_per_iter=8,
                                           initial_random_steps=0, replay_capacity=100_000, log_every=5, eval_every=0,
                                           eval_episodes=16, checkpoint_every=50), follow_episodes=32),
    "gpu": FinetuneConfig(env=finetune_env(), redq=REDQConfig(**_FT_REDQ, batch_size=4096, critic_updates_per_actor_update=2),
                          train=LoopConfig(total_env_steps=20_000_000, num_envs=2048, steps_per_iter=8, critic_updates_per_iter=16,
                                           initial_random_steps=0, replay_capacity=2_000_000, log_every=10, eval_every=200,
                                           eval_episodes=100, checkpoint_every=200)),
    "smoke": FinetuneConfig(env=finetune_env(dr=False), redq=REDQConfig(**_FT_REDQ, num_critics=3, critic_hidden=(32, 32),
                                                                        actor_hidden=(32, 32), batch_size=32,
                                                                        critic_updates_per_actor_update=2),
                            train=LoopConfig(total_env_steps=256, num_envs=4, steps_per_iter=8, critic_updates_per_iter=2,
                                             initial_random_steps=0, replay_capacity=512, log_every=2, eval_every=0,
                                             eval_episodes=2, eval_steps=20, checkpoint_every=4), follow_episodes=0),
}


def default_preset() -> str:
    return "gpu" if backend_is_accelerator() else "cpu"


def apply_cli(cfg, args):
    if args.init is not None:  # the base's reference anchoring too (a --set, applied later, still wins)
        cfg = dataclasses.replace(cfg, init=str(args.init), env=pretrained.with_base_anchoring(cfg.env, args.init))
    if getattr(args, "classifier", None) is not None:
        cfg = dataclasses.replace(cfg, classifier=str(args.classifier))
    if args.perturb is not None:
        raise GuidedogInputError("--perturb", "the fine-tuning stages train under feedback forces; use "
                                 "--set env.perturb.mode=feedback|feedback+random")
    if args.steps is not None:
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, total_env_steps=args.steps))
    if args.seed is not None:
        cfg = dataclasses.replace(cfg, seed=args.seed)
    return cfg


def default_run_name(cfg) -> str:
    return f"finetune-s{cfg.seed}"


def check_inputs(cfg) -> None:
    pretrained.check_actor_sizes(pretrained.load(cfg.init), cfg.redq.actor_hidden)
    if cfg.classifier:
        ClassifierHook.from_file(cfg.classifier)


def run(cfg: FinetuneConfig, run_dir: Path) -> int:
    pre = pretrained.load(cfg.init)
    hook = ClassifierHook.from_file(cfg.classifier) if cfg.classifier else None
    trainer = OffPolicyTrainer(cfg.env, cfg.redq, cfg.train,
                               classifier=(hook.params, {"window": hook.window, "features": list(hook.features)}) if hook else None)
    meta = policy_meta("finetune", cfg.env, cfg.redq, trainer.obs_dim, trainer.act_dim)
    rc = train(trainer, run_dir, cfg.seed, meta, init_state=pretrained.start_state(pre, trainer, cfg.seed),
               desc="finetune")
    if rc == 0 and cfg.follow_episodes > 0 and distributed.is_primary():  # process 0 of several writes it
        write_follow_report(cfg, run_dir, pre, hook)
    return rc


def write_follow_report(cfg: FinetuneConfig, run_dir: Path, pre, hook) -> dict:
    """Follow + push evaluation of the fine-tuned policy beside the pre-trained one."""
    from .. import policy as policy_lib

    tuned = policy_lib.load(run_dir / "policy.msgpack")
    base = policy_lib.load(pre.source)
    res = {
        "pretrained": follow_eval.evaluate_controller(cfg.env, lambda env: PolicyController(env, base), cfg.follow_episodes,
                                                      seed=cfg.seed),
        "finetuned": follow_eval.evaluate_controller(cfg.env, lambda env: PolicyController(env, tuned, hook), cfg.follow_episodes,
                                                     seed=cfg.seed),
    }
    res["device"] = jax.devices()[0].device_kind
    (run_dir / "follow_eval.json").write_text(json.dumps(follow_eval.finite(res), indent=2))
    return res
