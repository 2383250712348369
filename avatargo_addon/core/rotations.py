"""Quaternion and rotation helpers, vectorised over leading axes.

Conventions: quaternions are ``(w, x, y, z)``, unit, Hamilton product, active rotations
(``qrot(q, v)`` rotates the vector ``v``). Arrays carry any number of leading axes; the last axis
is 4 for quaternions, 3 for vectors and ``(3, 3)`` for matrices. Nothing here imports bpy.
"""
from __future__ import annotations

import numpy as np

_EPS = 1e-12
#: Small arrays (one frame, the live case) take a path with few numpy calls: products as one
#: outer product times a constant matrix. Large arrays (batch) take the component-wise path.
_SMALL = 256


def _product_tensor() -> tuple[np.ndarray, np.ndarray]:
    t = np.zeros((4, 4, 4))
    for i, j, k, s in ((0, 0, 0, 1), (1, 1, 0, -1), (2, 2, 0, -1), (3, 3, 0, -1), (0, 1, 1, 1), (1, 0, 1, 1), (2, 3, 1, 1),
                       (3, 2, 1, -1), (0, 2, 2, 1), (1, 3, 2, -1), (2, 0, 2, 1), (3, 1, 2, 1), (0, 3, 3, 1), (1, 2, 3, 1),
                       (2, 1, 3, -1), (3, 0, 3, 1)):
        t[i, j, k] = s
    # rotation matrix entries from q_i q_j: R = (q (x) q) @ r, laid out row-major (3 x 3)
    r = np.zeros((4, 4, 9))
    w, x, y, z = range(4)
    entries = {0: [(w, w, 1), (x, x, 1), (y, y, -1), (z, z, -1)], 1: [(x, y, 2), (w, z, -2)], 2: [(x, z, 2), (w, y, 2)],
               3: [(x, y, 2), (w, z, 2)], 4: [(w, w, 1), (x, x, -1), (y, y, 1), (z, z, -1)], 5: [(y, z, 2), (w, x, -2)],
               6: [(x, z, 2), (w, y, -2)], 7: [(y, z, 2), (w, x, 2)], 8: [(w, w, 1), (x, x, -1), (y, y, -1), (z, z, 1)]}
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


def qconj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion), (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def qnormalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions, (..., 4). Zero quaternions become identity."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    out = np.where(n > _EPS, q / np.maximum(n, _EPS), np.array([1.0, 0.0, 0.0, 0.0]))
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
    return np.stack((vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx)), axis=-1)


def qtomat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from unit quaternions (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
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
        m = m / np.where(np.abs(scale) > _EPS, scale, 1.0)
    # Shepperd's method: four candidate (unnormalised) quaternions and the diagonal terms that pick
    # the best conditioned one are all linear in the nine entries (plus 1): one matrix product.
    flat = np.concatenate((m.reshape(m.shape[:-2] + (9,)), np.ones(m.shape[:-2] + (1,))), axis=-1)
    both = flat @ _SHEPPERD
    cand = both[..., :16].reshape(m.shape[:-2] + (4, 4))
    pick = np.argmax(both[..., 16:], axis=-1)
    q = np.take_along_axis(cand, pick[..., None, None], axis=-2)[..., 0, :]
    q = qnormalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def _shepperd() -> np.ndarray:
    w = np.zeros((10, 20))
    e = lambda i, j: 3 * i + j  # noqa: E731  (row-major index of m[i, j])
    one = 9
    rows = [  # candidate k: 4 components, each a list of (entry, sign)
        [[(one, 1), (e(0, 0), 1), (e(1, 1), 1), (e(2, 2), 1)], [(e(2, 1), 1), (e(1, 2), -1)], [(e(0, 2), 1), (e(2, 0), -1)], [(e(1, 0), 1), (e(0, 1), -1)]],
        [[(e(2, 1), 1), (e(1, 2), -1)], [(one, 1), (e(0, 0), 1), (e(1, 1), -1), (e(2, 2), -1)], [(e(0, 1), 1), (e(1, 0), 1)], [(e(0, 2), 1), (e(2, 0), 1)]],
        [[(e(0, 2), 1), (e(2, 0), -1)], [(e(0, 1), 1), (e(1, 0), 1)], [(one, 1), (e(0, 0), -1), (e(1, 1), 1), (e(2, 2), -1)], [(e(1, 2), 1), (e(2, 1), 1)]],
        [[(e(1, 0), 1), (e(0, 1), -1)], [(e(0, 2), 1), (e(2, 0), 1)], [(e(1, 2), 1), (e(2, 1), 1)], [(one, 1), (e(0, 0), -1), (e(1, 1), -1), (e(2, 2), 1)]],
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
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = axis / np.maximum(n, _EPS)
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate((np.cos(half), np.sin(half) * axis), axis=-1)


def qbetween(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Shortest-arc rotation taking direction ``u`` onto direction ``v``, (..., 3) -> (..., 4).

    Antiparallel inputs rotate by 180 degrees about an axis perpendicular to ``u``.
    """
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), _EPS)
    v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), _EPS)
    d = np.sum(u * v, axis=-1, keepdims=True)
    c = cross(u, v)
    q = np.concatenate((1.0 + d, c), axis=-1)
    # antiparallel: any axis perpendicular to u
    anti = (1.0 + d[..., 0]) < 1e-9
    if np.any(anti):
        alt = np.cross(u, np.array([1.0, 0.0, 0.0]))
        small = np.linalg.norm(alt, axis=-1) < 1e-6
        alt = np.where(small[..., None], np.cross(u, np.array([0.0, 1.0, 0.0])), alt)
        q = np.where(anti[..., None], np.concatenate((np.zeros_like(d), alt), axis=-1), q)
    return qnormalize(q)


def qangle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in radians, in [0, pi], (..., 4) -> (...)."""
    q = np.asarray(q, dtype=np.float64)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def qpow(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``q`` raised to the (real) power ``t``: the same axis, ``t`` times the angle."""
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    ang = qangle(q)
    axis = q[..., 1:]
    return qfrom_axis_angle(axis, ang * np.asarray(t, dtype=np.float64))


def qslerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation from ``a`` to ``b`` (..., 4) at ``t`` (...) along the short arc."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)[..., None]
    d = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(d < 0, -b, b)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(theta)
    near = s < 1e-6
    safe_s = np.where(near, 1.0, s)
    wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe_s)
    wb = np.where(near, t, np.sin(t * theta) / safe_s)
    return qnormalize(wa * a + wb * b)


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
    """Quaternion of the right-handed frame whose columns are ``x``, ``y`` and ``x × y``.

    ``y`` is orthogonalised against ``x`` first. Shapes (..., 3) -> (..., 4).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    x = x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), _EPS)
    y = y - np.sum(y * x, axis=-1, keepdims=True) * x
    y = y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), _EPS)
    z = cross(x, y)
    return qfrommat(np.stack((x, y, z), axis=-1), orthonormal=True)
