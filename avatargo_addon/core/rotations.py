"""Quaternion and rotation helpers, vectorised over leading axes.

Conventions: quaternions are ``(w, x, y, z)``, unit, Hamilton product, active rotations
(``qrot(q, v)`` rotates the vector ``v``). Arrays carry any number of leading axes; the last axis
is 4 for quaternions, 3 for vectors and ``(3, 3)`` for matrices. Nothing here imports bpy.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

EPS = 1e-12
#: the identity rotation (w, x, y, z); read-only, copy it to write into it
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
IDENTITY.flags.writeable = False
#: Small arrays (one frame, the live case) take a path with few numpy calls: products as one
#: outer product times a constant matrix. Large arrays (batch) take the component-wise path.
_SMALL = 256


def _product_tensor() -> tuple[np.ndarray, np.ndarray]:
    t = np.zeros((4, 4, 4))
    for i, j, k, s in (
        (0, 0, 0, 1),
        (1, 1, 0, -1),
        (2, 2, 0, -1),
        (3, 3, 0, -1),
        (0, 1, 1, 1),
        (1, 0, 1, 1),
        (2, 3, 1, 1),
        (3, 2, 1, -1),
        (0, 2, 2, 1),
        (1, 3, 2, -1),
        (2, 0, 2, 1),
        (3, 1, 2, 1),
        (0, 3, 3, 1),
        (1, 2, 3, 1),
        (2, 1, 3, -1),
        (3, 0, 3, 1),
    ):
        t[i, j, k] = s
    # rotation matrix entries from q_i q_j: R = (q (x) q) @ r, laid out row-major (3 x 3)
    r = np.zeros((4, 4, 9))
    w, x, y, z = range(4)
    entries = {
        0: [(w, w, 1), (x, x, 1), (y, y, -1), (z, z, -1)],
        1: [(x, y, 2), (w, z, -2)],
        2: [(x, z, 2), (w, y, 2)],
        3: [(x, y, 2), (w, z, 2)],
        4: [(w, w, 1), (x, x, -1), (y, y, 1), (z, z, -1)],
        5: [(y, z, 2), (w, x, -2)],
        6: [(x, z, 2), (w, y, -2)],
        7: [(y, z, 2), (w, x, 2)],
        8: [(w, w, 1), (x, x, -1), (y, y, -1), (z, z, 1)],
    }
    for k, terms in entries.items():
        for i, j, s in terms:
            r[i, j, k] += s
    return t.reshape(16, 4), r.reshape(16, 9)


_QMUL16, _QROT16 = _product_tensor()
#: cross product as (a (x) b) @ _CROSS9 (the Levi-Civita symbol, laid out (9, 3))
_CROSS9 = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _CROSS9[_i, _j, _k], _CROSS9[_j, _i, _k] = 1.0, -1.0
_CROSS9 = _CROSS9.reshape(9, 3)


def norm(x: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """Euclidean norm over the last axis (a few times cheaper than ``np.linalg.norm`` on small arrays)."""
    return (
        np.sqrt(np.einsum("...i,...i->...", x, x))[..., None]
        if keepdims
        else np.sqrt(np.einsum("...i,...i->...", x, x))
    )


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product over the last axis, keeping it (..., 1)."""
    return np.einsum("...i,...i->...", a, b)[..., None]


#: at most this many elements (one frame's spine or four limbs, the live case), the helpers below
#: work on Python floats: a numpy call costs about a microsecond whatever its size
_TINY = 8


def _tiny(*arrays: np.ndarray) -> bool:
    return all(a.size <= 4 * _TINY for a in arrays) and len({a.shape[:-1] for a in arrays}) == 1


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``). Shapes broadcast, (..., 4)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.size <= _SMALL and b.size <= _SMALL:
        outer = a[..., :, None] * b[..., None, :]
        return outer.reshape(outer.shape[:-2] + (16,)) @ _QMUL16
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=-1,
    )


