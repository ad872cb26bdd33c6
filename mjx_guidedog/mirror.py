"""Left-right mirror image of the pre-training observation and action, and the mirror blend.

Why: the walking base drifts right (-0.11 rad/s with no force) and no correction of the residual's
size turns it left (experiments/results/correction_probe). The A1 and the pace clip are left-right
symmetric (the A1's trunk COM sits 2 mm left of its centre), so a symmetric gait would turn as
easily either way, and the mirror image of a symmetric base, a_m(s) = M_a pi(M_o s), would be a
second walking policy; blending the two, pi + beta (a_m - pi) (`blend`), would steer. Measured
(experiments/mirror_probe.py, results/mirror_probe): the walking base's gait is far from
symmetric and its mirror image falls, so this module's use is the symmetry loss below and the
measurement itself.

Mirror about the trunk's sagittal (x-z) plane:
  joints / actions (12, legs FR FL RR RL x [abduction, hip, knee]): FR <-> FL and RR <-> RL swapped,
      abduction negated (all four abduction axes point forward and the default abduction is 0;
      ACTION_BOX is symmetric about it), hip and knee unchanged
  IMU (roll, pitch, roll rate, pitch rate): roll and roll rate negated
  reference frames: relative position (x, y, z) -> (x, -y, z) (heading frame); heading-free
      quaternion (w, x, y, z) -> (w, -x, y, -z) (S R S with S = diag(1, -1, 1): rolls and yaws
      reverse, pitches stay)
The layout is GuideDogEnv._obs': HISTORY x 12 joint angles, HISTORY x 4 IMU, HISTORY x 12 previous
actions, then len(FUTURE_STEPS) frames of FRAME_DIM (BASE_OBS_DIM = 160); then the optional extras
(obs_layout): the classifier's P(human) stays (a force's mirror image is still a force) and the
command one-hot swaps twist left and twist right.

Training with it: REDQConfig.mirror_weight adds the symmetry loss of Yu, Turk & Liu (2018,
"Learning symmetric and low-energy locomotion"), mirror_weight x mean_B || pi(s) - M_a pi(M_o s) ||^2,
to the actor loss of the pre-training / fine-tuning stages (stages/offpolicy.py): a policy with a
symmetric gait has equal authority to turn either way.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .env.guidedog import BASE_OBS_DIM, FRAME_DIM, FUTURE_STEPS, HISTORY
from .env.perturbations import NUM_INTENTS, TWIST_LEFT, TWIST_RIGHT

LEG_SWAP = np.array([3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8])
JOINT_SIGN = np.tile(np.array([-1.0, 1.0, 1.0]), 4)
IMU_SIGN = np.array([-1.0, 1.0, -1.0, 1.0])  # roll, pitch, roll rate, pitch rate
FRAME_POS_SIGN = np.array([1.0, -1.0, 1.0])
QUAT_SIGN = np.array([1.0, -1.0, 1.0, -1.0])


def _layout() -> tuple[np.ndarray, np.ndarray]:
    """(perm, sign) over the BASE_OBS_DIM entries: mirror(obs)[i] = obs[perm[i]] * sign[i]."""
    perm, sign = [], []

    def block(rows: int, row_perm, row_sign):
        start = len(perm)
        for r in range(rows):
            perm.extend(start + r * len(row_perm) + np.asarray(row_perm))
            sign.extend(row_sign)

    block(HISTORY, LEG_SWAP, JOINT_SIGN)  # joint angles
    block(HISTORY, np.arange(4), IMU_SIGN)  # roll, pitch, their rates
    block(HISTORY, LEG_SWAP, JOINT_SIGN)  # previous actions
    frame_perm = np.concatenate([np.arange(7), 7 + LEG_SWAP])
    frame_sign = np.concatenate([FRAME_POS_SIGN, QUAT_SIGN, JOINT_SIGN])
    assert len(frame_perm) == FRAME_DIM
    block(len(FUTURE_STEPS), frame_perm, frame_sign)
    assert len(perm) == BASE_OBS_DIM, len(perm)
    return np.asarray(perm), np.asarray(sign, np.float32)


OBS_PERM, OBS_SIGN = _layout()


def obs_layout(classifier_input: bool = False, command_input: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(perm, sign) of the whole observation of an env with these extras (EnvConfig.obs), in
    GuideDogEnv._obs' order: the base 160, P(human) (kept), the command one-hot (twists swapped)."""
    perm, sign = [OBS_PERM], [OBS_SIGN]
    n = BASE_OBS_DIM
    if classifier_input:
        perm.append(np.array([n]))
        sign.append(np.ones(1, np.float32))
        n += 1
    if command_input:
        swap = np.arange(NUM_INTENTS)
        swap[[TWIST_LEFT, TWIST_RIGHT]] = [TWIST_RIGHT, TWIST_LEFT]
        perm.append(n + swap)
        sign.append(np.ones(NUM_INTENTS, np.float32))
    return np.concatenate(perm), np.concatenate(sign)


def mirror_obs(obs):
    """(..., >= 160) observation -> the mirrored 160-D base observation."""
    return obs[..., OBS_PERM] * jnp.asarray(OBS_SIGN, obs.dtype)


def mirror_action(a):
    """(..., 12) normalised action (or joint angles, or joint-angle offsets) -> its mirror image."""
    return a[..., LEG_SWAP] * jnp.asarray(JOINT_SIGN, a.dtype)


def mirror_qpos(qpos, qadr):
    """Free-joint qpos (x, y, z, quat, ...) with the joints at `qadr` -> the mirror-image pose
    (world x-z plane): y negated, quaternion (w, -x, y, -z), joints mirrored."""
    out = qpos.at[1].multiply(-1.0).at[3:7].multiply(jnp.asarray(QUAT_SIGN, qpos.dtype))
    return out.at[qadr].set(mirror_action(qpos[qadr]))


def blend(a_base, a_mirror, beta):
    """pi + beta (a_m - pi), clipped to the action box; beta (...,) broadcast over the joints."""
    return jnp.clip(a_base + jnp.asarray(beta)[..., None] * (a_mirror - a_base), -1.0, 1.0)


def mirrored_act(policy, obs):
    """The mirror-image policy's action a_m(s) = M_a pi(M_o s) (policy: mjx_guidedog.policy.Policy)."""
    return mirror_action(policy.act(mirror_obs(obs[..., :BASE_OBS_DIM])))
