"""Headings of poses, as the pipeline and the conversions read them."""

import numpy as np


def yaw(quaternions: np.ndarray) -> np.ndarray:
    """Return the heading about z of quaternions (..., 4) as [x, y, z, w], radians."""
    q = np.asarray(quaternions, dtype=np.float64)
    qx, qy, qz, qw = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def headings(poses: np.ndarray) -> np.ndarray:
    """Yaw (N,) of (N, 7) poses [x, y, z, qx, qy, qz, qw]."""
    return yaw(poses[:, 3:7])
