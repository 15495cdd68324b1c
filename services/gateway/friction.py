"""Joint friction of the simulated robot: Coulomb, viscous and stiction (Stribeck) terms per joint.

MuJoCo expresses dry friction as a per-dof ``frictionloss`` constraint (it holds a joint at rest until the applied
torque exceeds the loss, and opposes motion with that level) and viscous friction as ``damping``, both solved
implicitly, so they are stable at any step size. It has no stiction above the Coulomb level, so this module lowers
the loss from the breakaway torque ``s`` at rest to the Coulomb torque ``c`` in motion, each physics step:

    loss(dq) = c + (s - c) exp(-(dq / v_s)^2),     tau_f = -loss(dq) sign(dq) - v dq

The friction torques act inside the plant (``qfrc_constraint``, ``qfrc_passive``): the measured joint torques do not
contain them, so the momentum observer sees them as external torque, as the real robot's estimate would.
"""

from __future__ import annotations

import mujoco
import numpy as np

from common.config import JointFrictionConfig


class JointFriction:
    def __init__(self, config: JointFrictionConfig, model: mujoco.MjModel, dof_adr: np.ndarray) -> None:
        self.model, self.dof_adr = model, np.asarray(dof_adr)
        self.coulomb_nm = np.asarray(config.coulomb_nm, dtype=float)
        self.excess_nm = np.asarray(config.stiction_nm, dtype=float) - self.coulomb_nm
        self.v_stribeck_rad_s = float(config.stribeck_velocity_rad_s)
        model.dof_damping[self.dof_adr] += np.asarray(config.viscous_nm_s_rad, dtype=float)
        self.update(np.zeros(len(self.dof_adr)))

    def loss_nm(self, dq_rad_s: np.ndarray) -> np.ndarray:
        """The dry-friction level [N m] per joint at joint speeds ``dq_rad_s`` [rad/s]."""
        return self.coulomb_nm + self.excess_nm * np.exp(-np.square(np.asarray(dq_rad_s) / self.v_stribeck_rad_s))

    def update(self, dq_rad_s: np.ndarray) -> None:
        """Set the loss for the next physics step from the current joint speeds."""
        self.model.dof_frictionloss[self.dof_adr] = self.loss_nm(dq_rad_s)


def joint_friction(config: JointFrictionConfig, model: mujoco.MjModel, dof_adr: np.ndarray) -> JointFriction | None:
    """The friction model when ``config.enabled``, else None (and the model untouched)."""
    return JointFriction(config, model, dof_adr) if config.enabled else None
