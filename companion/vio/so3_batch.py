"""Vectorised SO(3) maps over stacks ``[N, 3]`` / ``[N, 3, 3]`` (same conventions as ``companion.geometry``)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def skew_batch(v: NDArray) -> NDArray[np.float64]:
    """``[N, 3]`` -> cross-product matrices ``[N, 3, 3]``."""
    v = np.asarray(v, dtype=np.float64)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def exp_batch(phi: NDArray) -> NDArray[np.float64]:
    """Rodrigues for rotation vectors ``[N, 3]`` [rad] -> ``[N, 3, 3]``."""
    phi = np.asarray(phi, dtype=np.float64)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew_batch(phi)
    KK = K @ K
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * KK


def log_batch(R: NDArray) -> NDArray[np.float64]:
    """Rotation vectors ``[N, 3]`` of rotations ``[N, 3, 3]`` (angles below ~pi - 1e-3)."""
    R = np.asarray(R, dtype=np.float64)
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) * 0.5, -1.0, 1.0)
    th = np.arccos(c)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    small = th < 1e-6
    s = np.where(small, 1.0, np.sin(np.where(small, 1.0, th)))
    k = np.where(small, 0.5 + th**2 / 12.0, th / (2.0 * s))
    return k[..., None] * w


def jr_batch(phi: NDArray) -> NDArray[np.float64]:
    """Right Jacobians ``[N, 3, 3]`` of rotation vectors ``[N, 3]``."""
    phi = np.asarray(phi, dtype=np.float64)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew_batch(phi)
    small = th < 1e-5
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1.0 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths**3)
    return np.eye(3) - a * K + b * (K @ K)


def jr_inv_batch(phi: NDArray) -> NDArray[np.float64]:
    """Inverse right Jacobians ``[N, 3, 3]`` of rotation vectors ``[N, 3]``."""
    phi = np.asarray(phi, dtype=np.float64)
    th = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = skew_batch(phi)
    small = th < 1e-5
    ths = np.where(small, 1.0, th)
    c = np.where(small, 1.0 / 12.0, 1.0 / ths**2 - (1.0 + np.cos(ths)) / (2.0 * ths * np.sin(ths)))
    return np.eye(3) + 0.5 * K + c * (K @ K)
