"""The impedance law at its compute floor: Pinocchio for the model terms, one compiled kernel for the rest.

``FastImpedanceLaw.compute`` takes the same arguments and returns the same ``LawOutput`` as the reference
``ImpedanceLaw.compute`` (``services/controller/law.py``), equal to it to rounding (tests/test_fast_law.py).
Per call it makes only the Pinocchio calls the options need (Jacobian, ``M^-1``, ``g``, ``C dq``) and
one kernel call (``services/controller/kernel.py``) that writes into a preallocated buffer.

A compiled path must never silently differ: at construction the kernel is checked against the reference
on fixed states covering every option, and a mismatch raises ``KernelMismatch``. Without numba the law
falls back to the reference formulation and logs a warning once.
"""

from __future__ import annotations

import logging

import numpy as np
import pinocchio as pin

from services.controller import kernel
from services.controller.law import Gains, ImpedanceLaw, LawOutput

log = logging.getLogger(__name__)

#: Largest difference to the reference accepted by the construction check, relative to the torque's scale.
SELF_CHECK_RTOL = 1e-9


class KernelMismatch(RuntimeError):
    """The compiled law does not reproduce the reference formulation."""


class FastImpedanceLaw(ImpedanceLaw):
    """``ImpedanceLaw`` with ``compute`` done by the compiled kernel (or, without numba, by the reference)."""

    def __init__(self, model: pin.Model, *, self_check: bool = True) -> None:
        super().__init__(model)
        self.compiled = kernel.COMPILED
        if not self.compiled:
            log.warning("numba is not installed: the controller runs the reference impedance law (about 10x slower)")
        self._out = np.empty(kernel.OUT_SIZE)
        self._scalars = np.empty(kernel.N_SCALARS)
        self._scalars[kernel.SCALAR_EPS] = self.SINGULAR_EPS
        self._zero6 = np.zeros(6)
        self._zero_nv = np.zeros(self.nv)
        self._zero_nn = np.zeros((self.nv, self.nv))
        # The same arm without gravity: its nonlinear effects are C(q, dq) dq alone, one recursion instead of
        # two (C dq + g, then g) for the Coriolis compensation.
        self._model_no_gravity = model.copy()
        self._model_no_gravity.gravity.linear = np.zeros(3)
        self._data_no_gravity = self._model_no_gravity.createData()
        if self.compiled and self_check:
            self.check_against_reference()
            kernel.warm_up()

    def compute(
        self,
        q: np.ndarray,
        dq: np.ndarray,
        position_ref_base_m: np.ndarray,
        quat_ref_base_wxyz: np.ndarray,
        twist_ref_base: np.ndarray | None,
        wrench_cmd_base: np.ndarray,
        q_nullspace_rad: np.ndarray,
        gains: Gains,
    ) -> LawOutput:
        if not self.compiled:
            return super().compute(q, dq, position_ref_base_m, quat_ref_base_wxyz, twist_ref_base, wrench_cmd_base,
                                   q_nullspace_rad, gains)
        inertia = gains.damping_design == "inertia"
        dynamic = gains.nullspace_projector == "dynamic"
        J, Minv, coriolis_nm, g, oMf = self.model_terms(q, dq, inertia or dynamic, gains.coriolis, gains.gravity)
        s = self._scalars
        s[kernel.SCALAR_KN] = gains.stiffness_nullspace
        s[kernel.SCALAR_ZN] = gains.damping_factor_nullspace
        s[kernel.SCALAR_DN_MIN] = gains.damping_nullspace_min
        s[kernel.SCALAR_CLAMP_T] = gains.error_clamp_translational_m
        s[kernel.SCALAR_CLAMP_R] = gains.error_clamp_rotational_rad
        has_twist = twist_ref_base is not None
        kernel.impedance_torque(
            J, Minv, coriolis_nm, oMf.translation, oMf.rotation, q, dq,
            position_ref_base_m, quat_ref_base_wxyz, twist_ref_base if has_twist else self._zero6, wrench_cmd_base,
            q_nullspace_rad, gains.stiffness, gains.damping_factor, s, inertia, dynamic, gains.coriolis, has_twist,
            self._out,
        )
        out = self._out.copy()  # the caller keeps the output: fresh arrays, the buffer is reused next call
        return LawOutput(
            out[0:7], out[7:10], out[10:14], out[14:20], out[20:26], out[26:32], g if gains.gravity else None,
            out[32:38],
        )

    def model_terms(self, q: np.ndarray, dq: np.ndarray, need_minv: bool, need_coriolis: bool, need_g: bool):
        """Pinocchio's terms for one step, each only when asked: ``(J, M^-1, C dq, g, oMf)``, zeros for those not
        asked (``J`` in LOCAL_WORLD_ALIGNED; ``M^-1`` with only its upper triangle filled)."""
        model, data = self.model, self.data
        if need_minv:
            # computeMinverse fills the joint placements and Jacobians as computeJointJacobians does (bit for
            # bit: tests/test_fast_law.py), so that second pass over the chain is left out.
            Minv = pin.computeMinverse(model, data, q)
        else:
            Minv = self._zero_nn
            pin.computeJointJacobians(model, data, q)
        oMf = pin.updateFramePlacement(model, data, self.frame_id)  # returns the TCP placement: no oMf lookup
        J = pin.getFrameJacobian(model, data, self.frame_id, pin.LOCAL_WORLD_ALIGNED)
        # g is copied: the caller may keep it, and Pinocchio reuses its buffer.
        g = pin.computeGeneralizedGravity(model, data, q).copy() if need_g else self._zero_nv
        coriolis_nm = (pin.nonLinearEffects(self._model_no_gravity, self._data_no_gravity, q, dq) if need_coriolis
                       else self._zero_nv)
        return J, Minv, coriolis_nm, g, oMf

    # -- the construction check -------------------------------------------------------------------

    def check_against_reference(self) -> float:
        """Compare with the reference on fixed states for every option; raise ``KernelMismatch`` if they differ.

        Returns the largest relative difference seen."""
        reference = ImpedanceLaw(self.model)
        rng = np.random.default_rng(20260)
        worst = 0.0
        for design in ("inertia", "unit_mass"):
            for projector in ("dynamic", "static"):
                for coriolis, gravity in ((True, False), (False, True)):
                    q = rng.uniform(-1.5, 1.5, self.nv)
                    dq = rng.uniform(-1.0, 1.0, self.nv)
                    position, quat = reference.tcp_pose(q + rng.uniform(-0.1, 0.1, self.nv))
                    gains = Gains(np.array([500.0, 400.0, 300.0, 50.0, 40.0, 30.0]), np.full(6, 0.8), 10.0, 0.9, 2.0,
                                  design, projector, coriolis, gravity, 0.1, 0.5)
                    args = (q, dq, position, quat, rng.uniform(-0.1, 0.1, 6), rng.uniform(-5.0, 5.0, 6),
                            q + 0.1, gains)
                    fast, ref = self.compute(*args), reference.compute(*args)
                    scale = 1.0 + float(np.max(np.abs(ref.tau_nm)))
                    diff = float(np.max(np.abs(fast.tau_nm - ref.tau_nm))) / scale
                    worst = max(worst, diff)
                    if not diff <= SELF_CHECK_RTOL:
                        raise KernelMismatch(
                            f"compiled impedance law differs from the reference by {diff:.3g} (relative) with "
                            f"damping_design={design}, nullspace_projector={projector}, coriolis={coriolis}, "
                            f"gravity={gravity}: refusing to control with it")
        return worst
