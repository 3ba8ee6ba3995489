"""How far the controller's lumped model is from the emulated robot: the platform parameters
[m_tp, I_tp] that make the lumped model (eq. 39) reproduce the full rigid-body model best along
a trajectory.

The lumped model says the Cartesian force the actuators must deliver is

    Jm^T Gamma = Jm^T M_TA q_ddot + M_TP X_ddot,   M_TP = diag(m_tp, m_tp, I_tp)

while the full model needs F = M(X) X_ddot + h(X, X_dot) (horizontal, friction off). With
M_TA fixed, the best platform parameters in the least-squares sense over the samples are

    m* = sum(R_x x_dd + R_y y_dd) / sum(x_dd^2 + y_dd^2),   I* = sum(R_a a_dd) / sum(a_dd^2),
    R = F - Jm^T M_TA q_ddot.

This is what the adaptation can at best converge to: the lumped values of the description
are reached only if the full model has no more inertia than the lumped one. The main
difference is the couplers' rotation: a coupler of mass m and inertia I_co about its centre is
lumped as m/2 at each end, which is exact only if I_co = m l^2 / 4.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from plant_emulator import dynamics as dyn


@njit(cache=True)
def _residual_forces(geo, pp, m_ta, pose, pose_dot, pose_ddot, jm, q_ddot, out):
    mass = np.empty((3, 3))
    force = np.empty(3)
    q = np.empty(4)
    qd = np.empty(4)
    zero = np.zeros(4)
    for n in range(pose.shape[0]):
        dyn.mass_matrix_and_forces(geo, pp, pose[n], pose_dot[n], zero, mass, force, q, qd)
        for r in range(3):
            f = -force[r]
            for c in range(3):
                f += mass[r, c] * pose_ddot[n, c]
            # minus the lumped joint-side part Jm^T M_TA q_ddot
            for i in range(4):
                f -= jm[n, i, r] * m_ta * q_ddot[n, i]
            out[n, r] = f


def effective_platform_parameters(desc, trajectory, scenario: str = "nominal") -> dict:
    """[m_tp, I_tp] of the best lumped fit to the full model along ``trajectory``, and the
    lumped values, with the relative differences."""
    pp = dyn.plant_parameters(desc, scenario, friction=False, gravity=False)
    rows = trajectory.pose.shape[0]
    residual = np.empty((rows, 3))
    _residual_forces(
        desc.geometry(), pp, desc.lumped_m_ta(), trajectory.pose, trajectory.pose_dot, trajectory.pose_ddot, trajectory.jm, trajectory.q_ddot, residual
    )
    acc = trajectory.pose_ddot
    lin = float(np.sum(acc[:, 0] ** 2 + acc[:, 1] ** 2))
    rot = float(np.sum(acc[:, 2] ** 2))
    m_star = float(np.sum(residual[:, 0] * acc[:, 0] + residual[:, 1] * acc[:, 1]) / lin) if lin > 0 else float("nan")
    i_star = float(np.sum(residual[:, 2] * acc[:, 2]) / rot) if rot > 0 else float("nan")
    lumped = desc.lumped_theta(scenario)
    fit = np.column_stack([m_star * acc[:, 0], m_star * acc[:, 1], i_star * acc[:, 2]])
    unexplained = float(np.sqrt(np.mean(np.sum((residual - fit) ** 2, axis=1))) / max(np.sqrt(np.mean(np.sum(residual**2, axis=1))), 1e-300))
    return {
        "theta_effective": [m_star, i_star],
        "theta_lumped": [float(lumped[0]), float(lumped[1])],
        "relative_difference": [m_star / lumped[0] - 1.0, i_star / lumped[1] - 1.0],
        "unexplained_fraction": unexplained,
    }
