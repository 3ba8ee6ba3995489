"""Tracking criteria of the paper (eq. 53, 54), computed from the ``pose`` and ``pose_d``
columns of the cycle records (pose = forward kinematics of the measured q, as the paper did).

    RMSE_xy    = sqrt( mean( (x_hat - x_d)^2 + (y_hat - y_d)^2 ) )        [m]
    RMSE_alpha = sqrt( mean( (alpha_hat - alpha_d)^2 ) )                   [deg]

(The extracted text of eq. 53/54 puts 1/N outside the root; the magnitudes the paper reports
are plain RMS values, so the mean is inside.)
"""

from __future__ import annotations

import numpy as np


def _poses(pose, pose_d) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(pose, dtype=np.float64)
    pd = np.asarray(pose_d, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape != pd.shape:
        raise ValueError(f"pose and pose_d must both be (N, 3) arrays [x, y, alpha], got {p.shape} and {pd.shape}")
    if len(p) == 0:
        raise ValueError("RMSE of an empty run: no cycles recorded")
    if not (np.isfinite(p).all() and np.isfinite(pd).all()):
        raise ValueError("pose or pose_d holds NaN or infinite values; the run diverged or the record is damaged")
    return p, pd


def rmse_xy_m(pose, pose_d) -> float:
    """RMSE_xy [m] of eq. 53 over all rows."""
    p, pd = _poses(pose, pose_d)
    d = p[:, :2] - pd[:, :2]
    return float(np.sqrt(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2)))


def rmse_alpha_deg(pose, pose_d) -> float:
    """RMSE_alpha [deg] of eq. 54 over all rows (alpha in the records is in rad)."""
    p, pd = _poses(pose, pose_d)
    return float(np.degrees(np.sqrt(np.mean((p[:, 2] - pd[:, 2]) ** 2))))


def change_percent(value: float, baseline: float) -> float:
    """Signed change of ``value`` relative to ``baseline`` in percent (-13 = 13 % lower)."""
    if baseline == 0:
        return float("nan")
    return 100.0 * (value - baseline) / baseline
