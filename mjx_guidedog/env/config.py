"""Environment configuration: control pipeline, reward, episodes, perturbations, randomisation.

All numbers with their units; defaults follow REFERENCE §2-§7 (FT / the paper) unless a comment
says the value is a modelling choice of ours. Frozen dataclasses: use `mjx_guidedog.config.override`
or `dataclasses.replace` to change them, never mutate.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

PerturbMode = Literal["none", "gait", "random", "both", "feedback", "feedback+random"]


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    # Physics step (s) and substeps per policy step. 0.0022 s x 15 = 0.033 s, i.e. FT's 30.3 Hz
    # control rate with 2.2x fewer physics steps than FT's 0.001 s x 33. The coarser 0.0033 x 10
    # shortens open-loop replay of the clip (the explicit PD at 300 Hz damps less); 0.0022 x 15
    # behaves like FT's 1 kHz step: experiments/sim_dt_stability.md.
    sim_dt: float = 0.0022
    n_substeps: int = 15
    filter_cutoff_hz: float = 3.0  # 2nd-order Butterworth low-pass on the joint targets
    max_target_delta: float = 0.2  # rad: targets are clipped to +-0.2 rad of the current angle
    latency: float = 0.002  # s observation delay (FT default); randomised when dr.enabled

    @property
    def ctrl_dt(self) -> float:
        return self.sim_dt * self.n_substeps

    def validate(self):
        if self.sim_dt <= 0 or self.n_substeps < 1:
            return "control.sim_dt must be > 0 and control.n_substeps >= 1"
        if self.filter_cutoff_hz <= 0 or self.filter_cutoff_hz >= 0.5 / self.ctrl_dt:
            return f"control.filter_cutoff_hz must be in (0, Nyquist={0.5 / self.ctrl_dt:.2f} Hz)"
        if self.latency < 0:
            return "control.latency must be >= 0"
        return None


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    # Imitation weights (PAPER eq. 1) and error scales (FT = MI), REFERENCE §4.
    w_pose: float = 0.5
    w_joint_vel: float = 0.05
    w_end_effector: float = 0.2
    w_root_pose: float = 0.15
    w_root_vel: float = 0.1
    # Fine-tune terms (PAPER eq. 2-4); 0 in pre-training.
    w_force: float = 0.0
    w_height: float = 0.0
    k_pose: float = 5.0
    k_joint_vel: float = 0.1
    k_end_effector: float = 40.0
    k_root_pose: float = 20.0
    k_root_vel: float = 2.0
    # The paper does not give lambda. Our choice: one lambda per term so that a typical
    # deviation gives exp(-1): 12-joint torque deviation of ~10 N m in norm (1/100 per (N m)^2),
    # torso height deviation of 5 cm (1/0.0025 per m^2).
    force_lambda: float = 0.01
    height_lambda: float = 400.0
    # Follow term (our addition for the residual stage): exp(-(|F_handle| / follow_scale_n)^2), the
    # person's force at the handle (gait + feedback). 0 in pre-training and in the paper's eq. 2.
    w_follow: float = 0.0
    follow_scale_n: float = 10.0
    # Follow-velocity term (residual stage, reactive feedback only): while the person acts,
    # exp(-(|v_trunk - v_hand| / follow_vel_scale_mps)^2) with v_hand the hand's intended world
    # velocity (m/s, x-y); 1 otherwise. Why: when the robot does not follow, the damper alone gives
    # 30 N s/m x 0.3-0.4 m/s = 9-12 N from the onset, so under a lower cap the force term is flat
    # whatever the robot does (a walking base feels the 3 N cap even with no intent:
    # experiments/results/feedback_tolerance/low_caps/). The velocity error is the part of the
    # force that does not saturate, and it is what following drives to zero.
    w_follow_vel: float = 0.0
    follow_vel_scale_mps: float = 0.3

    def validate(self):
        ks = (self.k_pose, self.k_joint_vel, self.k_end_effector, self.k_root_pose, self.k_root_vel,
              self.force_lambda, self.height_lambda)
        if min(ks) < 0:
            return "reward scales and lambdas must be >= 0"
        if self.follow_scale_n <= 0 or self.follow_vel_scale_mps <= 0:
            return "reward.follow_scale_n (N) and reward.follow_vel_scale_mps (m/s) must be > 0"
        return None

    @property
    def weights(self) -> dict[str, float]:
        """Each reward term's weight, keyed by its name in rewards.TERMS."""
        return {"pose": self.w_pose, "joint_vel": self.w_joint_vel, "end_effector": self.w_end_effector,
                "root_pose": self.w_root_pose, "root_vel": self.w_root_vel, "force": self.w_force,
                "height": self.w_height, "follow": self.w_follow, "follow_vel": self.w_follow_vel}

    @property
    def max_step_reward(self) -> float:
        """Largest possible reward per step (every term = 1): normalises returns."""
        return sum(self.weights.values())


