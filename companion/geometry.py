"""Rotations, quaternions and small vector helpers.

Conventions (as MAVLink and the paper): NED inertial frame, FRD body frame, quaternions
``(w, x, y, z)`` with ``q`` rotating body vectors into NED, so ``R_body_to_ned = quat_to_rotation(q)``.
Euler angles are the aerospace z-y-x sequence (yaw, then pitch, then roll).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Vec3 = NDArray[np.float64]
Mat3 = NDArray[np.float64]
Quat = NDArray[np.float64]

E1: Vec3 = np.array([1.0, 0.0, 0.0])
E2: Vec3 = np.array([0.0, 1.0, 0.0])
E3: Vec3 = np.array([0.0, 0.0, 1.0])
GRAVITY_M_S2 = 9.80665


def unit(x: ArrayLike) -> NDArray[np.float64]:
    """``x`` scaled to unit length along its last axis (rows of a matrix each normalised)."""
    v = np.asarray(x, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ValueError("cannot normalise a zero vector")
    return v / n


def skew(x: ArrayLike) -> Mat3:
    """The matrix ``x×`` with ``skew(x) @ y == cross(x, y)``."""
    a, b, c = np.asarray(x, dtype=np.float64)
    return np.array([[0.0, -c, b], [c, 0.0, -a], [-b, a, 0.0]])


def projector(n: ArrayLike) -> Mat3:
    """``π_n = I − n nᵀ``, the projection onto the plane orthogonal to the unit vector ``n``."""
    v = np.asarray(n, dtype=np.float64)
    return np.eye(3) - np.outer(v, v)


def quat_normalize(q: ArrayLike) -> Quat:
    """``q`` scaled to unit norm, with a non-negative scalar part (the same rotation)."""
    v = np.asarray(q, dtype=np.float64)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"not a valid quaternion: {v}")
    v = v / n
    return -v if v[0] < 0.0 else v


def quat_to_rotation(q: ArrayLike) -> Mat3:
    """The rotation matrix of the unit quaternion ``q`` (body → NED for an attitude)."""
    w, x, y, z = quat_normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quat(R: ArrayLike) -> Quat:
    """The unit quaternion (w ≥ 0) of the rotation matrix ``R`` (Shepperd's method)."""
    m = np.asarray(R, dtype=np.float64)
    if not np.all(np.isfinite(m)):
        raise ValueError(f"not a valid rotation: {m}")
    x, y, z = (tuple(m[:, k].tolist()) for k in range(3))
    return np.array(quat_from_axes(x, y, z))


def rotvec_to_rotation(rotvec: ArrayLike) -> Mat3:
    """``exp(rotvec×)``: the rotation by ``|rotvec|`` radians about ``rotvec`` (Rodrigues)."""
    r = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(r))
    K = skew(r)
    if angle < 1e-8:
        return np.eye(3) + K + 0.5 * (K @ K)
    return np.eye(3) + (np.sin(angle) / angle) * K + ((1.0 - np.cos(angle)) / angle**2) * (K @ K)


def rotation_to_rotvec(R: ArrayLike) -> Vec3:
    """``log(R)`` as a rotation vector (axis × angle, angle in [0, π])."""
    q = rotation_to_quat(R)
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return 2.0 * q[1:]
    angle = 2.0 * np.arctan2(s, q[0])
    return np.asarray(q[1:] / s * angle, dtype=np.float64)


def quat_from_rotvec(rotvec: ArrayLike) -> Quat:
    """The unit quaternion of the rotation vector ``rotvec``."""
    r = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return quat_normalize([1.0, 0.5 * r[0], 0.5 * r[1], 0.5 * r[2]])
    axis = r / angle
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def euler_to_rotation(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Mat3:
    """Body → NED rotation of the z-y-x Euler angles (yaw, pitch, roll)."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rotation_to_euler(R: ArrayLike) -> tuple[float, float, float]:
    """``(roll, pitch, yaw)`` in radians of a body → NED rotation (z-y-x sequence)."""
    m = np.asarray(R, dtype=np.float64)
    pitch = float(np.arcsin(np.clip(-m[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(m[2, 1], m[2, 2]))
    yaw = float(np.arctan2(m[1, 0], m[0, 0]))
    return roll, pitch, yaw


def euler_to_quat(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Quat:
    """The quaternion of the z-y-x Euler angles."""
    return rotation_to_quat(euler_to_rotation(roll_rad, pitch_rad, yaw_rad))


def frame_with_z_axis(z_axis: ArrayLike, x_hint: ArrayLike | None = None) -> Mat3:
    """A rotation whose third column is the unit vector ``z_axis``.

    The first column is ``x_hint`` (default: north, or east when ``z_axis`` is nearly vertical
    north) made orthogonal to ``z_axis``; used for the frame ``R_t`` of an aperture.
    """
    z = unit(z_axis)
    hint = E1 if x_hint is None else np.asarray(x_hint, dtype=np.float64)
    x = hint - np.dot(hint, z) * z
    if np.linalg.norm(x) < 1e-6:
        alt = E2 if abs(z[1]) < 0.9 else E1
        x = alt - np.dot(alt, z) * z
    x = unit(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


# --- the same on float tuples, for the hot paths (numpy costs 1–5 µs a call on a 3-vector) ---------

Float3 = tuple[float, float, float]
Float4 = tuple[float, float, float, float]


def float3(x: ArrayLike) -> Float3:
    """``x`` as a tuple of three Python floats (a tuple passes through nearly free)."""
    if isinstance(x, tuple):
        a, b, c = x
        return (float(a), float(b), float(c))
    a, b, c = np.asarray(x, dtype=np.float64).tolist()
    return (a, b, c)


def dot3f(a: Float3, b: Float3) -> float:
    """``⟨a, b⟩`` of two float 3-tuples."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross3f(a: Float3, b: Float3) -> Float3:
    """``a × b`` of two float 3-tuples."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def norm3f(a: Float3) -> float:
    """Euclidean norm of a float 3-tuple."""
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def unit3f(a: Float3) -> Float3:
    """``a/‖a‖`` of a float 3-tuple; a zero vector is refused, as by ``unit``."""
    n = norm3f(a)
    if n == 0.0:
        raise ValueError("cannot normalise a zero vector")
    return (a[0] / n, a[1] / n, a[2] / n)


def reject3f(x: Float3, n: Float3) -> Float3:
    """``π_n x = x − ⟨n, x⟩ n``: ``x`` without its component along the unit vector ``n``."""
    k = dot3f(n, x)
    return (x[0] - k * n[0], x[1] - k * n[1], x[2] - k * n[2])


def quat_from_axes(x_axis: Float3, y_axis: Float3, z_axis: Float3) -> Float4:
    """The unit quaternion (w ≥ 0) of the rotation whose columns are the three axes (Shepperd)."""
    (m00, m10, m20), (m01, m11, m21), (m02, m12, m22) = x_axis, y_axis, z_axis
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return (w / n, x / n, y / n, z / n)
