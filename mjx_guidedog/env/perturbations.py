"""External perturbation samplers (PAPER III-A; fine-tuning feedback forces, PAPER IV).

Each sampler is written for ONE env with its own state in the env state, is advanced once per
control step, and is vmapped by the environment with everything else. All are applied in
intervals: on for U(on_s) seconds, then off for U(off_s) seconds, repeatedly; an episode starts in
an "off" interval so the robot first gets going.

  gait      human gait force at the harness handle: F = gain x mass x a(t) of a random (training)
            person from a random start time of their treadmill trial (so a random speed), in the
            robot's heading frame (the person walks beside the robot, facing the same way).
  push      random push: a force of magnitude U(push_force_n) N in a uniformly random direction at
            the COM of a random robot body (trunk, a hip, thigh or calf), constant over the interval.
  feedback  a person's intentional feedback at the handle, labelled: 0 pull back (slow down),
            1 push forward, 2 twist left, 3 twist right (lateral force at the handle, which sits
            0.30 m behind the trunk origin, so it yaws the robot). Two models: "constant" (a force
            of fixed magnitude ramped in over feedback_ramp_s) and "reactive" (a spring-damper to
            the person's hand, which moves with the intended velocity: the force vanishes when the
            robot follows; used by the fine-tuning stages).

Forces act at points off the body's COM; MuJoCo's `xfrc_applied` is a wrench at the body COM, so
the torque (p - com) x F is added (see `wrench_at_point`). Forces are held constant over a control
step (33 ms): a zero-order hold, like the policy's own actions.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from .. import quat as Q
from .config import PerturbConfig

PULL_BACK, PUSH_FORWARD, TWIST_LEFT, TWIST_RIGHT = 0, 1, 2, 3
NUM_INTENTS = 4
# Unit force direction per intent in the robot heading frame (x forward, y left).
INTENT_DIRECTIONS = jnp.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])


@flax.struct.dataclass
class Interval:
    active: jax.Array  # () bool
    timer: jax.Array  # () int32: control steps left in the current on/off phase
    elapsed: jax.Array  # () int32: control steps since the current on phase began


@flax.struct.dataclass
class GaitState:
    interval: Interval
    person: jax.Array  # () int32 index into the gait bank
    index: jax.Array  # () int32 sample index into that person's trial (advances 1 per step)


@flax.struct.dataclass
class PushState:
    interval: Interval
    body: jax.Array  # () int32 body id
    force: jax.Array  # (3,) N, world frame


@flax.struct.dataclass
class FeedbackState:
    interval: Interval
    intent: jax.Array  # () int32, one of the four intents above
    magnitude: jax.Array  # () N
    ref_torque: jax.Array  # (12,) joint torques just before the force began (N m), for r_f
    ref_height: jax.Array  # () trunk height just before the force began (m), for r_h
    hand_pos: jax.Array  # (2,) reactive model: the person's hand, world x, y (m)
    hand_vel: jax.Array  # (2,) its velocity (m/s), fixed from the onset
    # robot velocity (m/s) and heading (rad) just before the onset: "follows" is measured against
    # them. With the arm (feedback_arm_tau_s > 0) they are the arm's filtered values, the pace the
    # person keeps; the filter lags a robot that turns by itself (see experiments/results/
    # pretrain_cpu_feedback_5_10/), which shifts the twist rows of follow_eval
    ref_velocity: jax.Array  # (2,)
    ref_yaw: jax.Array  # ()
    # the person's arm (feedback_arm_tau_s > 0): the handle's motion low-passed (first order, time
    # constant feedback_arm_tau_s) and the robot's walking velocity and heading (two such stages in
    # a row: the pace the person keeps beside the robot); unused when it is 0
    arm_pos: jax.Array  # (2,) handle, world x, y (m)
    arm_vel: jax.Array  # (2,) handle velocity: the filtered position's rate (m/s)
    arm_robot_vel: jax.Array  # (2, 2) trunk velocity after the first and the second stage (m/s)
    arm_heading: jax.Array  # (2, 2) cos, sin of the heading (filtered as a vector), both stages
    # feedback_arm_relative: the hand's own motion through the same filter (world x, y, m; m/s),
    # what the spring-damper pulls instead of hand_pos / hand_vel; unused otherwise
    arm_hand: jax.Array  # (2,)
    arm_hand_vel: jax.Array  # (2,)


@flax.struct.dataclass
class PerturbState:
    gait: GaitState
    push: PushState
    feedback: FeedbackState


def _steps(key, rng_s: tuple[float, float], ctrl_dt: float) -> jax.Array:
    lo, hi = rng_s
    s = jax.random.uniform(key, (), minval=lo, maxval=hi)
    return jnp.maximum(jnp.round(s / ctrl_dt), 1).astype(jnp.int32)


def interval_init(key, off_s, ctrl_dt) -> Interval:
    return Interval(active=jnp.asarray(False), timer=_steps(key, off_s, ctrl_dt),
                    elapsed=jnp.asarray(0, jnp.int32))


def interval_step(iv: Interval, key, on_s, off_s, ctrl_dt, enabled: bool) -> tuple[Interval, jax.Array]:
    """Advance one control step; returns the new interval and whether an on phase starts now."""
    if not enabled:
        return iv, jnp.asarray(False)
    flip = iv.timer <= 1
    k_on, k_off = jax.random.split(key)
    becomes_active = jnp.where(flip, ~iv.active, iv.active)
    started = flip & ~iv.active
    new_timer = jnp.where(flip, jnp.where(becomes_active, _steps(k_on, on_s, ctrl_dt),
                                          _steps(k_off, off_s, ctrl_dt)), iv.timer - 1)
    elapsed = jnp.where(started, 0, iv.elapsed + 1).astype(jnp.int32)
    return Interval(active=becomes_active, timer=new_timer, elapsed=elapsed), started


def wrench_at_point(force: jax.Array, point: jax.Array, com: jax.Array) -> jax.Array:
    """The (6,) [force, torque] at the body COM equivalent to `force` (N) applied at `point` (m)."""
    return jnp.concatenate([force, jnp.cross(point - com, force)])


def heading_to_world(v: jax.Array, yaw: jax.Array) -> jax.Array:
    return jnp.append(Q.rotate_xy(yaw, v[:2]), v[2])


class Perturber:
    """Static configuration (which samplers are on, the gait bank, push bodies) + pure functions."""

    def __init__(self, cfg: PerturbConfig, ctrl_dt: float, gait_bank, gait_gain, gait_mask,
                 push_bodies):
        self.cfg = cfg
        self.ctrl_dt = ctrl_dt
        mode = cfg.mode
        self.gait_on = mode in ("gait", "both")
        self.push_on = mode in ("random", "both")
        self.feedback_on = mode in ("feedback", "feedback+random")
        self.push_on = self.push_on or mode == "feedback+random"
        self.reactive = cfg.feedback_model == "reactive"
        self.bank = gait_bank
        self.gain = float(gait_gain) * cfg.gait_gain_scale
        self.mask = jnp.asarray(gait_mask, jnp.float32)
        self.push_bodies = jnp.asarray(push_bodies, jnp.int32)

    def init(self, key, torque: jax.Array, height: jax.Array, handle_xy=None, yaw=None, velocity_xy=None) -> PerturbState:
        """velocity_xy: the walking velocity the person sets off at (the arm filter's start)."""
        c, dt = self.cfg, self.ctrl_dt
        k = jax.random.split(key, 3)
        z = jnp.asarray(0, jnp.int32)
        return PerturbState(
            gait=GaitState(interval_init(k[0], c.gait_off_s, dt), person=z, index=z),
            push=PushState(interval_init(k[1], c.push_off_s, dt), body=self.push_bodies[0],
                           force=jnp.zeros(3)),
            feedback=FeedbackState(interval_init(k[2], c.feedback_off_s, dt), intent=z,
                                   magnitude=jnp.asarray(0.0), ref_torque=torque, ref_height=height,
                                   hand_pos=jnp.zeros(2) if handle_xy is None else handle_xy,
                                   hand_vel=jnp.zeros(2), ref_velocity=jnp.zeros(2),
                                   ref_yaw=jnp.asarray(0.0) if yaw is None else yaw,
                                   # the handle filter as if it had tracked that pace: lag v tau
                                   arm_pos=(jnp.zeros(2) if handle_xy is None else handle_xy)
                                   - (0.0 if velocity_xy is None else velocity_xy) * c.feedback_arm_tau_s,
                                   arm_vel=jnp.zeros(2) if velocity_xy is None else velocity_xy,
                                   arm_robot_vel=jnp.zeros((2, 2)) if velocity_xy is None else
                                   jnp.stack([velocity_xy, velocity_xy]),
                                   arm_heading=jnp.tile(jnp.array([1.0, 0.0]) if yaw is None else
                                                        jnp.stack([jnp.cos(yaw), jnp.sin(yaw)]), (2, 1)),
                                   arm_hand=jnp.zeros(2), arm_hand_vel=jnp.zeros(2)),
        )

    def step(self, ps: PerturbState, key, torque: jax.Array, height: jax.Array, handle_xy=None,
             velocity_xy=None, yaw=None) -> PerturbState:
        """Advance all samplers by one control step. torque/height: the step just finished;
        handle_xy / velocity_xy (trunk) / yaw: the robot now (needed by the reactive model)."""
        c, dt = self.cfg, self.ctrl_dt
        k = jax.random.split(key, 8)
        # gait
        giv, gstart = interval_step(ps.gait.interval, k[0], c.gait_on_s, c.gait_off_s, dt, self.gait_on)
        if self.gait_on:
            n_people = self.bank.length.shape[0]
            person = jnp.where(gstart, jax.random.randint(k[1], (), 0, n_people), ps.gait.person)
            length = self.bank.length[person]
            index = jnp.where(gstart, jax.random.randint(k[2], (), 0, length), ps.gait.index + 1)
            gait = GaitState(giv, person=person.astype(jnp.int32), index=(index % length).astype(jnp.int32))
        else:
            gait = ps.gait
        # push
        piv, pstart = interval_step(ps.push.interval, k[3], c.push_on_s, c.push_off_s, dt, self.push_on)
        body = jnp.where(pstart, self.push_bodies[jax.random.randint(k[4], (), 0, self.push_bodies.shape[0])],
                         ps.push.body)
        d = jax.random.normal(k[5], (3,))
        d = d / jnp.maximum(jnp.linalg.norm(d), 1e-6)
        mag = jnp.minimum(jax.random.uniform(k[6], (), minval=c.push_force_n[0], maxval=c.push_force_n[1]),
                          c.push_force_n[1])
        push = PushState(piv, body=body.astype(jnp.int32), force=jnp.where(pstart, mag * d, ps.push.force))
        # feedback: the reference torque/height track the present while no force acts, and freeze
        # at the value just before the force begins (PAPER eq. 3-4)
        fb = ps.feedback
        fiv, fstart = interval_step(fb.interval, k[7], c.feedback_on_s, c.feedback_off_s, dt, self.feedback_on)
        ki, km = jax.random.split(jax.random.fold_in(k[7], 1))
        intents = tuple(c.feedback_intents)
        drawn = jax.random.randint(ki, (), 0, len(intents))
        if intents != tuple(range(NUM_INTENTS)):  # static: the default draws exactly as before
            drawn = jnp.asarray(intents, jnp.int32)[drawn]
        intent = jnp.where(fstart, drawn, fb.intent)
        magn = jnp.where(fstart, jax.random.uniform(km, (), minval=c.feedback_force_n[0],
                                                   maxval=c.feedback_force_n[1]), fb.magnitude)
        tracking = ~fb.interval.active
        hand_pos, hand_vel, ref_vel, ref_yaw = fb.hand_pos, fb.hand_vel, fb.ref_velocity, fb.ref_yaw
        arm = dict(arm_pos=fb.arm_pos, arm_vel=fb.arm_vel, arm_robot_vel=fb.arm_robot_vel, arm_heading=fb.arm_heading,
                   arm_hand=fb.arm_hand, arm_hand_vel=fb.arm_hand_vel)
        alpha = dt / (c.feedback_arm_tau_s + dt)
        if self.reactive and c.feedback_arm_tau_s > 0:
            # the arm low-passes what the hand sees: the handle's position (and its rate), the
            # trunk's velocity and heading; the intent below starts from these

            def two_stages(prev, x):
                s1 = prev[0] + alpha * (x - prev[0])
                return jnp.stack([s1, prev[1] + alpha * (s1 - prev[1])])

            pos = fb.arm_pos + alpha * (handle_xy - fb.arm_pos)
            arm.update(arm_pos=pos, arm_vel=(pos - fb.arm_pos) / dt, arm_robot_vel=two_stages(fb.arm_robot_vel, velocity_xy),
                       arm_heading=two_stages(fb.arm_heading, jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])))
            handle_xy, velocity_xy = pos, arm["arm_robot_vel"][1]
            yaw = jnp.arctan2(arm["arm_heading"][1, 1], arm["arm_heading"][1, 0])
        if self.reactive:
            # the hand starts at the handle with the robot's velocity plus the intent's change, in
            # the heading frame at onset, and then moves on at that velocity
            c_ = self.cfg
            dv = jnp.stack([jnp.array([-c_.feedback_slow_mps, 0.0]), jnp.array([c_.feedback_fast_mps, 0.0]),
                            jnp.array([0.0, c_.feedback_turn_mps]), jnp.array([0.0, -c_.feedback_turn_mps])])[intent]
            cmd = velocity_xy + Q.rotate_xy(yaw, dv)
            ref_vel = jnp.where(tracking, velocity_xy, ref_vel)
            ref_yaw = jnp.where(tracking, yaw, ref_yaw)
            hand_vel = jnp.where(fstart, cmd, hand_vel)
            if c.feedback_arm_relative and c.feedback_arm_tau_s > 0:
                # the hand sets off where the handle is without the filter's lag (the filtered
                # handle + tau x the pace), and what the spring pulls is the hand's own motion
                # through the same filter, started as if it had walked at that pace: a robot that
                # moves with the hand from the onset then feels no force, where the plain arm
                # leaves a hand that speeds up by dv a further dv x tau ahead of the handle (12 N
                # at 0.4 m/s, 60 N/m, 0.5 s) however well the robot follows
                # (experiments/results/force_floor/)
                unlagged = handle_xy + c.feedback_arm_tau_s * velocity_xy
                held = fiv.active & ~fstart
                hand_pos = jnp.where(held, hand_pos + hand_vel * dt, unlagged)
                fh = jnp.where(held, fb.arm_hand + alpha * (hand_pos - fb.arm_hand), handle_xy)
                arm.update(arm_hand=fh, arm_hand_vel=jnp.where(held, (fh - fb.arm_hand) / dt, velocity_xy))
            else:
                hand_pos = jnp.where(fstart, handle_xy, jnp.where(fiv.active, hand_pos + hand_vel * dt, handle_xy))
        feedback = FeedbackState(fiv, intent=intent.astype(jnp.int32), magnitude=magn,
                                 ref_torque=jnp.where(tracking, torque, fb.ref_torque),
                                 ref_height=jnp.where(tracking, height, fb.ref_height),
                                 hand_pos=hand_pos, hand_vel=hand_vel, ref_velocity=ref_vel, ref_yaw=ref_yaw, **arm)
        return PerturbState(gait=gait, push=push, feedback=feedback)

    # ------------------------------------------------------------------ forces of the current state
    def handle_force(self, ps: PerturbState, yaw: jax.Array, handle_xy=None, handle_vel_xy=None,
                     cap=None) -> jax.Array:
        """(3,) world-frame force at the harness handle (N): gait + feedback. The reactive
        feedback model needs the handle's position and velocity (world x, y); `cap` (N) replaces
        its force cap feedback_force_n[1] (the env's cap curriculum)."""
        f = jnp.zeros(3)
        if self.gait_on:
            from ..gait import force_at

            fg = force_at(self.bank, ps.gait.person, ps.gait.index, self.gain, self.mask)
            f = f + jnp.where(ps.gait.interval.active, heading_to_world(fg, yaw), 0.0)
        if self.feedback_on:
            fb = ps.feedback
            if self.reactive:
                c = self.cfg
                hand_xy, hand_vel_xy = fb.hand_pos, fb.hand_vel
                if c.feedback_arm_tau_s > 0:  # the arm goes along with the handle's sway
                    handle_xy, handle_vel_xy = fb.arm_pos, fb.arm_vel
                    if c.feedback_arm_relative:  # and with the hand's own motion, so only their difference pulls
                        hand_xy, hand_vel_xy = fb.arm_hand, fb.arm_hand_vel
                fxy = c.feedback_stiffness * (hand_xy - handle_xy) + c.feedback_damping * (hand_vel_xy - handle_vel_xy)
                n = jnp.linalg.norm(fxy)
                cap_n = c.feedback_force_n[1] if cap is None else cap
                fxy = fxy * jnp.minimum(1.0, cap_n / jnp.maximum(n, 1e-6))
                f = f + jnp.where(fb.interval.active, jnp.concatenate([fxy, jnp.zeros(1)]), 0.0)
            else:
                ramp = jnp.clip((fb.interval.elapsed + 1) * self.ctrl_dt / max(self.cfg.feedback_ramp_s, 1e-6), 0, 1)
                ff = INTENT_DIRECTIONS[fb.intent] * fb.magnitude * ramp
                f = f + jnp.where(fb.interval.active, heading_to_world(ff, yaw), 0.0)
        return f

    def push_force(self, ps: PerturbState) -> tuple[jax.Array, jax.Array]:
        """(body id, (3,) world force at its COM)."""
        return ps.push.body, jnp.where(ps.push.interval.active & self.push_on, ps.push.force, 0.0)

    @staticmethod
    def label(ps: PerturbState) -> jax.Array:
        """1 when a human force (gait or feedback) acts at the handle, else 0 (pushes are 0)."""
        return (ps.gait.interval.active | ps.feedback.interval.active).astype(jnp.int32)

    def command(self, ps: PerturbState) -> jax.Array:
        """(4,) one-hot feedback intent while a feedback force acts, zeros otherwise."""
        return jax.nn.one_hot(ps.feedback.intent, NUM_INTENTS) * ps.feedback.interval.active