FINETUNE_REWARD = RewardConfig(w_pose=0.45, w_joint_vel=0.04, w_end_effector=0.2, w_root_pose=0.15,
                               w_root_vel=0.1, w_force=0.05, w_height=0.01)


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    max_steps: int = 600  # control steps (19.8 s), FT evaluation length
    # Length curriculum (FT): the time limit grows from `curriculum_start` to `max_steps` with a
    # cubic schedule over `curriculum_env_steps` total env steps. Off for evaluation.
    curriculum: bool = False
    curriculum_start: int = 50
    curriculum_env_steps: int = 2_000_000
    warmup_s: float = 0.3  # s of PD on the default pose before the episode (settled once, see env)
    start_phase_max_s: float = 0.3  # reference start phase ~ U(0, this) s
    # Where in the clip's cycle (fraction, [0, 1)) the reference is re-anchored to the robot (x, y,
    # heading). 0: at each cycle wrap, as always. The pace clip's mirror image is the clip half a
    # cycle later, so re-anchoring at 0.5 is the mirror image of re-anchoring at 0: a diagnostic
    # for left-right asymmetries that come from the anchor (experiments/twist_symmetry.py).
    anchor_phase: float = 0.0
    # Re-anchorings per cycle, evenly spaced from anchor_phase. 1 (as always): once, and the closed
    # loop is not mirror symmetric: with paired episodes over the whole stride, the symmetric H200
    # base turns the wrong way 0.19 rad under a 3 N twist left and 0.08 rad under twist right
    # (4.5 s), and re-anchoring at phase 0.5 instead swaps the two (experiments/results/
    # twist_symmetry/phase_profile/). 2 re-anchors at phase p and p + 0.5, a set that is its own
    # mirror image, so the env treats left and right alike.
    anchors_per_cycle: int = 1
    # Reference state initialisation (MI/DeepMimic): with this probability an episode starts in the
    # reference pose and velocities at its start phase instead of the settled default pose. FT's
    # pre-training uses 0 (always the default pose); raising it speeds up imitation learning.
    reference_init_prob: float = 0.0
    # Playback rate of the reference clip, U(lo, hi) per episode (1 = the clip as recorded; 0.5 =
    # half the stepping frequency and forward speed). The observation's future frames, the
    # imitation reward's reference and its velocities all follow the rate. A policy pre-trained at
    # 1 only falls at 0.9 and 1.1 (experiments/results/reference_speed/); training over a range is
    # how a base policy could learn more than one walking speed. Evaluation uses the clip's own (1).
    reference_rate: tuple[float, float] = (1.0, 1.0)
    # How a speed factor k (the reference_rate draw, or a command's rate) is reached: the clip plays
    # at k^(1 - share) (its stepping frequency) with its stride scaled by k^share (each joint's swing
    # about the clip's mean pose and the root's horizontal progress and velocity; height and
    # orientation as recorded), so the reference's speed is k x the clip's for any share. 0 (the
    # default): playback rate alone, as before. 1: the clip's stepping frequency at every speed and
    # a shorter or longer stride. Why: bases trained over clip rates walk the faster clips and fall
    # on the slower ones, where each stance lasts longer; a dog slowing down shortens its stride as
    # well as slowing its step. Reports keep "rate" for k.
    reference_stride_share: float = 0.0
    # Turning reference: the clip's heading turns at U(lo, hi) rad/s per episode (> 0 = left), its
    # path bent into the matching arc. The reference is re-anchored to the robot at each cycle wrap
    # (0.63 s at rate 1), so the policy learns to turn at the commanded rate, not to hold an absolute
    # heading. A base that can turn and change speed on command (with reference_rate) is what a
    # residual that follows the person's twist and pull can steer. Evaluation uses 0.
    reference_yaw_rate: tuple[float, float] = (0.0, 0.0)
    # Range curriculum for a walking policy taken on to the ranges above (0 = off): over this many
    # env steps in all, each episode's drawn rate and yaw rate move from the clip's own (1, 0 rad/s)
    # to the full draw, linearly: rate = 1 + (u - 1) x progress, yaw = u x progress. Why: the
    # walking random-push H100 policy, trained at rate 1 on a straight clip, falls in most episodes
    # drawn over [0.6, 1.2] x [-0.4, 0.4] rad/s (CPU: training episodes of 15-22 steps, against
    # 51-84 at the start of this ramp, experiments/results/pretrain_cpu_curriculum/), so a
    # curriculum that starts at the full ranges starts from falls. Per-episode draws only
    # (reference_command's range is the full one).
    reference_range_env_steps: int = 0
    # Commanded reference: env.step also takes an action of 12 + 2 entries, the last two a command
    # u in [-1, 1]^2 that sets the clip's rate and yaw rate from this step on (u = 0: rate 1, not
    # turning; u = +-1: the ends of reference_rate / reference_yaw_rate), the reference continuing
    # from where it is. Episodes start at rate 1, not turning. For a controller on top of a base
    # pre-trained over those ranges (the residual stage then gives its policy the 2 extra entries).
    reference_command: bool = False
    # Heading carried across the cycle wrap (rad): at each wrap x, y re-anchor to the robot, and so
    # does the heading, except for up to this much of the reference-minus-robot heading error.
    # 0 re-anchors the heading fully, so a policy that turns a little each cycle is never told: the
    # walking random-push H100 policy drifts right at -0.105 rad/s with no force
    # (feedback_tolerance/by_intent/eval_none/). > 0 keeps up to that error across the wrap, so a
    # steady drift shows in the observation's future frames and costs root-pose reward. A bound
    # rather than all of it (pi): a policy trained with 0 has only seen one cycle's error, and the
    # H100 policy ends 44% of 10 s force-free episodes early with 0.05 rad kept and all of them
    # with 0.2 rad (experiments/results/hold_heading/). Position always re-anchors (an along-track
    # error would end the episode at max_root_pos_error within seconds).
    hold_heading_max_rad: float = 0.0
    # Along-track progress carried across each re-anchoring (m): the reference keeps up to this
    # much of how far it is ahead of (or behind) the robot along its heading, instead of starting
    # again from the robot. With 0 (as every result before 2026-12-25) the re-anchoring forgives any
    # speed error each anchor period (0.31 s with 2 per cycle), so the only pull toward the
    # reference's speed is the root-velocity term (0.1 x exp(-2 e)): a base trained over speed
    # factors 0.6-1.2 walks 0.67-0.86 m/s whatever its reference (experiments/results/
    # pretrain_gpu_h100_stride_share/). > 0 lets a lag grow to this bound, and it costs root-pose
    # reward for as long as it lasts. The observation does not show it (its future frames are
    # relative to the reference's own root), so what a policy can learn from it is to match the
    # reference's speed, not to make up a lead. Lateral error still re-anchors.
    hold_progress_max_m: float = 0.0
    max_root_pos_error: float = 1.0  # m
    max_root_rot_error: float = 1.5707963  # rad (pi/2)
    joint_limit_margin: float = 0.02  # rad beyond the limit ends the episode
    # Non-foot ground contact (feet-only collisions in the MJCF): a trunk-box corner below
    # `trunk_clearance` m or a knee/hip point below `link_clearance` m counts as touching the ground.
    trunk_clearance: float = 0.01
    link_clearance: float = 0.02
    max_joint_vel: float = 100.0  # rad/s; beyond it (or NaN/Inf) the state counts as exploded

    def validate(self):
        if self.max_steps < 1 or self.curriculum_start < 1:
            return "episode.max_steps and episode.curriculum_start must be >= 1"
        if self.start_phase_max_s < 0:
            return "episode.start_phase_max_s must be >= 0"
        if not 0.0 <= self.anchor_phase < 1.0:
            return "episode.anchor_phase must be in [0, 1) (a fraction of the clip's cycle)"
        if self.anchors_per_cycle < 1:
            return "episode.anchors_per_cycle must be >= 1"
        if not 0.0 <= self.reference_init_prob <= 1.0:
            return "episode.reference_init_prob must be in [0, 1]"
        if not 0.0 < self.reference_rate[0] <= self.reference_rate[1]:
            return "episode.reference_rate must be [low, high] with 0 < low <= high"
        if not 0.0 <= self.reference_stride_share <= 1.0:
            return "episode.reference_stride_share must be in [0, 1] (0: playback rate only, 1: stride only)"
        if not self.reference_yaw_rate[0] <= self.reference_yaw_rate[1]:
            return "episode.reference_yaw_rate must be [low, high] (rad/s) with low <= high"
        if self.reference_range_env_steps < 0:
            return "episode.reference_range_env_steps must be >= 0"
        if not 0.0 <= self.hold_heading_max_rad <= math.pi:
            return "episode.hold_heading_max_rad must be in [0, pi] rad (pi keeps the whole heading error)"
        if not 0.0 <= self.hold_progress_max_m <= 0.5 * self.max_root_pos_error:
            return ("episode.hold_progress_max_m must be in [0, max_root_pos_error / 2] m (a larger lag would end "
                    "the episode at the root position error)")
        if self.reference_command and not (self.reference_rate[0] <= 1.0 <= self.reference_rate[1]
                                           and self.reference_yaw_rate[0] <= 0.0 <= self.reference_yaw_rate[1]):
            return "episode.reference_command needs reference_rate around 1 and reference_yaw_rate around 0"
        return None


