"""Rigid-body terms of a serial chain of revolute joints, as compiled kernels: the TCP placement and Jacobian, the
joint-space inertia, gravity, Coriolis and the observer's momentum terms, from one kinematics pass.

Pinocchio computes all of these, and stays the reference they are tested against (tests/test_chain_dynamics.py,
to 1e-12 of their scale on random states). What it cannot do from Python is hand several of them over in one
call: each binding call costs about 0.5-1.5 us here, as much as the algorithm itself for a 7-joint arm, and a step
needs five of them. These kernels run inside the controller's and the estimator's compiled steps instead, so a
step crosses from Python into compiled code once.

The model comes from Pinocchio's own (``chain_array``): joint placements, axes, inertias and armature, read from
the ``pin.Model`` that the rest of the stack uses, so there is one model file. Everything is in the base (world)
frame, as 3-vectors: for joint ``k``, its origin ``o_k`` (on its axis), unit axis ``a_k``, rotation ``R_k``, the
body's centre of mass ``c_k`` and rotational inertia about it ``I_k``.

- inertia (composite bodies): the bodies from ``j`` on, turning about ``a_j`` at unit rate, carry the linear
  momentum ``m_j^c a_j x (c_j^c - o_j)`` and, about their centre ``c_j^c``, ``I_j^c a_j``; their moment about
  ``a_i`` (``i <= j``) is ``M_ij``. Armature adds to the diagonal (as Pinocchio's ``crba``).
- gravity: ``g_i = -a_i . ((c_i^c - o_i) x m_i^c g)``, with ``g`` the model's gravity (``g(q) = dV/dq``).
- Coriolis ``C(q, dq) dq``: Newton-Euler with zero acceleration and no gravity.
- the momentum observer's terms: ``M dq`` is the subtree momentum about each axis, ``p_i = a_i . L_i`` (``L_i``
  the angular momentum of the bodies from ``i`` on about ``o_i``, plus armature); and ``C^T dq = dT/dq`` (for any
  ``C`` with ``Mdot = C + C^T``, as Pinocchio's), which for a revolute joint is
  ``dT/dq_i = (w_i x a_i) . L_i + (v_i x a_i) . P_i`` (``w_i``, ``v_i``: angular velocity of body ``i`` and the
  velocity of the point ``o_i``; ``P_i`` the subtree's linear momentum).
"""

from __future__ import annotations

import math

import numpy as np

from common.jit import jit

#: ``chain`` rows 0..n-1, one per joint: placement in the parent (R row-major 9, p 3), axis index (0 x, 1 y, 2 z),
#: mass, centre of mass in the joint frame (3), rotational inertia about it in the joint frame (row-major 9),
#: armature. Row n: the TCP frame's placement in its joint (R 9, p 3), that joint's index, gravity (3).
C_R, C_P, C_AXIS, C_MASS, C_COM, C_INERTIA, C_ARMATURE = 0, 9, 12, 13, 14, 17, 26
C_FRAME_JOINT, C_GRAVITY = 12, 13
CHAIN_COLS = 27

#: ``kin`` rows 0..n-1 (from ``kinematics``): world rotation (9), origin (3), axis (3), centre of mass (3), inertia
#: about it in world axes (9), composite mass (1), composite centre (3), composite inertia about it (9). Row n: the
#: TCP's rotation (9) and position (3).
K_R, K_O, K_A, K_C, K_I, K_MC, K_CC, K_IC = 0, 9, 12, 15, 18, 27, 28, 31
KIN_COLS = 40

_AXES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}


class UnsupportedChain(ValueError):
    """The model is not a serial chain of revolute joints about their frames' x, y or z axes."""


