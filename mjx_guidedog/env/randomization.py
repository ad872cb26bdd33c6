"""Domain randomisation (REFERENCE §7): per-episode draws kept in the env state, applied per env.

Drawn once per episode at reset (uniform): mass ratio (one for the trunk, one for all leg bodies),
inertia ratio (same split), motor strength per motor, observation latency (s), foot friction.
Written for one env; vmapped by the environment.

MJX has no mj_setConst: after a mass change the model's derived constants are stale. MJX recomputes
the composite inertia and COMs from body_mass / body_inertia every step; what stays stale are
`body_subtreemass` (recomputed here, a fixed tree sum) and the constraint solver's
`body_invweight0` / `dof_invweight0` (inverse inertia at the reference pose, which set how soft the
contacts are). We scale those by the inverse of the draw's total-mass ratio, their first-order change,
so a heavier robot gets proportionally stiffer contacts as mj_setConst would give.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from ..robot import RobotSpec
from .config import RandomizationConfig


@flax.struct.dataclass
class DRParams:
    body_mass: jax.Array  # (nbody,) kg
    body_inertia: jax.Array  # (nbody, 3) kg m^2
    body_subtreemass: jax.Array  # (nbody,)
    body_invweight0: jax.Array  # (nbody, 2)
    dof_invweight0: jax.Array  # (nv,)
    geom_friction: jax.Array  # (ngeom, 3)
    motor_strength: jax.Array  # (12,) ratio
    latency: jax.Array  # () s
    # the raw draws, for logging and tests
    trunk_mass_ratio: jax.Array
    leg_mass_ratio: jax.Array
    foot_friction: jax.Array  # (4,)


class Randomizer:
    """Holds the nominal model arrays; `sample(key)` draws DRParams (identity if disabled)."""

    def __init__(self, model: mujoco.MjModel, spec: RobotSpec, cfg: RandomizationConfig, latency: float):
        self.cfg = cfg
        self.nominal_latency = float(latency)
        self.mass = np.asarray(model.body_mass, np.float32)
        self.inertia = np.asarray(model.body_inertia, np.float32)
        self.invweight = np.asarray(model.body_invweight0, np.float32)
        self.dof_invweight = np.asarray(model.dof_invweight0, np.float32)
        self.friction = np.asarray(model.geom_friction, np.float32)
        self.parent = np.asarray(model.body_parentid)
        self.trunk = np.zeros(model.nbody, bool)
        self.trunk[spec.trunk_body] = True
        self.legs = np.zeros(model.nbody, bool)
        self.legs[spec.leg_bodies] = True
        self.foot_geoms = np.asarray(spec.foot_geoms)
        self.robot_bodies = self.trunk | self.legs | (np.arange(model.nbody) == spec.harness_body)
        # subtree membership matrix: sub[i, j] = body j is in the subtree of body i
        n = model.nbody
        sub = np.eye(n, dtype=np.float32)
        for j in range(n - 1, 0, -1):
            sub[self.parent[j]] += sub[j]
        self.subtree = sub

    def nominal(self) -> DRParams:
        return self._build(1.0, 1.0, 1.0, 1.0, jnp.ones(12), jnp.asarray(self.nominal_latency),
                           jnp.asarray(self.friction[self.foot_geoms, 0]))

    def sample(self, key: jax.Array) -> DRParams:
        if not self.cfg.enabled:
            return self.nominal()
        c = self.cfg
        k = jax.random.split(key, 7)
        u = lambda kk, r, shape=(): jax.random.uniform(kk, shape, minval=r[0], maxval=r[1])
        return self._build(u(k[0], c.trunk_mass), u(k[1], c.leg_mass), u(k[2], c.trunk_inertia),
                           u(k[3], c.leg_inertia), u(k[4], c.motor_strength, (12,)),
                           u(k[5], c.latency), u(k[6], c.foot_friction, (4,)))

    def _build(self, trunk_m, leg_m, trunk_i, leg_i, strength, latency, foot_mu) -> DRParams:
        trunk, legs = jnp.asarray(self.trunk), jnp.asarray(self.legs)
        m_ratio = jnp.where(trunk, trunk_m, jnp.where(legs, leg_m, 1.0))
        i_ratio = jnp.where(trunk, trunk_i, jnp.where(legs, leg_i, 1.0))
        mass = jnp.asarray(self.mass) * m_ratio
        robot = jnp.asarray(self.robot_bodies)
        total_ratio = jnp.sum(jnp.where(robot, mass, 0.0)) / np.sum(self.mass[self.robot_bodies])
        friction = jnp.asarray(self.friction).at[self.foot_geoms, 0].set(foot_mu)
        return DRParams(
            body_mass=mass,
            body_inertia=jnp.asarray(self.inertia) * i_ratio[:, None],
            body_subtreemass=jnp.asarray(self.subtree) @ mass,
            body_invweight0=jnp.asarray(self.invweight) / total_ratio,
            dof_invweight0=jnp.asarray(self.dof_invweight) / total_ratio,
            geom_friction=friction,
            motor_strength=jnp.asarray(strength, jnp.float32),
            latency=jnp.asarray(latency, jnp.float32),
            trunk_mass_ratio=jnp.asarray(trunk_m, jnp.float32),
            leg_mass_ratio=jnp.asarray(leg_m, jnp.float32),
            foot_friction=jnp.asarray(foot_mu, jnp.float32),
        )


def apply(mx, p: DRParams):
    """The MJX model with this env's randomised fields (inside vmap: a per-env model)."""
    return mx.replace(body_mass=p.body_mass, body_inertia=p.body_inertia,
                      body_subtreemass=p.body_subtreemass, body_invweight0=p.body_invweight0,
                      dof_invweight0=p.dof_invweight0, geom_friction=p.geom_friction)
