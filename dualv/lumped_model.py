"""The controller's model of the Dual-V (paper eq. 39-40, 48-49) and the projection (eq. 37-38).

The lumped model the paper's controller uses:

    Jm^{T+} M_TP X_ddot + M_TA q_ddot + Gamma_c = Gamma                          (eq. 39)

with M_TA = diag(m_ta) the cranks, counter-masses, rotors and half of each coupler at the
elbow, M_TP = diag(m_tp, m_tp, I_tp) the platform with the other halves of the couplers
(values in :class:`dualv.description.RobotDescription`). Only the platform parameters
theta_u = [m_tp, I_tp] are unknown; the platform term is linear in them (eq. 48-49):

    Jm^{T+} M_TP X_ddot = Yu(q, X_ddot) theta_u,   Yu = Jm^{T+} [[x_dd, 0], [y_dd, 0], [0, a_dd]]

Internal forces are joint torques in the null space of Jm^T (they do no work on the
platform: Jm^T Gamma = 0). With Jm^+ = (Jm^T Jm)^-1 Jm^T the projector onto that null space
is N = I - Jm Jm^+, so the projection that removes them is R = I - N = Jm Jm^+ (eq. 37);
the command applied is Gamma* = R Gamma_input (eq. 38). Jm^{T+} = (Jm^+)^T = Jm (Jm^T Jm)^-1.
"""

from __future__ import annotations

from numba import njit


@njit(cache=True)
def _inverse_normal(jm, inv):
    """inv = (Jm^T Jm)^-1 (3 x 3, symmetric). Returns the determinant of Jm^T Jm."""
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    for i in range(jm.shape[0]):
        a00 += jm[i, 0] * jm[i, 0]
        a01 += jm[i, 0] * jm[i, 1]
        a02 += jm[i, 0] * jm[i, 2]
        a11 += jm[i, 1] * jm[i, 1]
        a12 += jm[i, 1] * jm[i, 2]
        a22 += jm[i, 2] * jm[i, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    k = 1.0 / det
    inv[0, 0] = c00 * k
    inv[0, 1] = c01 * k
    inv[0, 2] = c02 * k
    inv[1, 0] = c01 * k
    inv[1, 1] = c11 * k
    inv[1, 2] = c12 * k
    inv[2, 0] = c02 * k
    inv[2, 1] = c12 * k
    inv[2, 2] = c22 * k
    return det


@njit(cache=True)
def pseudo_inverse_transpose(jm, inv_normal, out):
    """Jm^{T+} = Jm (Jm^T Jm)^-1 (4 x 3) into ``out``; ``inv_normal`` is 3 x 3 scratch."""
    _inverse_normal(jm, inv_normal)
    for i in range(jm.shape[0]):
        for j in range(3):
            out[i, j] = jm[i, 0] * inv_normal[0, j] + jm[i, 1] * inv_normal[1, j] + jm[i, 2] * inv_normal[2, j]


@njit(cache=True)
def projection(jm, jm_tp, out):
    """R = Jm Jm^+ = Jm^{T+} Jm^T (4 x 4, eq. 37) into ``out`` from Jm and Jm^{T+}."""
    n = jm.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = jm_tp[i, 0] * jm[j, 0] + jm_tp[i, 1] * jm[j, 1] + jm_tp[i, 2] * jm[j, 2]


@njit(cache=True)
def regressor(jm_tp, pose_ddot, out):
    """Yu = Jm^{T+} [[x_dd, 0], [y_dd, 0], [0, a_dd]] (4 x 2, eq. 49) into ``out``."""
    for i in range(jm_tp.shape[0]):
        out[i, 0] = jm_tp[i, 0] * pose_ddot[0] + jm_tp[i, 1] * pose_ddot[1]
        out[i, 1] = jm_tp[i, 2] * pose_ddot[2]