def qleft(a: np.ndarray) -> np.ndarray:
    """(..., 4, 4) matrices with ``qmul(a, x) == qleft(a) @ x`` (``a`` fixed on the left)."""
    w, x, y, z = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    return np.stack(
        (
            np.stack((w, -x, -y, -z), -1),
            np.stack((x, w, -z, y), -1),
            np.stack((y, z, w, -x), -1),
            np.stack((z, -y, x, w), -1),
        ),
        -2,
    )


def qright(b: np.ndarray) -> np.ndarray:
    """(..., 4, 4) matrices with ``qmul(x, b) == qright(b) @ x`` (``b`` fixed on the right)."""
    w, x, y, z = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        (
            np.stack((w, -x, -y, -z), -1),
            np.stack((x, w, z, -y), -1),
            np.stack((y, -z, w, x), -1),
            np.stack((z, y, -x, w), -1),
        ),
        -2,
    )


def qconj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion), (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def qnormalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions, (..., 4). Zero quaternions become identity."""
    q = np.asarray(q, dtype=np.float64)
    n = norm(q, keepdims=True)
    out = q / np.maximum(n, EPS)
    if (n <= EPS).any():
        out = np.where(n > EPS, out, IDENTITY)
    return out


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (..., 3); broadcasts, and is much faster than ``np.cross``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.size <= 4 * _SMALL and b.size <= 4 * _SMALL:
        outer = a[..., :, None] * b[..., None, :]
        return outer.reshape(outer.shape[:-2] + (9,)) @ _CROSS9
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if q.size <= _SMALL and v.size <= _SMALL:
        outer = q[..., :, None] * q[..., None, :]
        m = (outer.reshape(outer.shape[:-2] + (16,)) @ _QROT16).reshape(outer.shape[:-2] + (3, 3))
        return (m @ v[..., None])[..., 0]
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    vx, vy, vz = v[..., 0], v[..., 1], v[..., 2]
    # t = 2 u x v; v' = v + w t + u x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return np.stack(
        (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx)), axis=-1
    )


def qtomat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from unit quaternions (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    if q.size <= 4 * _SMALL:  # one outer product times the constant (16, 9) map
        outer = q[..., :, None] * q[..., None, :]
        return (outer.reshape(q.shape[:-1] + (16,)) @ _QROT16).reshape(q.shape[:-1] + (3, 3))
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - z * w)
    m[..., 0, 2] = 2 * (x * z + y * w)
    m[..., 1, 0] = 2 * (x * y + z * w)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - x * w)
    m[..., 2, 0] = 2 * (x * z - y * w)
    m[..., 2, 1] = 2 * (y * z + x * w)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def qfrommat(m: np.ndarray, orthonormal: bool = False) -> np.ndarray:
    """Unit quaternions (..., 4, w >= 0) from rotation matrices (..., 3, 3).

    Matrices with a uniform scale are accepted (the scale is divided out) unless ``orthonormal``.
    """
    m = np.asarray(m, dtype=np.float64)
    if not orthonormal:
        scale = np.cbrt(np.linalg.det(m))[..., None, None]
        m = m / np.where(np.abs(scale) > EPS, scale, 1.0)
    # Shepperd's method: four candidate (unnormalised) quaternions and the diagonal terms that pick
    # the best conditioned one are all linear in the nine entries (plus 1): one matrix product.
    both = m.reshape(m.shape[:-2] + (9,)) @ _SHEPPERD[:9] + _SHEPPERD[9]
    lead = m.shape[:-2]
    cand = both[..., :16].reshape(-1, 4, 4)
    pick = np.argmax(both[..., 16:], axis=-1).reshape(-1)
    q = cand[np.arange(cand.shape[0]), pick].reshape(lead + (4,))
    q = qnormalize(q)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def _shepperd() -> np.ndarray:
    w = np.zeros((10, 20))
    e = lambda i, j: 3 * i + j  # noqa: E731  (row-major index of m[i, j])
    one = 9
    rows = [  # candidate k: 4 components, each a list of (entry, sign)
        [
            [(one, 1), (e(0, 0), 1), (e(1, 1), 1), (e(2, 2), 1)],
            [(e(2, 1), 1), (e(1, 2), -1)],
            [(e(0, 2), 1), (e(2, 0), -1)],
            [(e(1, 0), 1), (e(0, 1), -1)],
        ],
        [
            [(e(2, 1), 1), (e(1, 2), -1)],
            [(one, 1), (e(0, 0), 1), (e(1, 1), -1), (e(2, 2), -1)],
            [(e(0, 1), 1), (e(1, 0), 1)],
            [(e(0, 2), 1), (e(2, 0), 1)],
        ],
        [
            [(e(0, 2), 1), (e(2, 0), -1)],
            [(e(0, 1), 1), (e(1, 0), 1)],
            [(one, 1), (e(0, 0), -1), (e(1, 1), 1), (e(2, 2), -1)],
            [(e(1, 2), 1), (e(2, 1), 1)],
        ],
        [
            [(e(1, 0), 1), (e(0, 1), -1)],
            [(e(0, 2), 1), (e(2, 0), 1)],
            [(e(1, 2), 1), (e(2, 1), 1)],
            [(one, 1), (e(0, 0), -1), (e(1, 1), -1), (e(2, 2), 1)],
        ],
    ]
    for k, comps in enumerate(rows):
        for c, terms in enumerate(comps):
            for idx, sgn in terms:
                w[idx, 4 * k + c] += sgn
    for idx in (e(0, 0), e(1, 1), e(2, 2)):  # the trace picks candidate 0, m00..m22 the others
        w[idx, 16] = 1.0
    w[e(0, 0), 17] = w[e(1, 1), 18] = w[e(2, 2), 19] = 1.0
    return w


_SHEPPERD = _shepperd()


def qfrom_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Quaternions from axes (..., 3, need not be unit) and angles in radians (...)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.maximum(norm(axis, keepdims=True), EPS)
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate((np.cos(half), np.sin(half) * axis), axis=-1)


def _qbetween_py(u: list, v: list) -> list | None:
    ux, uy, uz = u
    vx, vy, vz = v
    nn = math.sqrt((ux * ux + uy * uy + uz * uz) * (vx * vx + vy * vy + vz * vz))
    w = nn + ux * vx + uy * vy + uz * vz
    if w <= 1e-9 * max(nn, EPS):
        return None
    x, y, z = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return [w / n, x / n, y / n, z / n]


def qbetween(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Shortest-arc rotation taking direction ``u`` onto direction ``v``, (..., 3) -> (..., 4).

    Antiparallel inputs rotate by 180 degrees about an axis perpendicular to ``u``.
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if _tiny(u, v):
        out = [_qbetween_py(a, b) for a, b in zip(u.reshape(-1, 3).tolist(), v.reshape(-1, 3).tolist())]
        if all(o is not None for o in out):
            return np.array(out).reshape(u.shape[:-1] + (4,))
    # (|u||v| + u.v, u x v) is the half-way quaternion scaled by 2|u||v|cos(half angle)
    nn = norm(u, keepdims=True) * norm(v, keepdims=True)
    w = nn + dot(u, v)
    q = np.concatenate((w, cross(u, v)), axis=-1)
    anti = w[..., 0] <= 1e-9 * np.maximum(nn[..., 0], EPS)
    if anti.any():  # antiparallel: any axis perpendicular to u
        alt = np.cross(u, np.array([1.0, 0.0, 0.0]))
        small = norm(alt) < 1e-6 * np.maximum(norm(u), EPS)
        alt = np.where(small[..., None], np.cross(u, np.array([0.0, 1.0, 0.0])), alt)
        q = np.where(anti[..., None], np.concatenate((np.zeros_like(w), alt), axis=-1), q)
    return qnormalize(q)


def qbetween_py(u: Sequence[float], v: Sequence[float]) -> list:
    """:func:`qbetween` for one pair of directions, on Python floats."""
    q = _qbetween_py(list(u), list(v))
    return q if q is not None else qbetween(np.array(u, dtype=np.float64), np.array(v, dtype=np.float64)).tolist()


def qangle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in radians, in [0, pi], (..., 4) -> (...)."""
    q = np.asarray(q, dtype=np.float64)
    return 2.0 * np.arctan2(norm(q[..., 1:]), np.abs(q[..., 0]))


def qpow(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``q`` raised to the (real) power ``t``: the same axis, ``t`` times the angle."""
    q = np.asarray(q, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if q.size == 4:  # one rotation to many powers (the spine's shares of one swing)
        w, x, y, z = q.reshape(4).tolist()
        if w < 0:
            w, x, y, z = -w, -x, -y, -z
        s = math.sqrt(x * x + y * y + z * z)
        half = t * math.atan2(s, w)
        k = 1.0 / max(s, EPS)
        sh = np.sin(half)[..., None]
        out = np.concatenate((np.cos(half)[..., None], sh * (k * x), sh * (k * y), sh * (k * z)), axis=-1)
        lead = q.shape[:-1]
        return (
            out
            if out.shape[:-1] == np.broadcast_shapes(lead, t.shape)
            else np.broadcast_to(out, np.broadcast_shapes(lead, t.shape) + (4,)).copy()
        )
    if q.size <= 4 * _TINY and t.size <= _TINY:
        shape = np.broadcast_shapes(q.shape[:-1], t.shape)
        rows = []
        for (w, x, y, z), k in zip(
            np.broadcast_to(q, shape + (4,)).reshape(-1, 4).tolist(), np.broadcast_to(t, shape).reshape(-1).tolist()
        ):
            if w < 0:
                w, x, y, z = -w, -x, -y, -z
            s = math.sqrt(x * x + y * y + z * z)
            half = math.atan2(s, w) * k
            c, f = math.cos(half), math.sin(half) / max(s, EPS)
            rows.append((c, f * x, f * y, f * z))
        return np.array(rows).reshape(shape + (4,))
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    v = q[..., 1:]
    sn = norm(v, keepdims=True)
    hv = np.arctan2(sn, q[..., :1]) * t[..., None]
    return np.concatenate((np.cos(hv), np.sin(hv) * (v / np.maximum(sn, EPS))), axis=-1)


def qslerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation from ``a`` to ``b`` (..., 4) at ``t`` (...) along the short arc."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[..., None]
    d = np.einsum("...i,...i->...", a, b)[..., None]
    sgn = np.where(d < 0, -1.0, 1.0)  # the short arc: b on a's hemisphere
    theta = np.arccos(np.minimum(d * sgn, 1.0))
    s = np.sin(theta)
    near = s < 1e-6
    if near.any():
        safe_s = np.where(near, 1.0, s)
        wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe_s)
        wb = np.where(near, t, np.sin(t * theta) / safe_s)
    else:
        wa = np.sin((1.0 - t) * theta) / s
        wb = np.sin(t * theta) / s
    out = wa * a + (wb * sgn) * b
    return out / np.maximum(np.sqrt(np.einsum("...i,...i->...", out, out))[..., None], EPS)


def dot_py(a: Sequence[float], b: Sequence[float]) -> float:
    """The dot product of two 3-vectors on Python floats (the one-frame helpers below and the
    one-frame spine: a numpy call costs a microsecond whatever its size)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross_py(a: Sequence[float], b: Sequence[float]) -> list:
    """:func:`cross` of two 3-vectors on Python floats."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def qrot_py(q: Sequence[float], v: Sequence[float]) -> list:
    """:func:`qrot` of one vector by one unit quaternion on Python floats."""
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return [vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx)]


def qmul_py(a: Sequence[float], b: Sequence[float]) -> list:
    """:func:`qmul` of two quaternions on Python floats."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw]


def qslerp_py(a: list, b: list, t: float) -> list:
    """:func:`qslerp` of one pair on Python floats (the live sampling of six devices: a numpy call
    costs a microsecond whatever its size)."""
    d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    sgn = -1.0 if d < 0 else 1.0
    theta = math.acos(min(d * sgn, 1.0))
    s = math.sin(theta)
    if s < 1e-6:
        wa, wb = 1.0 - t, t
    else:
        wa, wb = math.sin((1.0 - t) * theta) / s, math.sin(t * theta) / s
    wb *= sgn
    out = [wa * x + wb * y for x, y in zip(a, b)]
    n = max(math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2] + out[3] * out[3]), EPS)
    return [x / n for x in out]