def chain_array(model, frame_id: int) -> np.ndarray:
    """The chain's numbers from a ``pin.Model`` (every joint revolute about a coordinate axis, each the child of the
    one before) and the TCP frame ``frame_id``; raises ``UnsupportedChain`` naming what does not fit."""
    n = model.nv
    if model.nq != n or model.njoints != n + 1:
        raise UnsupportedChain(f"the model has nq={model.nq}, nv={n} and {model.njoints - 1} joints: "
                               "only a chain of one-degree-of-freedom joints is supported")
    chain = np.zeros((n + 1, CHAIN_COLS))
    for k in range(n):
        joint = model.joints[k + 1]
        kind = joint.shortname()
        if kind not in _AXES:
            raise UnsupportedChain(f"joint {model.names[k + 1]!r} is a {kind}: only revolute joints about x, y or z "
                                   "are supported")
        if model.parents[k + 1] != k:
            raise UnsupportedChain(f"joint {model.names[k + 1]!r} is not the child of the joint before it: "
                                   "only a serial chain is supported")
        placement, inertia = model.jointPlacements[k + 1], model.inertias[k + 1]
        row = chain[k]
        row[C_R:C_R + 9] = placement.rotation.ravel()
        row[C_P:C_P + 3] = placement.translation
        row[C_AXIS] = _AXES[kind]
        row[C_MASS] = inertia.mass
        row[C_COM:C_COM + 3] = inertia.lever
        row[C_INERTIA:C_INERTIA + 9] = inertia.inertia.ravel()
        row[C_ARMATURE] = model.armature[k]
    frame = model.frames[frame_id]
    if not 1 <= frame.parentJoint <= n:
        raise UnsupportedChain(f"frame {frame.name!r} is not on a joint of the chain")
    chain[n, C_R:C_R + 9] = frame.placement.rotation.ravel()
    chain[n, C_P:C_P + 3] = frame.placement.translation
    chain[n, C_FRAME_JOINT] = frame.parentJoint - 1
    chain[n, C_GRAVITY:C_GRAVITY + 3] = model.gravity.linear
    return chain


def kin_array(chain: np.ndarray) -> np.ndarray:
    """A work array for ``kinematics``."""
    return np.zeros((chain.shape[0], KIN_COLS))


@jit
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@jit
def _from_to(kin, i, ci, j, cj):
    """The vector from the point in ``kin[i]`` at column ``ci`` to the one in ``kin[j]`` at ``cj``."""
    return kin[j, cj] - kin[i, ci], kin[j, cj + 1] - kin[i, ci + 1], kin[j, cj + 2] - kin[i, ci + 2]


@jit
def kinematics(chain, q, kin):
    """Every joint's world placement, axis and body inertia, the composite bodies (from each joint to the tip) and
    the TCP's placement, into ``kin`` (layout ``K_*``)."""
    n = chain.shape[0] - 1
    A = np.empty(9)
    RI = np.empty(9)
    parent_R = np.empty(9)
    parent_R[:] = 0.0
    parent_R[0] = parent_R[4] = parent_R[8] = 1.0
    px = py = pz = 0.0
    for k in range(n):
        row = chain[k]
        # A = R_parent R_placement; the origin moves by R_parent p_placement.
        for i in range(3):
            for j in range(3):
                A[3 * i + j] = (parent_R[3 * i] * row[C_R + j] + parent_R[3 * i + 1] * row[C_R + 3 + j]
                                + parent_R[3 * i + 2] * row[C_R + 6 + j])
        ox = px + parent_R[0] * row[C_P] + parent_R[1] * row[C_P + 1] + parent_R[2] * row[C_P + 2]
        oy = py + parent_R[3] * row[C_P] + parent_R[4] * row[C_P + 1] + parent_R[5] * row[C_P + 2]
        oz = pz + parent_R[6] * row[C_P] + parent_R[7] * row[C_P + 1] + parent_R[8] * row[C_P + 2]
        # Then the joint's own rotation about its axis: columns u, v turn, the axis column stays.
        axis = int(row[C_AXIS])
        u, v = (axis + 1) % 3, (axis + 2) % 3
        c, s = math.cos(q[k]), math.sin(q[k])
        out = kin[k]
        for i in range(3):
            au, av = A[3 * i + u], A[3 * i + v]
            out[K_R + 3 * i + u] = c * au + s * av
            out[K_R + 3 * i + v] = c * av - s * au
            out[K_R + 3 * i + axis] = A[3 * i + axis]
            out[K_A + i] = A[3 * i + axis]
        out[K_O], out[K_O + 1], out[K_O + 2] = ox, oy, oz
        R = out[K_R:K_R + 9]
        for i in range(3):
            out[K_C + i] = out[K_O + i] + R[3 * i] * row[C_COM] + R[3 * i + 1] * row[C_COM + 1] + R[3 * i + 2] * row[C_COM + 2]
        # I_world = R I R^T.
        for i in range(3):
            for j in range(3):
                RI[3 * i + j] = (R[3 * i] * row[C_INERTIA + j] + R[3 * i + 1] * row[C_INERTIA + 3 + j]
                                 + R[3 * i + 2] * row[C_INERTIA + 6 + j])
        for i in range(3):
            for j in range(3):
                out[K_I + 3 * i + j] = RI[3 * i] * R[3 * j] + RI[3 * i + 1] * R[3 * j + 1] + RI[3 * i + 2] * R[3 * j + 2]
        parent_R[:] = R
        px, py, pz = ox, oy, oz
    # Composite bodies, from the tip inward: mass, centre, and inertia about that centre (parallel axes).
    for k in range(n - 1, -1, -1):
        out = kin[k]
        m = chain[k, C_MASS]
        if k == n - 1:
            out[K_MC] = m
            for i in range(3):
                out[K_CC + i] = out[K_C + i]
            for i in range(9):
                out[K_IC + i] = out[K_I + i]
            continue
        nxt = kin[k + 1]
        mc = m + nxt[K_MC]
        out[K_MC] = mc
        for i in range(3):
            out[K_CC + i] = (m * out[K_C + i] + nxt[K_MC] * nxt[K_CC + i]) / mc if mc > 0.0 else out[K_C + i]
        d = out[K_C:K_C + 3] - out[K_CC:K_CC + 3]
        e = nxt[K_CC:K_CC + 3] - out[K_CC:K_CC + 3]
        dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        ee = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
        mn = nxt[K_MC]
        for i in range(3):
            for j in range(3):
                shift = m * ((dd if i == j else 0.0) - d[i] * d[j]) + mn * ((ee if i == j else 0.0) - e[i] * e[j])
                out[K_IC + 3 * i + j] = out[K_I + 3 * i + j] + nxt[K_IC + 3 * i + j] + shift
    # The TCP: its joint's placement times the frame's.
    f = chain[n]
    j = int(f[C_FRAME_JOINT])
    R = kin[j, K_R:K_R + 9]
    tcp = kin[n]
    for i in range(3):
        for col in range(3):
            tcp[3 * i + col] = R[3 * i] * f[C_R + col] + R[3 * i + 1] * f[C_R + 3 + col] + R[3 * i + 2] * f[C_R + 6 + col]
        tcp[9 + i] = kin[j, K_O + i] + R[3 * i] * f[C_P] + R[3 * i + 1] * f[C_P + 1] + R[3 * i + 2] * f[C_P + 2]


