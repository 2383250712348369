"""Rotations and coordinate conventions (core, no bpy)."""
import numpy as np

from avatargo_addon.core import rotations as rq
from avatargo_addon.core.conventions import (
    C,
    blender_to_vr_pos,
    blender_to_vr_quat,
    vr_to_blender_pos,
    vr_to_blender_quat,
)

rng = np.random.default_rng(7)


def random_quats(n):
    return rq.qnormalize(rng.normal(size=(n, 4)))


def test_quaternion_matrix_round_trip_and_rotation():
    q = random_quats(200)
    m = rq.qtomat(q)
    assert np.allclose(np.einsum("nij,nkj->nik", m, m), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(m), 1.0)
    back = rq.qfrommat(m)
    assert np.allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)
    v = rng.normal(size=(200, 3))
    assert np.allclose(rq.qrot(q, v), np.einsum("nij,nj->ni", m, v), atol=1e-12)


def test_product_composes_rotations():
    a, b = random_quats(50), random_quats(50)
    v = rng.normal(size=(50, 3))
    assert np.allclose(rq.qrot(rq.qmul(a, b), v), rq.qrot(a, rq.qrot(b, v)), atol=1e-12)
    assert np.allclose(rq.qmul(a, rq.qconj(a)), [1, 0, 0, 0], atol=1e-12)


def test_between_maps_directions_including_antiparallel():
    u = rng.normal(size=(100, 3))
    v = rng.normal(size=(100, 3))
    v[0] = -u[0]
    q = rq.qbetween(u, v)
    got = rq.qrot(q, u / np.linalg.norm(u, axis=1, keepdims=True))
    assert np.allclose(got, v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-9)


def test_slerp_endpoints_midpoint_and_pow():
    a, b = random_quats(20), random_quats(20)
    assert np.allclose(np.abs(np.sum(rq.qslerp(a, b, np.zeros(20)) * a, 1)), 1, atol=1e-9)
    assert np.allclose(np.abs(np.sum(rq.qslerp(a, b, np.ones(20)) * b, 1)), 1, atol=1e-9)
    mid = rq.qslerp(a, b, np.full(20, 0.5))
    rel = rq.qmul(rq.qconj(a), mid)
    full = rq.qmul(rq.qconj(a), b)
    assert np.allclose(rq.qangle(rel), rq.qangle(full) / 2, atol=1e-9)
    assert np.allclose(rq.qangle(rq.qpow(full, 0.25)), rq.qangle(full) / 4, atol=1e-9)


def test_continuity_removes_sign_flips():
    q = random_quats(1)[0]
    seq = np.array([q, -q, q, -q, -q])
    out = rq.qcontinuous(seq)
    assert np.all(np.sum(out[1:] * out[:-1], axis=1) > 0)
    assert np.allclose(np.abs(out), np.abs(seq))


def test_steamvr_to_blender_is_a_proper_rotation_matching_blender():
    import bpy  # noqa: F401  (bpy_extras comes with the bpy wheel)
    from bpy_extras.io_utils import axis_conversion

    m = np.array(axis_conversion(from_forward="-Z", from_up="Y", to_forward="Y", to_up="Z"))
    assert np.allclose(m, C)
    assert np.isclose(np.linalg.det(C), 1.0)
    p = rng.normal(size=(10, 3))
    assert np.allclose(vr_to_blender_pos(p), p @ C.T)
    assert np.allclose(blender_to_vr_pos(vr_to_blender_pos(p)), p)
    # a pose: R_b = C R_vr C^T
    q = random_quats(10)
    qb = vr_to_blender_quat(q)
    assert np.allclose(rq.qtomat(qb), C @ rq.qtomat(q) @ C.T, atol=1e-12)
    assert np.allclose(blender_to_vr_quat(qb), q)
    # SteamVR -Z forward and +Y up become Blender +Y forward and +Z up
    assert np.allclose(vr_to_blender_pos(np.array([0.0, 0.0, -1.0])), [0, 1, 0])
    assert np.allclose(vr_to_blender_pos(np.array([0.0, 1.0, 0.0])), [0, 0, 1])


def test_small_and_large_paths_agree():
    """One frame (the live case) takes a path with few numpy calls; it must equal the batch path."""
    for n in (1, 3, 50, 400):
        a, b = random_quats(n), random_quats(n)
        v = rng.normal(size=(n, 3))
        ref_mul = np.stack([rq.qmul(np.repeat(a[i:i + 1], 100, 0), np.repeat(b[i:i + 1], 100, 0))[0] for i in range(n)])
        ref_rot = np.stack([rq.qrot(np.repeat(a[i:i + 1], 100, 0), np.repeat(v[i:i + 1], 100, 0))[0] for i in range(n)])
        assert np.allclose(rq.qmul(a, b), ref_mul, atol=1e-12)
        assert np.allclose(rq.qrot(a, v), ref_rot, atol=1e-12)
    # broadcasting in the small path: one rotation applied to several vectors
    q = random_quats(1)[0]
    vs = rng.normal(size=(5, 3))
    assert np.allclose(rq.qrot(q, vs), vs @ rq.qtomat(q).T, atol=1e-12)
    assert np.allclose(rq.qmul(q, random_quats(5)).shape, (5, 4))
