"""Rotation helpers: unit quaternions ``[w, x, y, z]`` (scalar first, Hamilton, active).

``R(q)`` rotates a vector given in a child frame into its parent's axes:
``x_parent = R(q) @ x_child``.
"""

from __future__ import annotations

import math

import numpy as np

from rfm_server.frames.checks import float_array as _float_array
from rfm_server.frames import errors

__all__ = [
    "QUAT_NORM_TOLERANCE",
    "as_unit_quaternion",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_multiply",
    "quat_conjugate",
    "rotvec_to_quat",
    "quat_to_rotvec",
    "slerp",
    "skew",
    "vee",
]

#: A quaternion whose norm differs from 1 by more than this is refused, not normalised.
QUAT_NORM_TOLERANCE = 1e-6


def as_unit_quaternion(q, what: str = "orientation") -> np.ndarray:
    """Check that ``q`` holds finite unit quaternions and return them normalised.

    A norm within :data:`QUAT_NORM_TOLERANCE` of 1 (float32 sources) is renormalised; anything
    else is refused with the norm found, never silently rescaled.

    Parameters
    ----------
    q : array_like, shape (4,) or (n, 4)
        ``[w, x, y, z]``, scalar first.
    what : str
        The field the quaternion came from, named in the error and carried as its ``field``.

    Returns
    -------
    ndarray, shape of ``q``
        float64 unit quaternion(s).

    Raises
    ------
    InvalidDefinitionError
        For values that are not numbers, a last dimension other than 4, non-finite components
        or a norm off 1 by more than the tolerance.
    """
    arr = _float_array(q, what, "4 numbers [w, x, y, z]")
    if arr.shape[-1:] != (4,):
        raise errors.InvalidDefinitionError(f"{what} must have 4 components [w, x, y, z], got shape {arr.shape}", what)
    if not np.all(np.isfinite(arr)):
        raise errors.InvalidDefinitionError(f"{what} has non-finite components: {arr.tolist()}", what)
    norm = np.linalg.norm(arr, axis=-1)
    bad = np.abs(norm - 1.0) > QUAT_NORM_TOLERANCE
    if np.any(bad):
        worst = float(np.atleast_1d(norm)[np.argmax(np.atleast_1d(np.abs(norm - 1.0)))])
        raise errors.InvalidDefinitionError(
            f"{what} is not a unit quaternion: norm {worst!r} (tolerance {QUAT_NORM_TOLERANCE}); "
            "normalise it before sending",
            what,
        )
    return arr / norm[..., None]


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of unit quaternion(s).

    Parameters
    ----------
    q : array_like, shape (4,) or (n, 4)
        ``q_child2parent``, ``[w, x, y, z]``, unit norm (not checked).

    Returns
    -------
    ndarray, shape (3, 3) or (n, 3, 3)
        ``R_child2parent``: ``x_parent = R @ x_child``.
    """
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1.0 - 2.0 * (yy + zz)
    m[..., 0, 1] = 2.0 * (xy - wz)
    m[..., 0, 2] = 2.0 * (xz + wy)
    m[..., 1, 0] = 2.0 * (xy + wz)
    m[..., 1, 1] = 1.0 - 2.0 * (xx + zz)
    m[..., 1, 2] = 2.0 * (yz - wx)
    m[..., 2, 0] = 2.0 * (xz - wy)
    m[..., 2, 1] = 2.0 * (yz + wx)
    m[..., 2, 2] = 1.0 - 2.0 * (xx + yy)
    return m


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternion of a rotation matrix (Shepperd's method), the inverse of :func:`quat_to_matrix`.

    Parameters
    ----------
    m : array_like, shape (3, 3)
        ``R_child2parent``, orthonormal (not checked).

    Returns
    -------
    ndarray, shape (4,)
        ``q_child2parent``, ``[w, x, y, z]`` with ``w >= 0``, unit norm.
    """
    m = np.asarray(m, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        q = np.array([(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s])
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        q = np.array([(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s])
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        q = np.array([(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s])
    if q[0] < 0.0:
        q = -q
    return q / np.linalg.norm(q)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b``: the rotation ``b`` followed by ``a``.

    Parameters
    ----------
    a, b : ndarray, shape (..., 4)
        ``[w, x, y, z]`` quaternions (e.g. ``q_b2c`` and ``q_a2b``); leading dimensions broadcast.

    Returns
    -------
    ndarray, shape (..., 4)
        ``a ⊗ b`` (``q_a2c``).
    """
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Conjugate ``[w, -x, -y, -z]``, shape (..., 4): the inverse rotation of a unit quaternion
    (``q_b2a`` of ``q_a2b``)."""
    return np.asarray(q) * np.array([1.0, -1.0, -1.0, -1.0])


def rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    """Quaternion of a rotation vector (the exponential map).

    Parameters
    ----------
    rv : array_like, shape (..., 3)
        Axis times angle (rad); any length, a series near zero keeps small angles exact.

    Returns
    -------
    ndarray, shape (..., 4)
        Unit quaternion ``[w, x, y, z]``.
    """
    rv = np.asarray(rv, dtype=np.float64)
    angle = np.linalg.norm(rv, axis=-1)
    half = 0.5 * angle
    # sin(half)/angle, with its series near zero
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(angle > 1e-8, np.sin(half) / np.where(angle > 0, angle, 1.0), 0.5 - angle**2 / 48.0)
    return np.concatenate([np.cos(half)[..., None], rv * k[..., None]], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector of a unit quaternion (the logarithm map), the shortest way round.

    Parameters
    ----------
    q : array_like, shape (..., 4)
        Unit quaternion ``[w, x, y, z]``; ``q`` and ``-q`` give the same result.

    Returns
    -------
    ndarray, shape (..., 3)
        Axis times angle, angle in [0, pi] rad.
    """
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0.0, -q, q)
    vnorm = np.linalg.norm(q[..., 1:], axis=-1)
    angle = 2.0 * np.arctan2(vnorm, q[..., 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(vnorm > 1e-12, angle / np.where(vnorm > 0, vnorm, 1.0), 2.0 / np.maximum(q[..., 0], 1e-300))
    return q[..., 1:] * k[..., None]


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> tuple[np.ndarray, np.ndarray]:
    """Spherical linear interpolation between two orientations, the shorter way.

    Parameters
    ----------
    q0, q1 : ndarray, shape (4,)
        Unit quaternions ``q_child2parent`` at ``u = 0`` and ``u = 1``.
    u : float
        Fraction of the way, in [0, 1].

    Returns
    -------
    q : ndarray, shape (4,)
        The interpolated unit quaternion.
    rv : ndarray, shape (3,)
        ``log(q1 ⊗ q0*)`` (rad, parent axes): the whole rotation from ``q0`` to ``q1``, so the
        constant angular velocity over an interval of length ``h`` is ``rv / h``.
    """
    if float(np.dot(q0, q1)) < 0.0:
        q1 = -q1
    delta = quat_multiply(q1, quat_conjugate(q0))  # rotation from q0 to q1, parent axes
    rv = quat_to_rotvec(delta)
    return quat_multiply(rotvec_to_quat(rv * u), q0), rv


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v]x``, shape (3, 3), with ``[v]x @ w == np.cross(v, w)``.

    Parameters
    ----------
    v : array_like, shape (3,)
        E.g. an angular velocity (rad per time unit).
    """
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`skew`: the vector, shape (3,), of the antisymmetric part of ``m``.

    Parameters
    ----------
    m : ndarray, shape (3, 3)
        E.g. ``Rdot @ R.T``, whose vee is the angular velocity.
    """
    return 0.5 * np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