@jit
def tcp_placement(kin, out):
    """The TCP's placement as a 4 x 4 homogeneous matrix (Pinocchio's ``oMf.homogeneous``) into ``out``."""
    n = kin.shape[0] - 1
    for i in range(3):
        for j in range(3):
            out[i, j] = kin[n, 3 * i + j]
        out[i, 3] = kin[n, 9 + i]
        out[3, i] = 0.0
    out[3, 3] = 1.0


@jit
def tcp_jacobian(chain, kin, J):
    """The TCP's Jacobian in base axes about the TCP (Pinocchio's LOCAL_WORLD_ALIGNED), 6 x n, into ``J``."""
    n = chain.shape[0] - 1
    last = int(chain[n, C_FRAME_JOINT])
    tx, ty, tz = kin[n, 9], kin[n, 10], kin[n, 11]
    for k in range(n):
        if k > last:
            for i in range(6):
                J[i, k] = 0.0
            continue
        a = kin[k, K_A:K_A + 3]
        lx, ly, lz = _cross(a[0], a[1], a[2], tx - kin[k, K_O], ty - kin[k, K_O + 1], tz - kin[k, K_O + 2])
        J[0, k], J[1, k], J[2, k] = lx, ly, lz
        J[3, k], J[4, k], J[5, k] = a[0], a[1], a[2]


@jit
def mass_matrix(chain, kin, M):
    """The joint-space inertia ``M(q)`` (both triangles, armature on the diagonal) into ``M``."""
    n = chain.shape[0] - 1
    for j in range(n):
        kj = kin[j]
        a = kj[K_A:K_A + 3]
        cc = kj[K_CC:K_CC + 3]
        mc = kj[K_MC]
        # Turning the bodies from j on about a_j at unit rate: linear momentum P, angular momentum about cc: Ic a_j.
        rx, ry, rz = cc[0] - kj[K_O], cc[1] - kj[K_O + 1], cc[2] - kj[K_O + 2]
        vx, vy, vz = _cross(a[0], a[1], a[2], rx, ry, rz)
        Px, Py, Pz = mc * vx, mc * vy, mc * vz
        Lx = kj[K_IC] * a[0] + kj[K_IC + 1] * a[1] + kj[K_IC + 2] * a[2]
        Ly = kj[K_IC + 3] * a[0] + kj[K_IC + 4] * a[1] + kj[K_IC + 5] * a[2]
        Lz = kj[K_IC + 6] * a[0] + kj[K_IC + 7] * a[1] + kj[K_IC + 8] * a[2]
        for i in range(j + 1):
            ki = kin[i]
            # Its moment about o_i, along a_i.
            mx, my, mz = _cross(cc[0] - ki[K_O], cc[1] - ki[K_O + 1], cc[2] - ki[K_O + 2], Px, Py, Pz)
            value = ki[K_A] * (Lx + mx) + ki[K_A + 1] * (Ly + my) + ki[K_A + 2] * (Lz + mz)
            M[i, j] = value
            M[j, i] = value
        M[j, j] += chain[j, C_ARMATURE]