@dataclasses.dataclass(frozen=True)
class PerturbConfig:
    mode: PerturbMode = "none"
    # Intervals: a perturbation is on for U(on_s) seconds, then off for U(off_s), repeatedly.
    gait_on_s: tuple[float, float] = (2.0, 6.0)
    gait_off_s: tuple[float, float] = (1.0, 3.0)
    push_on_s: tuple[float, float] = (0.1, 1.5)
    push_off_s: tuple[float, float] = (0.5, 3.0)
    feedback_on_s: tuple[float, float] = (1.5, 3.5)
    feedback_off_s: tuple[float, float] = (1.0, 3.0)
    # Human gait force at the handle: F = gain x mass x a(t) (mjx_guidedog.gait.force); gain x
    # (this factor) scales it for robustness sweeps. "train" people in training, "heldout" in eval.
    gait_split: str = "train"
    gait_gain_scale: float = 1.0
    # Random push on a random robot body (trunk, hips, thighs, calves): magnitude ~ U(push_force_n)
    # N, uniform random direction, capped at push_force_n[1]. The band overlaps the gait force's
    # so that force size alone cannot tell a push from a person.
    push_force_n: tuple[float, float] = (5.0, 40.0)
    # Feedback force at the handle (fine-tuning): pull back (slow down), push forward, twist left,
    # twist right (a lateral force at the handle: the handle is 0.30 m behind the trunk, so it turns
    # the robot). Magnitude ~ U(feedback_force_n) N with a `feedback_ramp_s` s linear ramp.
    feedback_force_n: tuple[float, float] = (10.0, 30.0)
    feedback_ramp_s: float = 0.3
    # The intents an interval draws from, uniformly (ids as above: 0 pull back, 1 push forward,
    # 2 twist left, 3 twist right). A subset pairs episodes: the same seed with (2,) and then (3,)
    # gives the same episodes under either twist (experiments/twist_symmetry.py --phase-profile).
    feedback_intents: tuple[int, ...] = (0, 1, 2, 3)
    # "constant": the force above, whatever the robot does. "reactive" (the fine-tuning stages): the
    # person's hand is a point that, from the onset, moves with the robot's velocity at onset plus
    # the intent's change (slow down by feedback_slow_mps, speed up by feedback_fast_mps, step
    # sideways at feedback_turn_mps); the handle is coupled to it by a spring-damper
    # (feedback_stiffness N/m, feedback_damping N s/m, horizontal, |F| capped at feedback_force_n[1]).
    # A robot that follows the hand feels no force: what "following the human" means here.
    feedback_model: Literal["constant", "reactive"] = "constant"
    feedback_stiffness: float = 60.0
    feedback_damping: float = 30.0
    feedback_slow_mps: float = 0.4
    feedback_fast_mps: float = 0.3
    feedback_turn_mps: float = 0.3
    # The person's arm (reactive model): > 0 = the spring-damper acts on the handle's motion
    # low-passed with this time constant (s), and the hand sets off at the robot's walking velocity
    # and heading low-passed twice over it. A walking robot's handle sways within each stride (the
    # trunk's yaw and roll wobble, 0.30 m behind its origin); a compliant arm goes along with that
    # sway instead of resisting it at feedback_damping N s/m. With 0 (the unfiltered model) the
    # sway and the stride-phase velocity at onset give 19.0 N mean at the handle with no intent at
    # all against 19.3 N with one, on the walking H100 policy at a 30 N cap; with 0.5 s, 6.0 vs
    # 10.4 N (experiments/results/feedback_tolerance/{unfiltered/,}). 0 = off, exactly unfiltered.
    feedback_arm_tau_s: float = 0.0
    # With the arm: true = the filter acts on the hand's motion relative to the handle (both sides
    # filtered alike), so a robot that moves with the hand from the onset feels no force. false (the
    # model of every result before 2026-12-25) filters the handle alone: its lag grows with the
    # robot's speed, so a robot that matches the hand's speed change dv exactly is still pulled by
    # stiffness x dv x tau (9-12 N with the fine-tuning settings) for as long as the intent lasts.
    feedback_arm_relative: bool = False
    # Force-cap curriculum (reactive model): the cap grows linearly from feedback_cap_start_n to
    # feedback_force_n[1] N over feedback_cap_env_steps env steps in all (0 = off: the full cap from
    # the start). Why: a pre-trained walker falls within 4 s in 37% of episodes at a 5 N cap but
    # ~80% at 10 N and above (the 0.5 s arm; experiments/results/feedback_tolerance/), so a
    # fine-tuning stage that starts at 30 N mostly sees falls before it sees anything to follow.
    # Off in evaluation.
    feedback_cap_start_n: float = 5.0
    feedback_cap_env_steps: int = 0

    def validate(self):
        for name in ("gait_on_s", "gait_off_s", "push_on_s", "push_off_s", "feedback_on_s",
                     "feedback_off_s", "push_force_n", "feedback_force_n"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                return f"perturb.{name} must be [low, high] with 0 <= low <= high"
        if self.gait_split not in ("train", "heldout", "all"):
            return "perturb.gait_split must be train, heldout or all"
        if self.gait_gain_scale < 0:
            return "perturb.gait_gain_scale must be >= 0"
        if self.feedback_arm_tau_s < 0:
            return "perturb.feedback_arm_tau_s must be >= 0 (s; 0 = off)"
        fi = self.feedback_intents
        if not fi or len(set(fi)) != len(fi) or not all(i in (0, 1, 2, 3) for i in fi):
            return "perturb.feedback_intents must be distinct intent ids from 0-3 (at least one)"
        if self.feedback_cap_env_steps < 0 or (self.feedback_cap_env_steps > 0 and not
                                               0 <= self.feedback_cap_start_n <= self.feedback_force_n[1]):
            return "perturb.feedback_cap_env_steps must be >= 0, and with it 0 <= feedback_cap_start_n <= feedback_force_n[1]"
        return None


# The fine-tuning stages' perturbations: reactive feedback and random pushes, with the person's arm
# low-passing the handle's motion over 0.5 s, about one 0.63 s pace cycle (the handle's sway at the
# 1.6 Hz stride frequency reaches the hand at about 1/5).
FINETUNE_PERTURB = PerturbConfig(mode="feedback+random", feedback_model="reactive", feedback_arm_tau_s=0.5)


@dataclasses.dataclass(frozen=True)
class RandomizationConfig:
    """Domain randomisation (REFERENCE §7), uniform, drawn once per episode at reset."""

    enabled: bool = False
    trunk_mass: tuple[float, float] = (0.8, 1.2)  # ratio
    leg_mass: tuple[float, float] = (0.8, 1.2)  # ratio, one draw for all leg bodies
    trunk_inertia: tuple[float, float] = (0.5, 1.5)  # ratio
    leg_inertia: tuple[float, float] = (0.5, 1.5)  # ratio
    motor_strength: tuple[float, float] = (0.8, 1.2)  # ratio per motor
    latency: tuple[float, float] = (0.0, 0.04)  # s
    foot_friction: tuple[float, float] = (0.5, 1.25)  # sliding friction coefficient

    def validate(self):
        for name in ("trunk_mass", "leg_mass", "trunk_inertia", "leg_inertia", "motor_strength",
                     "latency", "foot_friction"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                return f"dr.{name} must be [low, high] with 0 <= low <= high"
        return None


@dataclasses.dataclass(frozen=True)
class ObsConfig:
    # Extra inputs appended after the 160-D pre-training layout (which never changes):
    classifier_input: bool = False  # 1 value: P(human / feedback force present), set by the agent
    command_input: bool = False  # 4 values: one-hot feedback intent (zeros when none)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    control: ControlConfig = ControlConfig()
    reward: RewardConfig = RewardConfig()
    episode: EpisodeConfig = EpisodeConfig()
    perturb: PerturbConfig = PerturbConfig()
    dr: RandomizationConfig = RandomizationConfig()
    obs: ObsConfig = ObsConfig()
    # Files: empty strings mean the project's own (assets/a1_mjcf/scene.xml, the generated clip).
    model_file: str = ""
    motion_file: str = ""
