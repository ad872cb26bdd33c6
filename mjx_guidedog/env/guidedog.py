"""The MJX guide-dog environment: pure `reset(key) -> State`, `step(State, action) -> State`.

A Unitree A1 with a rigid harness imitates a reference pace clip (PAPER III, FT) under external
perturbations (human gait force at the handle, random pushes, feedback forces) and domain
randomisation. One env is written here and vmapped (`BatchedEnv`); everything the step needs lives
in the brax-style `State` (brax.envs.base.State), so brax wrappers apply:

  state.pipeline_state   mjx.Data
  state.obs              (obs_size,) float32, 160-D pre-training layout (+ optional extras)
  state.reward/done      scalars; done = failure or time limit
  state.metrics          per-step scalars: reward/<term>, forward_speed, handle_force, ...
  state.info             rng, steps, truncation (1 = time limit), last_obs (the true next
                         observation when the env was auto-reset), env (EnvExtras, typed)

Finished envs reset inside `step` (auto-reset), so a trainer can `lax.scan` over steps. On a
reset, `obs` is the new episode's first observation and `info['last_obs']` the observation the
finished episode ended in: time-limit endings (truncation = 1) bootstrap from it, failures do not.

Design choices (see README "Environment"):
- The 0.3 s warm-up on the default pose (FT) is simulated once, in C MuJoCo at construction, on the
  nominal model; every episode starts from that settled state, so a reset costs no physics.
- The reference is re-anchored (x, y and heading) to the robot at reset and at each cycle wrap;
  episode.hold_heading_max_rad keeps up to that much of its heading error at the wrap, and
  episode.hold_progress_max_m up to that much of its lead along the heading.
- Non-foot ground contact is detected geometrically (feet-only collisions): a trunk-box corner or
  a knee below its clearance height.
"""

from __future__ import annotations

import math

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from .._mjx import mjx  # before brax, which imports mujoco.mjx too

from brax.envs.base import Env, State  # noqa: E402

from .. import quat as Q
from .. import robot
from ..motion import clip as motion
from . import control, perturbations, randomization, rewards
from .config import EnvConfig

# Observation layout (REFERENCE §3). History groups (newest first, 3 steps each):
HISTORY = 3
SENSOR_DIM = 16  # 12 joint angles + roll, pitch, roll rate, pitch rate
FUTURE_STEPS = (1, 2, 10, 30)  # reference frames ahead, in control steps
FRAME_DIM = 19  # relative root position 3 + heading-free root quaternion 4 + 12 joints
FAIL_CAUSES = ("contact", "root_pos", "root_rot", "joint_limit", "unstable")
BASE_OBS_DIM = HISTORY * (12 + 4 + 12) + len(FUTURE_STEPS) * FRAME_DIM  # = 160
COMMAND_DIM = 2  # the optional reference command after the 12 joint actions (episode.reference_command)


@flax.struct.dataclass
class Anchor:
    """Maps clip coordinates to the world: world = robot_xy + Rz(dyaw) (clip_xy - clip_xy0), and
    with a turning reference (episode.reference_yaw_rate) the heading turned by the yaw rate x the
    time since the anchor was set."""

    robot_xy: jax.Array  # (2,)
    clip_xy: jax.Array  # (2,)
    dyaw: jax.Array  # ()
    cycle: jax.Array  # () int32: the clip cycle this anchor was set in
    clip_t: jax.Array  # () s, the clip time at which it was set


@flax.struct.dataclass
class EnvExtras:
    step_count: jax.Array  # () int32, steps since creation (not reset): drives the curriculum
    episode_limit: jax.Array  # () int32 time limit of this episode (control steps)
    t_ref0: jax.Array  # () s, the clip time at the episode start (random start phase)
    ref_rate: jax.Array  # () playback rate of the clip this episode (episode.reference_rate)
    ref_stride: jax.Array  # () stride scale of the reference (1 unless episode.reference_stride_share)
    ref_yaw_rate: jax.Array  # () rad/s the reference turns at this episode (episode.reference_yaw_rate)
    anchor: Anchor
    filt: control.FilterState
    prev_target: jax.Array  # (12,) filtered target at the previous control step (rad)
    action_hist: jax.Array  # (3, 12) absolute joint targets before filtering, newest first
    sensor_ring: jax.Array  # (L, 16) sensor readings at the physics rate, newest first
    sensor_hist: jax.Array  # (3, 16) delayed readings seen by the policy, newest first
    torque: jax.Array  # (12,) joint torque averaged over the last control step (N m)
    torque_last: jax.Array  # (12,) joint torque of the last physics substep (N m)
    handle_force: jax.Array  # (3,) world force applied at the handle during the last step (N)
    perturb: perturbations.PerturbState
    dr: randomization.DRParams
    ep_return: jax.Array  # () running return of the current episode
    classifier: jax.Array  # () optional observation input, written by the agent