@jit
def gravity(chain, kin, g):
    """The generalised gravity ``g(q)`` [N m] (``dV/dq``) into ``g``."""
    n = chain.shape[0] - 1
    gx, gy, gz = chain[n, C_GRAVITY], chain[n, C_GRAVITY + 1], chain[n, C_GRAVITY + 2]
    for i in range(n):
        k = kin[i]
        mc = k[K_MC]
        mx, my, mz = _cross(k[K_CC] - k[K_O], k[K_CC + 1] - k[K_O + 1], k[K_CC + 2] - k[K_O + 2], mc * gx, mc * gy, mc * gz)
        g[i] = -(k[K_A] * mx + k[K_A + 1] * my + k[K_A + 2] * mz)


@jit
def _moment_about_origin(kin, k, moment, vector):
    """``moment`` (of ``vector``, about ``o_{k+1}``) taken about ``o_k`` in place: ``+= (o_{k+1} - o_k) x vector``."""
    d0, d1, d2 = _from_to(kin, k, K_O, k + 1, K_O)
    x0, x1, x2 = _cross(d0, d1, d2, vector[0], vector[1], vector[2])
    moment[0] += x0
    moment[1] += x1
    moment[2] += x2


@jit
def _body_velocities(chain, kin, dq, w, vo, vc):
    """Angular velocity ``w`` of each body, velocity ``vo`` of its joint's origin and ``vc`` of its centre (n x 3)."""
    n = chain.shape[0] - 1
    for k in range(n):
        a = kin[k, K_A:K_A + 3]
        if k == 0:
            for i in range(3):
                vo[k, i] = 0.0
                w[k, i] = a[i] * dq[k]
        else:
            rx, ry, rz = _from_to(kin, k - 1, K_O, k, K_O)
            cx, cy, cz = _cross(w[k - 1, 0], w[k - 1, 1], w[k - 1, 2], rx, ry, rz)
            vo[k, 0], vo[k, 1], vo[k, 2] = vo[k - 1, 0] + cx, vo[k - 1, 1] + cy, vo[k - 1, 2] + cz
            for i in range(3):
                w[k, i] = w[k - 1, i] + a[i] * dq[k]
        cx, cy, cz = _cross(w[k, 0], w[k, 1], w[k, 2], kin[k, K_C] - kin[k, K_O], kin[k, K_C + 1] - kin[k, K_O + 1],
                            kin[k, K_C + 2] - kin[k, K_O + 2])
        vc[k, 0], vc[k, 1], vc[k, 2] = vo[k, 0] + cx, vo[k, 1] + cy, vo[k, 2] + cz


