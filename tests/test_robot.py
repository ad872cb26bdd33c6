"""The A1 + harness MJCF and the robot module: loading, masses, ids by name, FK/IK, standing."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_guidedog import paths, robot
from mjx_guidedog.errors import GuidedogInputError


def test_loads_in_c_and_mjx(robot_model):
    m, spec = robot_model
    assert m.nu == 12 and m.nq == 19 and m.nv == 18
    mx = mjx.put_model(m)
    assert mx.nbody == m.nbody
    # the robot file alone (no floor) also compiles
    m2 = robot.load_model(paths.robot_xml())
    assert m2.nbody == m.nbody


def test_mass_and_harness(robot_model):
    m, spec = robot_model
    assert abs(spec.robot_mass - 12.45) <= 0.15
    assert spec.harness_mass > 0.2
    assert abs(m.body_subtreemass[spec.trunk_body] - spec.robot_mass - spec.harness_mass) < 1e-9
    # the handle site belongs to the harness body, welded to the trunk (no joint of its own)
    assert m.site_bodyid[spec.handle_site] == spec.harness_body
    assert m.body_jntnum[spec.harness_body] == 0 and m.body_parentid[spec.harness_body] == spec.trunk_body


def test_feet_only_floor_contacts(robot_model):
    m, spec = robot_model
    floor = spec.floor_geom
    can = lambda g: (m.geom_contype[g] & m.geom_conaffinity[floor]) or (m.geom_contype[floor] & m.geom_conaffinity[g])
    colliding = {g for g in range(m.ngeom) if g != floor and can(g)}
    assert colliding == set(spec.foot_geoms.tolist())
    assert all(m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE and abs(m.geom_size[g, 0] - 0.02) < 1e-12
               for g in spec.foot_geoms)
    # robot geoms never collide with each other
    robot_geoms = [g for g in range(m.ngeom) if g != floor]
    assert not any((m.geom_contype[a] & m.geom_conaffinity[b]) for a in robot_geoms for b in robot_geoms)


def test_ids_by_name_and_limits(robot_model):
    m, spec = robot_model
    for i, name in enumerate(robot.JOINT_NAMES):
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert spec.qpos_adr[i] == m.jnt_qposadr[j]
        assert m.actuator_trnid[spec.actuator_ids[i], 0] == j
    np.testing.assert_allclose(spec.lower[:3], [-0.802851, -1.047198, -2.696534])
    np.testing.assert_allclose(spec.upper[:3], [0.802851, 4.188790, -0.916298])
    # action box = upper limit - default pose (REFERENCE §2)
    np.testing.assert_allclose(robot.ACTION_BOX, spec.upper - robot.DEFAULT_POSE, atol=1e-6)


def test_renamed_joint_is_a_clear_error(tmp_path):
    src = paths.robot_xml().read_text().replace("FL_calf_joint", "FL_knee")
    (tmp_path / "a1.xml").write_text(src)
    m = robot.load_model(tmp_path / "a1.xml")
    with pytest.raises(GuidedogInputError, match="no joint named 'FL_calf_joint'"):
        robot.robot_spec(m, tmp_path / "a1.xml")


def test_bad_mjcf_files(tmp_path):
    with pytest.raises(GuidedogInputError, match="not found"):
        robot.load_model(tmp_path / "missing.xml")
    (tmp_path / "bad.xml").write_text("<mujoco><worldbody><geom type='sphere' size='x'/></worldbody></mujoco>")
    with pytest.raises(GuidedogInputError, match="bad.xml"):
        robot.load_model(tmp_path / "bad.xml")


def test_fk_matches_mujoco_sites(robot_model):
    m, spec = robot_model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    qs = rng.uniform(spec.lower, spec.upper, size=(64, 12))
    fk = np.asarray(robot.foot_positions(spec, qs))  # batched over leading dims
    for q, f in zip(qs, fk):
        d.qpos[:] = m.key_qpos[0]
        d.qpos[3:7] = rng.normal(size=4)
        d.qpos[3:7] /= np.linalg.norm(d.qpos[3:7])
        d.qpos[spec.qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        R = d.xmat[spec.trunk_body].reshape(3, 3)
        sites = (d.site_xpos[spec.foot_sites] - d.xpos[spec.trunk_body]) @ R
        np.testing.assert_allclose(f, sites, atol=1e-4)


def test_ik_inverts_fk_for_feet_below_the_hip(robot_model):
    _, spec = robot_model
    rng = np.random.default_rng(1)
    q = np.tile(robot.DEFAULT_POSE, (200, 1)) + rng.uniform(-1, 1, (200, 12)) * np.tile([0.3, 0.6, 0.5], 4)
    feet = np.asarray(robot.foot_positions(spec, q), np.float64)
    np.testing.assert_allclose(robot.leg_ik(spec, feet), q, atol=1e-5)
    with pytest.raises(ValueError):
        robot.leg_ik(spec, feet * 5)


def _pd(spec, q, qd):
    return np.clip(robot.KP * (robot.DEFAULT_POSE - q) - robot.KD * qd, -robot.TORQUE_LIMIT, robot.TORQUE_LIMIT)


def test_stands_10s_in_c_mujoco_and_mjx(robot_model):
    """PD to the default pose for 10 s: the trunk height stays at the FK height of the joint angles
    it settles at (feet on the ground), in C MuJoCo and in MJX, which agree with each other.

    Against the default pose's FK height (0.2686 m) the trunk sits 1.08 cm lower: Kp = 100 N m/rad
    lets the knees sag 0.045-0.056 rad under the robot's weight (a real PD effect, bounded here)."""
    m, spec = robot_model
    d = mujoco.MjData(m)
    d.qpos[:] = m.key_qpos[0]
    mujoco.mj_forward(m, d)
    n = int(round(10.0 / m.opt.timestep))
    z_c = np.empty(n)
    for i in range(n):
        d.ctrl[spec.actuator_ids] = _pd(spec, d.qpos[spec.qpos_adr], d.qvel[spec.dof_adr])
        mujoco.mj_step(m, d)
        z_c[i] = d.qpos[2]
        if i == int(1.0 / m.opt.timestep):
            feet1 = d.site_xpos[spec.foot_sites, :2].copy()  # after the initial settling
    q_c = d.qpos[spec.qpos_adr].copy()
    feet = np.asarray(robot.foot_positions(spec, q_c))
    R = d.xmat[spec.trunk_body].reshape(3, 3)
    h_fk = -(feet @ R.T)[:, 2].mean() + robot.FOOT_RADIUS
    settled = z_c[int(1.0 / m.opt.timestep):]
    assert np.all(np.abs(settled - h_fk) < 0.01), (settled.min(), settled.max(), h_fk)
    assert abs(z_c[-1] - spec.standing_height) < 0.0115  # PD sag, see docstring
    assert np.abs(d.site_xpos[spec.foot_sites, :2] - feet1).max() < 0.002  # no creep over 9 s

    mx = mjx.put_model(m)
    qa, da, aid = (jnp.asarray(a) for a in (spec.qpos_adr, spec.dof_adr, spec.actuator_ids))
    kp, kd, q0 = (jnp.asarray(a, jnp.float32) for a in (robot.KP, robot.KD, robot.DEFAULT_POSE))

    def sub(dx, _):
        tau = jnp.clip(kp * (q0 - dx.qpos[qa]) - kd * dx.qvel[da], -robot.TORQUE_LIMIT, robot.TORQUE_LIMIT)
        dx = mjx.step(mx, dx.replace(ctrl=dx.ctrl.at[aid].set(tau)))
        return dx, dx.qpos[2]

    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(m.key_qpos[0], jnp.float32))
    _, z_mjx = jax.jit(lambda dx: jax.lax.scan(sub, dx, None, length=n))(dx)
    z_mjx = np.asarray(z_mjx)
    assert np.all(np.abs(z_mjx[int(1.0 / m.opt.timestep):] - h_fk) < 0.01)
    assert abs(z_mjx[-1] - z_c[-1]) < 1e-3
