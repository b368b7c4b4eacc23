"""Hamilton quaternions ``[w, x, y, z]`` and rotations, body-to-world convention: the one home
of quaternion algebra in the project.

``rotation_matrix(q) @ v_body`` is ``v_world``. Euler angles are PX4's yaw-pitch-roll (ZYX).
The product and the rotation matrix are written once, over components, and wrapped twice: for
numpy (a quaternion or an ``(n, 4)`` stack of them) and for CasADi expressions (``*_sx``), so
the controller's model, the simulator and the tests share the same formula.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def _hamilton(aw: Any, ax: Any, ay: Any, az: Any,
              bw: Any, bx: Any, by: Any, bz: Any) -> tuple[Any, Any, Any, Any]:
    """Components of the Hamilton product ``a * b``."""
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def rotation_rows(w: Any, x: Any, y: Any, z: Any) -> tuple[tuple[Any, Any, Any], ...]:
    """Rows of the body-to-world rotation matrix of a unit quaternion."""
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def rotation_matrices(quaternions: np.ndarray) -> np.ndarray:
    """``(n, 3, 3)`` body-to-world rotation matrices of ``(n, 4)`` unit quaternions."""
    q = np.asarray(quaternions, dtype=float)
    rows = rotation_rows(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=1)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b``; either side may be an ``(n, 4)`` stack (row by row)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.ndim == 1 and b.ndim == 1:
        return np.array(_hamilton(*a.tolist(), *b.tolist()))
    if a.ndim <= 2 and b.ndim <= 2:
        return np.stack(_hamilton(*a.T, *b.T), axis=-1)
    return np.stack(_hamilton(*np.moveaxis(a, -1, 0), *np.moveaxis(b, -1, 0)), axis=-1)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """Body-to-world rotation matrix of a unit quaternion."""
    return np.array(rotation_rows(*np.asarray(q, dtype=float).tolist()))


def quat_multiply_sx(a: Any, b: Any) -> Any:
    """Hamilton product of two CasADi 4-vectors (SX or MX), as a column."""
    import casadi as ca

    return ca.vertcat(*_hamilton(*(a[i] for i in range(4)), *(b[i] for i in range(4))))


def quat_conjugate_sx(q: Any) -> Any:
    import casadi as ca

    return ca.vertcat(q[0], -q[1], -q[2], -q[3])


def rotation_matrix_sx(q: Any) -> Any:
    """Body-to-world rotation matrix of a CasADi unit quaternion."""
    import casadi as ca

    return ca.vertcat(*(ca.horzcat(*row) for row in rotation_rows(q[0], q[1], q[2], q[3])))


def quat_from_euler(roll: Any, pitch: Any, yaw: Any) -> np.ndarray:
    """Quaternion of the ZYX (yaw, then pitch, then roll) rotation: of floats ``(4,)``, of
    ``(n,)`` arrays of angles ``(n, 4)``."""
    if np.ndim(roll) == 0 and np.ndim(pitch) == 0 and np.ndim(yaw) == 0:
        m: Any = math
        roll, pitch, yaw = float(roll), float(pitch), float(yaw)
    else:
        m = np
    cr, sr = m.cos(roll / 2), m.sin(roll / 2)
    cp, sp = m.cos(pitch / 2), m.sin(pitch / 2)
    cy, sy = m.cos(yaw / 2), m.sin(yaw / 2)
    parts = (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
             cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)
    return np.array(parts) if m is math else np.stack(np.broadcast_arrays(*parts), axis=-1)


def euler_from_quat(q: np.ndarray) -> np.ndarray:
    """``[roll, pitch, yaw]`` (rad) of a unit quaternion, ZYX convention; of an ``(n, 4)`` stack,
    ``(n, 3)``."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q.T if q.ndim == 2 else q
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    out = np.array([roll, pitch, yaw])
    return out.T if q.ndim == 2 else out


def quat_from_yaw(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def attitude_error_angle(q: np.ndarray, q_ref: np.ndarray) -> float:
    """Angle (rad) of the rotation between two attitudes, free of the q / -q ambiguity."""
    d = abs(float(np.dot(q, q_ref)) / (np.linalg.norm(q) * np.linalg.norm(q_ref)))
    return 2.0 * float(np.arccos(min(1.0, d)))


_SMALL_ANGLE = 1e-9  # below it, the series forms (no division by the angle)


def _rotvec_parts(rx: Any, ry: Any, rz: Any, m: Any, select: Any) -> tuple[Any, ...]:
    """Quaternion components of a rotation vector, on a math module ``m`` (``math`` or CasADi)
    with ``select(cond, a, b)``."""
    angle = m.sqrt(rx * rx + ry * ry + rz * rz)
    small = angle < _SMALL_ANGLE
    safe = select(small, 1.0, angle)
    k = select(small, 0.5 / m.sqrt(1 + 0.25 * angle * angle), m.sin(safe / 2) / safe)
    return (select(small, 1.0 / m.sqrt(1 + 0.25 * angle * angle), m.cos(safe / 2)),
            k * rx, k * ry, k * rz)


def _quat_rotvec_parts(w: Any, x: Any, y: Any, z: Any, m: Any, select: Any
                       ) -> tuple[Any, Any, Any]:
    """Rotation vector of a unit quaternion, the shorter way (``q`` and ``-q`` agree)."""
    sign = select(w >= 0, 1.0, -1.0)
    w, x, y, z = sign * w, sign * x, sign * y, sign * z
    s = m.sqrt(x * x + y * y + z * z)
    small = s < _SMALL_ANGLE
    k = select(small, 2.0, 2.0 * m.atan2(s, w) / select(small, 1.0, s))
    return k * x, k * y, k * z


def _py_select(cond: bool, a: float, b: float) -> float:
    return a if cond else b


def quat_from_rotvec(r: np.ndarray) -> np.ndarray:
    """Unit quaternion of the rotation vector ``r`` (axis times angle, rad)."""
    return np.array(_rotvec_parts(*(float(v) for v in r), math, _py_select))


def rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a unit quaternion, the shorter way (``q`` and ``-q`` agree)."""
    return np.array(_quat_rotvec_parts(*(float(v) for v in q), math, _py_select))


def quat_from_rotvec_sx(r: Any) -> Any:
    """`quat_from_rotvec` of a CasADi 3-vector, as a column."""
    import casadi as ca

    return ca.vertcat(*_rotvec_parts(r[0], r[1], r[2], ca, ca.if_else))


def rotvec_from_quat_sx(q: Any) -> Any:
    """`rotvec_from_quat` of a CasADi 4-vector, as a column."""
    import casadi as ca

    return ca.vertcat(*_quat_rotvec_parts(q[0], q[1], q[2], q[3], ca, ca.if_else))


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (``np.cross`` costs tens of microseconds per call)."""
    ax, ay, az = np.asarray(a, dtype=float).tolist()
    bx, by, bz = np.asarray(b, dtype=float).tolist()
    return np.array([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])


def tilt_deg(q: np.ndarray) -> float:
    """Angle between body z and world z (the rotation matrix's last diagonal element)."""
    _, x, y, _ = np.asarray(q, dtype=float).tolist()
    return tilt_deg_xy(x, y)


def tilt_deg_xy(x: float, y: float) -> float:
    """`tilt_deg` from a unit quaternion's x and y parts (plain floats, for per-period use)."""
    return math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (x * x + y * y)))))