@jit
def coriolis(chain, kin, dq, out):
    """``C(q, dq) dq`` [N m] (Newton-Euler at zero joint acceleration, without gravity) into ``out``."""
    n = chain.shape[0] - 1
    w = np.empty((n, 3))
    vo = np.empty((n, 3))
    vc = np.empty((n, 3))
    _body_velocities(chain, kin, dq, w, vo, vc)
    alpha = np.zeros(3)  # angular acceleration of the body before
    acc_o = np.zeros(3)  # acceleration of the joint origin
    F = np.empty((n, 3))  # each body's inertial force and moment about its centre
    N = np.empty((n, 3))
    for k in range(n):
        a = kin[k, K_A:K_A + 3]
        if k > 0:
            # o_k is fixed in body k - 1: a = a_prev + alpha x r + w x (w x r).
            r0, r1, r2 = _from_to(kin, k - 1, K_O, k, K_O)
            wp0, wp1, wp2 = w[k - 1, 0], w[k - 1, 1], w[k - 1, 2]
            t0, t1, t2 = _cross(alpha[0], alpha[1], alpha[2], r0, r1, r2)
            u0, u1, u2 = _cross(wp0, wp1, wp2, r0, r1, r2)
            s0, s1, s2 = _cross(wp0, wp1, wp2, u0, u1, u2)
            acc_o[0] += t0 + s0
            acc_o[1] += t1 + s1
            acc_o[2] += t2 + s2
            # The axis turns with body k - 1: alpha_k = alpha_{k-1} + (w_{k-1} x a_k) dq_k.
            x0, x1, x2 = _cross(wp0, wp1, wp2, a[0], a[1], a[2])
            alpha[0] += x0 * dq[k]
            alpha[1] += x1 * dq[k]
            alpha[2] += x2 * dq[k]
        wk0, wk1, wk2 = w[k, 0], w[k, 1], w[k, 2]
        r0, r1, r2 = _from_to(kin, k, K_O, k, K_C)
        t0, t1, t2 = _cross(alpha[0], alpha[1], alpha[2], r0, r1, r2)
        u0, u1, u2 = _cross(wk0, wk1, wk2, r0, r1, r2)
        s0, s1, s2 = _cross(wk0, wk1, wk2, u0, u1, u2)
        m = chain[k, C_MASS]
        F[k, 0], F[k, 1], F[k, 2] = m * (acc_o[0] + t0 + s0), m * (acc_o[1] + t1 + s1), m * (acc_o[2] + t2 + s2)
        inertia = kin[k, K_I:K_I + 9]
        Iw0 = inertia[0] * wk0 + inertia[1] * wk1 + inertia[2] * wk2
        Iw1 = inertia[3] * wk0 + inertia[4] * wk1 + inertia[5] * wk2
        Iw2 = inertia[6] * wk0 + inertia[7] * wk1 + inertia[8] * wk2
        g0, g1, g2 = _cross(wk0, wk1, wk2, Iw0, Iw1, Iw2)
        N[k, 0] = inertia[0] * alpha[0] + inertia[1] * alpha[1] + inertia[2] * alpha[2] + g0
        N[k, 1] = inertia[3] * alpha[0] + inertia[4] * alpha[1] + inertia[5] * alpha[2] + g1
        N[k, 2] = inertia[6] * alpha[0] + inertia[7] * alpha[1] + inertia[8] * alpha[2] + g2
    # Inward: the force and the moment about o_k that the bodies from k on need; the joint takes the moment's
    # part along its axis.
    f = np.zeros(3)
    nm = np.zeros(3)
    for k in range(n - 1, -1, -1):
        if k < n - 1:
            _moment_about_origin(kin, k, nm, f)
        r0, r1, r2 = _from_to(kin, k, K_O, k, K_C)
        x0, x1, x2 = _cross(r0, r1, r2, F[k, 0], F[k, 1], F[k, 2])
        nm[0] += N[k, 0] + x0
        nm[1] += N[k, 1] + x1
        nm[2] += N[k, 2] + x2
        for i in range(3):
            f[i] += F[k, i]
        out[k] = kin[k, K_A] * nm[0] + kin[k, K_A + 1] * nm[1] + kin[k, K_A + 2] * nm[2]


@jit
def momentum_terms(chain, kin, dq, momentum, ctdq):
    """The momentum observer's terms: ``M(q) dq`` (with armature) into ``momentum`` and ``C(q, dq)^T dq`` into
    ``ctdq`` (see the module docstring)."""
    n = chain.shape[0] - 1
    w = np.empty((n, 3))
    vo = np.empty((n, 3))
    vc = np.empty((n, 3))
    _body_velocities(chain, kin, dq, w, vo, vc)
    P = np.zeros(3)  # linear momentum of the bodies from k on
    L = np.zeros(3)  # their angular momentum about o_k
    for k in range(n - 1, -1, -1):
        if k < n - 1:
            _moment_about_origin(kin, k, L, P)
        m = chain[k, C_MASS]
        p0, p1, p2 = m * vc[k, 0], m * vc[k, 1], m * vc[k, 2]
        inertia = kin[k, K_I:K_I + 9]
        wk0, wk1, wk2 = w[k, 0], w[k, 1], w[k, 2]
        r0, r1, r2 = _from_to(kin, k, K_O, k, K_C)
        x0, x1, x2 = _cross(r0, r1, r2, p0, p1, p2)
        L[0] += inertia[0] * wk0 + inertia[1] * wk1 + inertia[2] * wk2 + x0
        L[1] += inertia[3] * wk0 + inertia[4] * wk1 + inertia[5] * wk2 + x1
        L[2] += inertia[6] * wk0 + inertia[7] * wk1 + inertia[8] * wk2 + x2
        P[0] += p0
        P[1] += p1
        P[2] += p2
        a0, a1, a2 = kin[k, K_A], kin[k, K_A + 1], kin[k, K_A + 2]
        momentum[k] = a0 * L[0] + a1 * L[1] + a2 * L[2] + chain[k, C_ARMATURE] * dq[k]
        e0, e1, e2 = _cross(wk0, wk1, wk2, a0, a1, a2)
        f0, f1, f2 = _cross(vo[k, 0], vo[k, 1], vo[k, 2], a0, a1, a2)
        ctdq[k] = e0 * L[0] + e1 * L[1] + e2 * L[2] + f0 * P[0] + f1 * P[1] + f2 * P[2]