def qcontinuous(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Flip signs along ``axis`` so consecutive quaternions are on the same hemisphere.

    Baked F-curves interpolate component-wise, so a sign flip between keys would spin the bone.
    """
    q = np.array(q, dtype=np.float64, copy=True)
    q = np.moveaxis(q, axis, 0)
    if q.shape[0] > 1:
        d = np.sum(q[1:] * q[:-1], axis=-1)
        flips = np.cumsum(d < 0, axis=0) % 2
        sign = np.concatenate((np.ones((1,) + flips.shape[1:]), 1.0 - 2.0 * flips), axis=0)
        q = q * sign[..., None]
    return np.moveaxis(q, 0, axis)


def qaverage(q: np.ndarray) -> np.ndarray:
    """Average of quaternions (n, 4) by the principal eigenvector (Markley et al.)."""
    q = np.asarray(q, dtype=np.float64)
    m = q.T @ q
    w, v = np.linalg.eigh(m)
    out = v[:, np.argmax(w)]
    return out if out[0] >= 0 else -out


def basis_to_quat(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Quaternion of the right-handed frame whose columns are ``x``, ``y`` and ``x x y``.

    ``y`` is orthogonalised against ``x`` first. Shapes (..., 3) -> (..., 4).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if _tiny(x, y):
        return np.array(
            [frame_quat_py(a, b) for a, b in zip(x.reshape(-1, 3).tolist(), y.reshape(-1, 3).tolist())]
        ).reshape(x.shape[:-1] + (4,))
    x = x / np.maximum(norm(x, keepdims=True), EPS)
    y = y - dot(y, x) * x
    y = y / np.maximum(norm(y, keepdims=True), EPS)
    z = cross(x, y)
    return qfrommat(np.stack((x, y, z), axis=-1), orthonormal=True)


def frame_quat_py(x: list, y: list) -> tuple:
    """:func:`basis_to_quat` for one frame, on Python floats (the same Shepperd choice)."""
    x0, x1, x2 = x
    n = max(math.sqrt(x0 * x0 + x1 * x1 + x2 * x2), EPS)
    x0, x1, x2 = x0 / n, x1 / n, x2 / n
    y0, y1, y2 = y
    d = y0 * x0 + y1 * x1 + y2 * x2
    y0, y1, y2 = y0 - d * x0, y1 - d * x1, y2 - d * x2
    n = max(math.sqrt(y0 * y0 + y1 * y1 + y2 * y2), EPS)
    y0, y1, y2 = y0 / n, y1 / n, y2 / n
    z0, z1, z2 = x1 * y2 - x2 * y1, x2 * y0 - x0 * y2, x0 * y1 - x1 * y0
    # columns x, y, z: m[i][j] = (x, y, z)[j][i]
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = x0, y0, z0, x1, y1, z1, x2, y2, z2
    tr = m00 + m11 + m22
    best = max(tr, m00, m11, m22)
    if best == tr:
        q = (1.0 + tr, m21 - m12, m02 - m20, m10 - m01)
    elif best == m00:
        q = (m21 - m12, 1.0 + m00 - m11 - m22, m01 + m10, m02 + m20)
    elif best == m11:
        q = (m02 - m20, m01 + m10, 1.0 - m00 + m11 - m22, m12 + m21)
    else:
        q = (m10 - m01, m02 + m20, m12 + m21, 1.0 - m00 - m11 + m22)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[0] < 0:
        n = -n
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