def _strong(tree):
    """Drop JAX's weak types so reset and step return identical pytree types (no retracing when a
    jitted step is fed the output of reset, then its own output)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x)), tree)


class GuideDogEnv(Env):
    """One env; vmap it (or use BatchedEnv). Static configuration is held on the instance."""

    def __init__(self, cfg: EnvConfig = EnvConfig(), num_envs: int = 1, gait_bank=None, clip=None):
        self.cfg = cfg
        self.num_envs = int(num_envs)  # used only to turn per-env step counts into env steps
        cc = cfg.control
        model = robot.load_model(cfg.model_file or None)
        model.opt.timestep = cc.sim_dt
        self.mj_model = model
        self.spec = spec = robot.robot_spec(model, cfg.model_file or None)
        # this process's first device (MJX's default, jax.devices()[0], is process 0's under
        # jax.distributed: a constant other hosts could not read)
        self.mx = mjx.put_model(model, device=jax.local_devices()[0])
        self.ctrl_dt = cc.ctrl_dt
        self.n_substeps = cc.n_substeps
        if clip is None:
            from ..motion import default_clip_path

            clip = motion.load_clip(cfg.motion_file or default_clip_path())
        self.clip = clip
        self.clip_duration = motion.duration(clip)
        # the clip's mean root velocity in the plane (m per clip second): a turning reference bends
        # this straight progress into an arc and turns the sway about it with the heading
        ends = motion.frame_at(clip, jnp.asarray([0.0, self.clip_duration]))
        self.clip_mean_vel = np.asarray(ends.root_pos[1, :2] - ends.root_pos[0, :2]) / self.clip_duration
        # the clip's mean joint pose over one cycle (rad): a stride-scaled reference
        # (episode.reference_stride_share) scales each joint's swing about it
        self.clip_mean_joints = np.asarray(clip.joints[:-1]).mean(0) if clip.num_frames > 1 \
            else np.asarray(clip.joints[0])
        # gait force bank (only loaded when a mode uses it)
        gain, mask = 0.0, np.zeros(3)
        if cfg.perturb.mode in ("gait", "both"):
            from .. import gait

            if gait_bank is None:
                gait_bank = gait.load_bank(cfg.perturb.gait_split, dt=self.ctrl_dt)
            gain, mask = gait.DEFAULT_GAIN, gait.DEFAULT_MASK
        push_bodies = np.concatenate([[spec.trunk_body], spec.hip_bodies, spec.thigh_bodies, spec.calf_bodies])
        self.perturber = perturbations.Perturber(cfg.perturb, self.ctrl_dt, gait_bank, gain, mask,
                                                 push_bodies)
        self.randomizer = randomization.Randomizer(model, spec, cfg.dr, cc.latency)
        b, a = control.butterworth2(cc.filter_cutoff_hz, 1.0 / self.ctrl_dt)
        self.filt_b, self.filt_a = jnp.asarray(b, jnp.float32), jnp.asarray(a, jnp.float32)
        max_latency = max(cc.latency, cfg.dr.latency[1] if cfg.dr.enabled else 0.0)
        self.ring_len = int(math.ceil(max_latency / cc.sim_dt)) + 2
        # static arrays (numpy constants fold into the graph)
        self.qadr = np.asarray(spec.qpos_adr)
        self.dadr = np.asarray(spec.dof_adr)
        self.act = np.asarray(spec.actuator_ids)
        self.lower, self.upper = spec.lower.astype(np.float32), spec.upper.astype(np.float32)
        self.kp, self.kd = robot.KP.astype(np.float32), robot.KD.astype(np.float32)
        self.handle_local = model.site_pos[spec.handle_site].astype(np.float32)  # in harness frame
        assert np.allclose(model.body_pos[spec.harness_body], 0) and model.body_parentid[spec.harness_body] == spec.trunk_body
        self.harness_com_local = model.body_ipos[spec.harness_body].astype(np.float32)
        hs = spec.trunk_half_size
        self.trunk_corners = np.array([[sx * hs[0], sy * hs[1], sz * hs[2]] for sx in (-1, 1)
                                       for sy in (-1, 1) for sz in (-1, 1)], np.float32)
        self._settle(cfg.episode.warmup_s)

    # ------------------------------------------------------------------------------------ setup
    def _settle(self, warmup_s: float):
        """Warm-up once: PD on the default pose for warmup_s in C MuJoCo (nominal model)."""
        m, spec = self.mj_model, self.spec
        d = mujoco.MjData(m)
        d.qpos[:] = m.key_qpos[0] if m.nkey else d.qpos
        d.qpos[spec.qpos_adr] = robot.DEFAULT_POSE
        d.qpos[2] = spec.standing_height
        mujoco.mj_forward(m, d)
        for _ in range(int(round(warmup_s / m.opt.timestep))):
            q, qd = d.qpos[spec.qpos_adr], d.qvel[spec.dof_adr]
            tau = np.clip(robot.KP * (robot.DEFAULT_POSE - q) - robot.KD * qd, -robot.TORQUE_LIMIT, robot.TORQUE_LIMIT)
            d.ctrl[spec.actuator_ids] = tau
            mujoco.mj_step(m, d)
        d.qpos[0:2] = 0.0  # start at the origin, heading +x
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        self.init_qpos = d.qpos.astype(np.float32).copy()
        self.init_torque = np.clip(robot.KP * (robot.DEFAULT_POSE - d.qpos[spec.qpos_adr]),
                                   -robot.TORQUE_LIMIT, robot.TORQUE_LIMIT).astype(np.float32)
        self.data0 = mjx.put_data(m, d, device=jax.local_devices()[0])

    @property
    def observation_size(self) -> int:
        o = self.cfg.obs
        return BASE_OBS_DIM + (1 if o.classifier_input else 0) + (perturbations.NUM_INTENTS if o.command_input else 0)

    @property
    def action_size(self) -> int:
        return 12

    @property
    def backend(self) -> str:
        return "mjx"

    # ------------------------------------------------------------------------------- reference
    def reference(self, ex: EnvExtras, t_clip, frame: motion.RefFrame | None = None) -> motion.RefFrame:
        """The reference at clip time(s) t_clip in world coordinates (anchored); velocities at the
        episode's playback rate. A turning reference (yaw rate w) is turned by theta = w x the real
        time since the anchor; of its displacement from the anchor, the clip's mean progress is
        bent into the arc (rotated by theta / 2, shortened by sinc(theta / 2): exact for straight
        motion at constant speed) and the sway about it turned by theta, so that the path's
        velocity is the clip's turned with the heading to within w x the sway (~0.01 m/s).
        `frame`: the clip's frame at t_clip when the caller has it already. With a stride scale s
        (episode.reference_stride_share) the displacement, the horizontal velocity and each joint's
        swing about the clip's mean pose are s x the clip's."""
        f = motion.frame_at(self.clip, t_clip) if frame is None else frame
        stride = 1.0
        if self.striding:  # static: the clip's stride when off
            f, stride = self._stride(f, ex.ref_stride), ex.ref_stride
        a = ex.anchor
        d = (f.root_pos[..., :2] - a.clip_xy) * stride
        heading = jnp.broadcast_to(a.dyaw, jnp.shape(t_clip))
        spin = jnp.zeros(jnp.shape(t_clip) + (3,))
        if self.turning:  # static: the reference as before when off
            theta = self._turned(ex, t_clip)
            half = 0.5 * theta
            chord = jnp.sinc(half / jnp.pi)  # sin(half) / half, 1 at 0
            progress = jnp.asarray(self.clip_mean_vel, jnp.float32) * stride * (t_clip - a.clip_t)[..., None]
            d = Q.rotate_xy(half, progress * chord[..., None]) + Q.rotate_xy(theta, d - progress)
            heading = heading + theta
            spin = spin.at[..., 2].set(ex.ref_yaw_rate)
        xy = a.robot_xy + Q.rotate_xy(a.dyaw, d)
        turn = Q.from_yaw(heading)
        return motion.RefFrame(
            root_pos=jnp.concatenate([xy, f.root_pos[..., 2:]], -1),
            root_quat=Q.mul(turn, f.root_quat),
            joints=f.joints,
            root_lin_vel=Q.rotate(turn, f.root_lin_vel) * ex.ref_rate,
            root_ang_vel=Q.rotate(turn, f.root_ang_vel) * ex.ref_rate + spin,
            joint_vel=f.joint_vel * ex.ref_rate,
        )

    @property
    def turning(self) -> bool:
        return self.cfg.episode.reference_yaw_rate != (0.0, 0.0)

    @property
    def striding(self) -> bool:
        return self.cfg.episode.reference_stride_share > 0.0

    def _stride(self, f: motion.RefFrame, s) -> motion.RefFrame:
        """The clip's frame with its stride scaled by s: joints swing s x as far about the clip's
        mean pose, at s x the joint and horizontal root velocity (the root's displacement is
        scaled where it is anchored, in `reference`)."""
        s = jnp.asarray(s)[..., None]
        mean = jnp.asarray(self.clip_mean_joints, jnp.float32)
        return f.replace(joints=mean + s * (f.joints - mean), joint_vel=f.joint_vel * s,
                         root_lin_vel=f.root_lin_vel.at[..., :2].multiply(s))

    def speed_split(self, k):
        """Speed factor k (x the clip's speed) -> (playback rate, stride scale) =
        (k^(1 - share), k^share), episode.reference_stride_share; (k, 1) when 0."""
        share = self.cfg.episode.reference_stride_share
        if share == 0.0:  # static
            return k, jnp.ones_like(k)
        return k ** (1.0 - share), k ** share

    def _turned(self, ex: EnvExtras, t_clip):
        """Heading the reference has turned since its anchor at clip time t_clip (rad)."""
        return ex.ref_yaw_rate * (t_clip - ex.anchor.clip_t) / ex.ref_rate

    def command_values(self, u):
        """Command u in [-1, 1]^2 -> (rate, yaw rate rad/s): 0 = (1, 0), +-1 = the ends of
        episode.reference_rate / reference_yaw_rate, linear in between on either side."""
        u = jnp.clip(u, -1.0, 1.0)
        (lo, hi), (wlo, whi) = self.cfg.episode.reference_rate, self.cfg.episode.reference_yaw_rate
        rate = 1.0 + jnp.where(u[0] >= 0, u[0] * (hi - 1.0), u[0] * (1.0 - lo))
        yaw_rate = jnp.where(u[1] >= 0, u[1] * whi, -u[1] * wlo)
        return rate, yaw_rate

    def command_reference(self, ex: EnvExtras, steps, rate, yaw_rate) -> EnvExtras:
        """From control step `steps` of the episode on, play the clip at speed factor `rate`
        (split into playback rate and stride by speed_split) turning at `yaw_rate`, continuing
        from where the reference is now: re-anchored on the reference itself (its position and
        heading at the current clip time), the start time shifted so that the clip time is
        continuous. The cycle wrap still re-anchors it to the robot."""
        t = self.clip_time(ex, steps)
        f = motion.frame_at(self.clip, t)
        ref = self.reference(ex, t, frame=f)
        anchor = Anchor(robot_xy=ref.root_pos[:2], clip_xy=f.root_pos[:2], dyaw=self._heading(ex, t),
                        cycle=ex.anchor.cycle, clip_t=t)
        rate, stride = self.speed_split(rate)
        return ex.replace(anchor=anchor, t_ref0=t - steps * self.ctrl_dt * rate, ref_rate=rate,
                          ref_stride=stride, ref_yaw_rate=yaw_rate)

    def _heading(self, ex: EnvExtras, t_clip):
        """The anchor heading offset (rad) that continues the reference's heading at clip time
        t_clip under a new anchor set there (frame_at's clip heading is continuous in t)."""
        return ex.anchor.dyaw + (self._turned(ex, t_clip) if self.turning else 0.0)

    def clip_time(self, ex: EnvExtras, steps) -> jax.Array:
        """Clip time (s) after `steps` control steps of this episode (at rate 1 exactly
        t_ref0 + steps x ctrl_dt)."""
        return ex.t_ref0 + steps * self.ctrl_dt * ex.ref_rate

    def _anchor_cycle(self, t_clip) -> jax.Array:
        """Index of the anchor period t_clip is in: it changes (re-anchoring the reference) each
        time the clip's phase passes episode.anchor_phase (0: at each cycle wrap) + k /
        episode.anchors_per_cycle."""
        ep = self.cfg.episode
        return jnp.floor((t_clip / self.clip_duration - ep.anchor_phase) * ep.anchors_per_cycle).astype(jnp.int32)

    def _anchor(self, qpos, t_clip) -> Anchor:
        f = motion.frame_at(self.clip, t_clip)
        cycle = self._anchor_cycle(t_clip)
        return Anchor(robot_xy=qpos[0:2], clip_xy=f.root_pos[:2],
                      dyaw=Q.yaw(qpos[3:7]) - Q.yaw(f.root_quat), cycle=cycle,
                      clip_t=jnp.asarray(t_clip, jnp.float32))

    # ---------------------------------------------------------------------------- observation
    def sensor(self, qpos, qvel) -> jax.Array:
        """(16,) joint angles, IMU roll, pitch (rad), roll rate, pitch rate (rad/s, base frame)."""
        rpy = robot.quat_to_rpy(qpos[3:7])
        return jnp.concatenate([qpos[self.qadr], rpy[:2], qvel[3:5]])  # free-joint omega is local

    def _delayed(self, ring, latency):
        """The reading `latency` s ago from the physics-rate ring (newest first), interpolated."""
        x = jnp.clip(latency / self.cfg.control.sim_dt, 0.0, self.ring_len - 1.001)
        i = jnp.floor(x).astype(jnp.int32)
        w = x - i
        return (1 - w) * ring[i] + w * ring[i + 1]

    def _obs(self, ex: EnvExtras, qpos, t_clip) -> jax.Array:
        sh, ah = ex.sensor_hist, ex.action_hist
        hist = [sh[:, :12].reshape(-1), sh[:, 12:].reshape(-1), ah.reshape(-1)]
        ts = t_clip + jnp.asarray(FUTURE_STEPS, jnp.float32) * self.ctrl_dt * ex.ref_rate
        fut = self.reference(ex, ts)
        now = self.reference(ex, t_clip)
        yaw = Q.yaw(qpos[3:7])
        inv_heading = Q.from_yaw(-yaw)
        rel = Q.rotate(inv_heading, fut.root_pos - now.root_pos)
        rot = Q.standardize(Q.mul(inv_heading, fut.root_quat))
        frames = jnp.concatenate([rel, rot, fut.joints], -1).reshape(-1)
        parts = hist + [frames]
        if self.cfg.obs.classifier_input:
            parts.append(ex.classifier[None])
        if self.cfg.obs.command_input:
            parts.append(self.perturber.command(ex.perturb))
        return jnp.concatenate(parts).astype(jnp.float32)

    # ------------------------------------------------------------------------------------ reset
    def _curriculum_progress(self, step_count, env_steps: int) -> jax.Array:
        """Fraction in [0, 1] of a curriculum of `env_steps` env steps in all: each env's own
        step_count x num_envs (every env steps once per control step)."""
        return jnp.clip(step_count.astype(jnp.float32) * self.num_envs / env_steps, 0.0, 1.0)

    def _episode_limit(self, step_count) -> jax.Array:
        e = self.cfg.episode
        if not e.curriculum:
            return jnp.asarray(e.max_steps, jnp.int32)
        p = self._curriculum_progress(step_count, e.curriculum_env_steps)
        return jnp.round(e.curriculum_start + (e.max_steps - e.curriculum_start) * p ** 3).astype(jnp.int32)

    def _feedback_cap(self, step_count):
        """The reactive feedback force cap (N) after step_count x num_envs env steps, or None
        (the configured cap) when the curriculum is off."""
        p = self.cfg.perturb
        if p.feedback_cap_env_steps == 0:
            return None
        frac = self._curriculum_progress(step_count, p.feedback_cap_env_steps)
        return p.feedback_cap_start_n + (p.feedback_force_n[1] - p.feedback_cap_start_n) * frac

    def reset(self, rng: jax.Array, step_count: jax.Array | int = 0, start_phase=None) -> State:
        """A new episode from the settled default pose (or, with probability
        episode.reference_init_prob, the reference state); the reference starts at `start_phase` s
        into the clip (default: U(0, episode.start_phase_max_s))."""
        k_dr, k_phase, k_pert, k_next = jax.random.split(rng, 4)
        dr = self.randomizer.sample(k_dr)
        data = self.data0
        qpos, qvel = data.qpos, data.qvel
        t0 = jax.random.uniform(k_phase, (), minval=0.0, maxval=self.cfg.episode.start_phase_max_s)
        if start_phase is not None:
            t0 = jnp.asarray(start_phase, jnp.float32)
        def draw(i, lo_hi):  # U(lo, hi); static: no extra draw (the same PRNG stream as before) when fixed
            lo, hi = lo_hi
            return jax.random.uniform(jax.random.fold_in(k_phase, i), (), minval=lo, maxval=hi) if hi > lo \
                else jnp.asarray(lo, jnp.float32)

        ep = self.cfg.episode  # commanded, episodes start at rate 1, straight
        rate = draw(2, (1.0, 1.0) if ep.reference_command else ep.reference_rate)
        yaw_rate = draw(3, (0.0, 0.0) if ep.reference_command else ep.reference_yaw_rate)
        if ep.reference_range_env_steps > 0:  # static: the range curriculum from (1, 0) outwards
            frac = self._curriculum_progress(jnp.asarray(step_count, jnp.int32), ep.reference_range_env_steps)
            rate, yaw_rate = 1.0 + (rate - 1.0) * frac, yaw_rate * frac
        speed = rate  # x the clip's speed: the reference's pace and the person's
        rate, stride = self.speed_split(rate)
        p_ref = self.cfg.episode.reference_init_prob
        if p_ref > 0:  # static: no cost when off
            f = motion.frame_at(self.clip, t0)
            if self.striding:  # static
                f = self._stride(f, stride)
            q_ref = qpos.at[0:2].set(0.0).at[2].set(f.root_pos[2]).at[3:7].set(f.root_quat).at[self.qadr].set(f.joints)
            v_ref = jnp.zeros_like(qvel).at[0:3].set(f.root_lin_vel * rate).at[3:6].set(
                Q.rotate_inv(f.root_quat, f.root_ang_vel) * rate
                + Q.rotate_inv(f.root_quat, jnp.array([0.0, 0.0, 1.0])) * yaw_rate).at[self.dadr].set(f.joint_vel * rate)
            use = jax.random.uniform(jax.random.fold_in(k_phase, 1)) < p_ref
            qpos, qvel = jnp.where(use, q_ref, qpos), jnp.where(use, v_ref, qvel)
            data = data.replace(qpos=qpos, qvel=qvel)
        q = qpos[self.qadr]
        yaw0 = Q.yaw(qpos[3:7])
        sens = self.sensor(qpos, qvel)
        default = jnp.asarray(robot.DEFAULT_POSE, jnp.float32)
        torque = jnp.asarray(self.init_torque)
        step_count = jnp.asarray(step_count, jnp.int32)
        ex = EnvExtras(
            step_count=step_count,
            episode_limit=self._episode_limit(step_count),
            t_ref0=t0,
            ref_rate=rate,
            ref_stride=stride,
            ref_yaw_rate=yaw_rate,
            anchor=self._anchor(qpos, t0),
            filt=control.filter_init(q),
            prev_target=q,
            action_hist=jnp.tile(default, (HISTORY, 1)),
            sensor_ring=jnp.tile(sens, (self.ring_len, 1)),
            sensor_hist=jnp.tile(sens, (HISTORY, 1)),
            torque=torque,
            torque_last=torque,
            handle_force=jnp.zeros(3),
            # the person sets off at the clip's pace (its mean velocity at this speed, in the heading)
            perturb=self.perturber.init(k_pert, torque, qpos[2], self._handle(qpos)[:2], yaw0,
                                        Q.rotate_xy(yaw0, jnp.asarray(self.clip_mean_vel) * speed)),
            dr=dr,
            ep_return=jnp.asarray(0.0),
            classifier=jnp.asarray(0.0),
        )
        obs = self._obs(ex, qpos, t0)
        zero = jnp.asarray(0.0)
        metrics = {f"reward/{k}": zero for k in rewards.TERMS}
        metrics.update({k: zero for k in ("forward_speed", "yaw_rate", "handle_force", "push_force", "fell",
                                          "truncated", "unstable", "episode_return",
                                          "episode_length", "label")})
        metrics.update({f"fail/{k}": zero for k in FAIL_CAUSES})
        info = {"rng": k_next, "steps": jnp.asarray(0, jnp.int32), "truncation": zero,
                "last_obs": obs, "env": ex}
        return _strong(State(pipeline_state=data, obs=obs, reward=zero, done=zero, metrics=metrics, info=info))

    # ------------------------------------------------------------------------------------- step
    def step(self, state: State, action: jax.Array) -> State:
        """One control step. `action`: 12 normalised joint actions, or with
        episode.reference_command 12 + COMMAND_DIM (the last two a reference command, see
        command_values; a 12-entry action leaves the command as it is)."""
        ex: EnvExtras = state.info["env"]
        if action.shape[-1] == 12 + COMMAND_DIM:  # static (shape)
            if not self.cfg.episode.reference_command:
                raise ValueError("a reference command in the action needs env.episode.reference_command=true")
            ex = self.command_reference(ex, state.info["steps"], *self.command_values(action[12:]))
            action = action[:12]
        data = state.pipeline_state
        rng, k_pert, k_reset = jax.random.split(state.info["rng"], 3)
        mx = randomization.apply(self.mx, ex.dr)
        cc = self.cfg.control

        # 1. external forces for this control step (zero-order hold)
        root, rquat = data.qpos[0:3], data.qpos[3:7]
        yaw = Q.yaw(rquat)
        handle_w = root + Q.rotate(rquat, jnp.asarray(self.handle_local))
        handle_v = self._handle_velocity(data.qpos, data.qvel)
        f_handle = self.perturber.handle_force(ex.perturb, yaw, handle_w[:2], handle_v[:2],
                                               cap=self._feedback_cap(ex.step_count))
        com_w = root + Q.rotate(rquat, jnp.asarray(self.harness_com_local))
        xfrc = jnp.zeros((self.mj_model.nbody, 6)).at[self.spec.harness_body].add(
            perturbations.wrench_at_point(f_handle, handle_w, com_w))
        push_body, push_f = self.perturber.push_force(ex.perturb)
        xfrc = xfrc.at[push_body, :3].add(push_f)
        data = data.replace(xfrc_applied=xfrc)

        # 2. control pipeline: action -> targets -> filter -> substeps of interpolation + PD
        target = control.action_to_target(action)
        filt, q_new = control.filter_step(ex.filt, target, self.filt_b, self.filt_a)
        q_prev = ex.prev_target
        strength = ex.dr.motor_strength

        def substep(carry, i):
            d, ring = carry
            alpha = (i + 1.0) / self.n_substeps
            q_star = q_prev + alpha * (q_new - q_prev)
            tau = control.pd_torque(q_star, d.qpos[self.qadr], d.qvel[self.dadr], self.kp, self.kd,
                                    self.lower, self.upper, cc.max_target_delta, strength,
                                    robot.TORQUE_LIMIT)
            d = d.replace(ctrl=jnp.zeros(self.mj_model.nu).at[self.act].set(tau))
            d = mjx.step(mx, d)
            ring = jnp.concatenate([self.sensor(d.qpos, d.qvel)[None], ring[:-1]])
            return (d, ring), tau

        (data, ring), taus = jax.lax.scan(substep, (data, ex.sensor_ring), jnp.arange(self.n_substeps))
        qpos, qvel = data.qpos, data.qvel

        # 3. physics safety: a NaN/Inf or exploded state ends (and resets) this env only
        unstable = ~(jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))) | (
            jnp.max(jnp.abs(qvel)) > self.cfg.episode.max_joint_vel)
        qpos = jnp.where(unstable, jnp.asarray(self.init_qpos), qpos)
        qvel = jnp.where(unstable, 0.0, qvel)

        # 4. reference, re-anchored at each cycle wrap
        steps = state.info["steps"] + 1
        t_clip = self.clip_time(ex, steps)
        cycle = self._anchor_cycle(t_clip)
        new_anchor = self._anchor(qpos, t_clip)
        ahead = self.cfg.episode.hold_progress_max_m
        if ahead > 0:  # static: keep up to `ahead` m of the reference's lead along its heading (config)
            old = self.reference(ex, t_clip)
            along = jnp.stack([jnp.cos(Q.yaw(old.root_quat)), jnp.sin(Q.yaw(old.root_quat))])
            lead = jnp.dot(old.root_pos[:2] - qpos[0:2], along)
            new_anchor = new_anchor.replace(robot_xy=new_anchor.robot_xy + jnp.clip(lead, -ahead, ahead) * along)
        hold = self.cfg.episode.hold_heading_max_rad
        if hold > 0:  # static: keep up to `hold` rad of the heading error (config)
            err = self._heading(ex, t_clip) - new_anchor.dyaw
            err = jnp.arctan2(jnp.sin(err), jnp.cos(err))
            new_anchor = new_anchor.replace(dyaw=new_anchor.dyaw + jnp.clip(err, -hold, hold))
        anchor = jax.tree_util.tree_map(lambda n, o: jnp.where(cycle > ex.anchor.cycle, n, o),
                                        new_anchor, ex.anchor)
        ex = ex.replace(anchor=anchor)
        ref = self.reference(ex, t_clip)

        # 5. reward terms
        torque = jnp.mean(taus, 0)
        q, quat = qpos[self.qadr], qpos[3:7]
        terms = self.reward_terms(qpos, qvel, ref, torque, ex.perturb.feedback, f_handle)
        reward = rewards.weighted_sum(terms, self.cfg.reward)
        v_world = qvel[0:3]

        # 6. termination
        ec = self.cfg.episode
        corners_z = qpos[2] + Q.rotate(quat, jnp.asarray(self.trunk_corners))[:, 2]
        knees = self._knees(q)
        knees_z = qpos[2] + Q.rotate(quat, knees)[:, 2]
        touched = (jnp.min(corners_z) < ec.trunk_clearance) | (jnp.min(knees_z) < ec.link_clearance)
        pos_err = jnp.linalg.norm(qpos[0:3] - ref.root_pos)
        rot_err = Q.angle_between(quat, ref.root_quat)
        beyond = jnp.any(q < self.lower - ec.joint_limit_margin) | jnp.any(q > self.upper + ec.joint_limit_margin)
        causes = {"contact": touched, "root_pos": pos_err > ec.max_root_pos_error,
                  "root_rot": rot_err > ec.max_root_rot_error, "joint_limit": beyond, "unstable": unstable}
        failed = touched | causes["root_pos"] | causes["root_rot"] | beyond | unstable
        truncated = (steps >= ex.episode_limit) & ~failed
        done = failed | truncated
        reward = jnp.where(unstable | ~jnp.isfinite(reward), 0.0, reward)

        # 7. perturbation samplers, histories, observation
        perturb = self.perturber.step(ex.perturb, k_pert, torque, qpos[2], self._handle(qpos)[:2], qvel[0:2],
                                      Q.yaw(quat))
        latency = ex.dr.latency
        delayed = self._delayed(ring, latency)
        ex = ex.replace(
            step_count=ex.step_count + 1,
            filt=filt,
            prev_target=q_new,
            action_hist=jnp.concatenate([target[None], ex.action_hist[:-1]]),
            sensor_ring=ring,
            sensor_hist=jnp.concatenate([delayed[None], ex.sensor_hist[:-1]]),
            torque=torque,
            torque_last=taus[-1],
            handle_force=f_handle,
            perturb=perturb,
            ep_return=ex.ep_return + reward,
        )
        data = data.replace(qpos=qpos, qvel=qvel)
        obs = self._obs(ex, qpos, t_clip)
        obs = jnp.where(jnp.isfinite(obs), obs, 0.0)
        heading = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
        metrics = {f"reward/{k}": jnp.where(unstable, 0.0, v) for k, v in terms.items()}
        metrics.update({
            "forward_speed": jnp.dot(v_world[:2], heading),
            "yaw_rate": Q.rotate(quat, qvel[3:6])[2],  # rad/s about the world z (free-joint omega is local)
            "handle_force": jnp.linalg.norm(f_handle),
            "push_force": jnp.linalg.norm(push_f),
            "fell": failed.astype(jnp.float32),
            "truncated": truncated.astype(jnp.float32),
            "unstable": unstable.astype(jnp.float32),
            "episode_return": jnp.where(done, ex.ep_return, 0.0),
            "episode_length": jnp.where(done, steps, 0).astype(jnp.float32),
            "label": self.perturber.label(ex.perturb).astype(jnp.float32),
        })
        metrics.update({f"fail/{k}": v.astype(jnp.float32) for k, v in causes.items()})
        nxt = State(pipeline_state=data, obs=obs, reward=reward, done=done.astype(jnp.float32),
                    metrics=metrics,
                    info={"rng": rng, "steps": steps, "truncation": truncated.astype(jnp.float32),
                          "last_obs": obs, "env": ex})

        # 8. auto-reset: finished envs start a new episode (the step count carries over)
        fresh = self.reset(k_reset, ex.step_count)
        pick = lambda r, n: jnp.where(done, r, n)
        return _strong(nxt.replace(
            pipeline_state=jax.tree_util.tree_map(pick, fresh.pipeline_state, data),
            obs=pick(fresh.obs, obs),
            info={**nxt.info, "steps": jnp.where(done, 0, steps),
                  "env": jax.tree_util.tree_map(pick, fresh.info["env"], ex)},
        ))

    def reward_terms(self, qpos, qvel, ref: motion.RefFrame, torque, fb, handle_force=None) -> dict[str, jax.Array]:
        """The unscaled reward terms (rewards.py) of a robot state against a world-frame reference."""
        q, qd, quat = qpos[self.qadr], qvel[self.dadr], qpos[3:7]
        feet = robot.foot_positions(self.spec, q)
        feet_ref = robot.foot_positions(self.spec, ref.joints)
        feet_z = qpos[2] + Q.rotate(quat, feet)[:, 2]
        feet_z_ref = ref.root_pos[2] + Q.rotate(ref.root_quat, feet_ref)[:, 2]
        w_world = Q.rotate(quat, qvel[3:6])  # the free joint's angular velocity is in the body frame
        rc = self.cfg.reward
        return {
            "pose": rewards.pose(q, ref.joints, rc.k_pose),
            "joint_vel": rewards.joint_vel(qd, ref.joint_vel, rc.k_joint_vel),
            "end_effector": rewards.end_effector(feet, feet_ref, feet_z, feet_z_ref, rc.k_end_effector),
            "root_pose": rewards.root_pose(qpos[0:3], quat, ref.root_pos, ref.root_quat, rc.k_root_pose),
            "root_vel": rewards.root_vel(qvel[0:3], w_world, ref.root_lin_vel, ref.root_ang_vel, rc.k_root_vel),
            "force": rewards.force(torque, fb.ref_torque, rc.force_lambda),
            "height": rewards.height(qpos[2], fb.ref_height, rc.height_lambda),
            "follow": rewards.follow(jnp.linalg.norm(jnp.zeros(3) if handle_force is None else handle_force),
                                     rc.follow_scale_n),
            # only the reactive model has a hand with an intended velocity
            "follow_vel": rewards.follow_velocity(qvel[0:2], fb.hand_vel, fb.interval.active & self.perturber.reactive,
                                                  rc.follow_vel_scale_mps),
        }

    def _handle(self, qpos):
        """World position of the harness handle (m)."""
        return qpos[0:3] + Q.rotate(qpos[3:7], jnp.asarray(self.handle_local))

    def _handle_velocity(self, qpos, qvel):
        """World velocity of the handle: v_root + omega x (p_handle - p_root) (m/s)."""
        arm = Q.rotate(qpos[3:7], jnp.asarray(self.handle_local))
        return qvel[0:3] + jnp.cross(Q.rotate(qpos[3:7], qvel[3:6]), arm)

    def _knees(self, q):
        """Knee points (calf body origins) in the trunk frame, (4, 3) m."""
        q = q.reshape(4, 3)
        s = self.spec
        calf = jnp.asarray(s.calf_off)
        lower = jnp.einsum("lij,lj->li", robot._ry(q[:, 1]), calf)
        return jnp.asarray(s.hip_pos) + jnp.einsum("lij,lj->li", robot._rx(q[:, 0]),
                                                   jnp.asarray(s.thigh_off) + lower)


class BatchedEnv:
    """`num_envs` copies vmapped and jitted: reset(key) and step(state, actions).

    `trace_count` moves only while `step` is traced: a retrace guard for loops that must compile
    their step once."""

    def __init__(self, env: GuideDogEnv, num_envs: int):
        self.env = env
        self.num_envs = num_envs
        self.trace_count = 0
        self.reset = jax.jit(self._reset)
        self.step = jax.jit(self._step)

    def _reset(self, key):
        return jax.vmap(self.env.reset)(jax.random.split(key, self.num_envs))

    def _step(self, state, action):
        self.trace_count += 1
        return jax.vmap(self.env.step)(state, action)


def make_env(cfg: EnvConfig = EnvConfig(), num_envs: int = 1, **kw) -> GuideDogEnv:
    return GuideDogEnv(cfg, num_envs=num_envs, **kw)
