"""The terms of the control law that depend only on the desired trajectory, computed before
the loop starts (the point of DCAL: paper section 2.2, eq. 51-52).

One row per trajectory sample, contiguous so the 10 kHz step reads one cache-friendly row:

    q_d (4) | q_d_dot (4) | feed-forward M_TA q_d_ddot + Gamma_c,d (4) | Yu (4 x 2) | R (4 x 4) | X_d (3)

- Yu(q_d, X_d_ddot) = Jm^{T+} [[x_dd, 0], [y_dd, 0], [0, a_dd]] (eq. 49) on the desired pose;
- R = Jm Jm^+ on the desired pose (eq. 37): the projection depends on the pose only, and
  the desired pose is known in advance, so it is precomputed as the rest;
- Gamma_c,d: a friction feed-forward on q_d_dot (zero unless the configuration sets it).

Why these and not others: docs/control-law.md, section 7.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from dualv import lumped_model as lm

D_QD = 0
D_QD_DOT = 4
D_FF = 8
D_YU = 12  # Yu[i, j] at D_YU + 2 i + j
D_R = 20  # R[i, j] at D_R + 4 i + j
D_POSE = 36
D_SIZE = 39


@njit(cache=True)
def _fill(jm, pose, pose_ddot, q, q_dot, q_ddot, m_ta, comp_c, comp_v, comp_s, out):
    inv_normal = np.empty((3, 3))
    jm_tp = np.empty((4, 3))
    r = np.empty((4, 4))
    yu = np.empty((4, 2))
    for n in range(jm.shape[0]):
        lm.pseudo_inverse_transpose(jm[n], inv_normal, jm_tp)
        lm.projection(jm[n], jm_tp, r)
        lm.regressor(jm_tp, pose_ddot[n], yu)
        row = out[n]
        for i in range(4):
            row[D_QD + i] = q[n, i]
            row[D_QD_DOT + i] = q_dot[n, i]
            friction = comp_c * math.tanh(q_dot[n, i] / comp_s) + comp_v * q_dot[n, i]
            row[D_FF + i] = m_ta * q_ddot[n, i] + friction
            row[D_YU + 2 * i] = yu[i, 0]
            row[D_YU + 2 * i + 1] = yu[i, 1]
            for j in range(4):
                row[D_R + 4 * i + j] = r[i, j]
        for j in range(3):
            row[D_POSE + j] = pose[n, j]


def build_desired_terms(desc, config, trajectory) -> np.ndarray:
    """The (rows x D_SIZE) table of desired-trajectory terms for ``trajectory``: the
    feed-forward M_TA q_d_ddot + Gamma_c,d (eq. 51), Yu (eq. 49) and R (eq. 37) of each row."""
    rows = trajectory.q.shape[0]
    out = np.empty((rows, D_SIZE))
    _fill(
        trajectory.jm,
        trajectory.pose,
        trajectory.pose_ddot,
        trajectory.q,
        trajectory.q_dot,
        trajectory.q_ddot,
        desc.lumped_m_ta(),
        config.compensation_coulomb,
        config.compensation_viscous,
        config.compensation_smoothing_velocity,
        out,
    )
    return out
