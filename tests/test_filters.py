"""The One Euro filter: less jitter holding still, little lag moving fast, rotations on the manifold,
and the same samples filtered the same way in batch and live."""
import numpy as np
import pytest
from conftest import RIGS, run_cli

from avatargo_addon.core import rotations as rq
from avatargo_addon.core.errors import AvatarGoError
from avatargo_addon.core.filters import PRESETS, OneEuro, filter_samples, filter_track, parse_filter
from avatargo_addon.core.logio import DeviceTrack


def _track(t, p, q):
    return DeviceTrack(id="d", cls="tracker", role="", t=t, p=p, q=q, valid=np.ones(t.size, bool))


def test_holding_still_the_jitter_goes_moving_fast_the_lag_is_small():
    rng = np.random.default_rng(0)
    t = np.arange(0, 10, 1 / 90)
    still = np.zeros((t.size, 3)) + rng.normal(0, 0.002, (t.size, 3))
    q = np.tile(rq.IDENTITY, (t.size, 1))
    f = filter_track(_track(t, still, q), PRESETS["smooth"])
    assert np.std(f.p[90:], axis=0).max() < 0.35 * 0.002  # jitter down by 3x or more
    # a hand sweeping at 2 m/s: the smooth preset lags by a few ms, not the 160 ms of a 1 Hz low-pass
    moving = np.stack([2.0 * t, 0 * t, 0 * t], 1)
    f = filter_track(_track(t, moving, q), PRESETS["smooth"])
    lag_s = (moving[-1, 0] - f.p[-1, 0]) / 2.0
    assert 0.0 < lag_s < 0.02


def test_rotations_are_filtered_on_the_manifold_whatever_the_frame_or_the_sign():
    rng = np.random.default_rng(1)
    t = np.arange(0, 3, 1 / 90)
    axis = np.array([0.3, -0.5, 0.8])
    q = rq.qfrom_axis_angle(np.broadcast_to(axis, (t.size, 3)), 1.5 * t)  # turning at 1.5 rad/s
    noise = rq.qfrom_axis_angle(rng.normal(size=(t.size, 3)), np.radians(rng.normal(0, 0.5, t.size)))
    qn = rq.qmul(noise, q)
    params = PRESETS["responsive"]
    a = filter_track(_track(t, np.zeros((t.size, 3)), qn), params).q
    assert np.allclose(np.linalg.norm(a, axis=1), 1.0)
    # the sign of an input quaternion does not matter
    flip = np.where(rng.random(t.size) < 0.5, -1.0, 1.0)[:, None]
    b = filter_track(_track(t, np.zeros((t.size, 3)), qn * flip), params).q
    assert np.abs(np.abs(np.sum(a * b, axis=1)) - 1.0).max() < 1e-12
    # nor the frame it is expressed in (the same room seen turned)
    R = rq.qfrom_axis_angle(np.array([1.0, 2.0, 0.5]), np.array(2.0))
    c = filter_track(_track(t, np.zeros((t.size, 3)), rq.qmul(R, qn)), params).q
    assert np.abs(np.abs(np.sum(rq.qmul(R, a) * c, axis=1)) - 1.0).max() < 1e-12
    # and it smooths: less frame-to-frame angular jitter than the input, following the turn
    def jitter(x):
        return np.std(rq.qangle(rq.qmul(rq.qconj(x[:-1]), x[1:])))
    assert jitter(a[30:]) < jitter(qn[30:])
    smooth = filter_track(_track(t, np.zeros((t.size, 3)), qn), PRESETS["smooth"]).q
    assert jitter(smooth[30:]) < 0.5 * jitter(qn[30:])
    for x in (a, smooth):  # following the turn
        assert np.degrees(rq.qangle(rq.qmul(rq.qconj(x[-1]), q[-1]))) < 5.0


def test_batch_and_live_filter_the_same_samples_the_same_way():
    rng = np.random.default_rng(2)
    t = np.sort(rng.uniform(0, 5, 400))
    p = np.cumsum(rng.normal(0, 0.01, (400, 3)), axis=0)
    q = rq.qnormalize(rng.normal(size=(400, 4)))
    f = filter_track(_track(t, p, q), PRESETS["smooth"])
    states: dict = {}
    lp, lq = [], []
    for chunk in np.array_split(np.arange(400), 37):  # ticks of a few samples each
        a, b = filter_samples(states, PRESETS["smooth"], t[chunk], np.zeros(chunk.size, int), p[chunk], q[chunk],
                              np.ones(chunk.size, bool))
        lp.append(a)
        lq.append(b)
    assert np.array_equal(np.concatenate(lp), f.p) and np.array_equal(np.concatenate(lq), f.q)


def test_filter_flags():
    assert parse_filter("off") is None and parse_filter("smooth") == PRESETS["smooth"]
    assert parse_filter("2,0.5,1") == OneEuro(2.0, 0.5, 1.0)
    for bad in ("1,2", "0,1,1", "nan,1,1", "1,-1,1", "fast"):
        with pytest.raises(AvatarGoError, match="--filter"):
            parse_filter(bad)


def test_a_filtered_copy_is_what_the_solve_samples():
    """A track already sampled in Blender space (its conversion cached) and then filtered: the copy's
    Blender-space samples are the filtered ones, not the cached raw ones."""
    rng = np.random.default_rng(3)
    t = np.arange(0, 4, 1 / 90)
    raw = _track(t, rng.normal(0, 0.002, (t.size, 3)), np.tile(rq.IDENTITY, (t.size, 1)))
    before = raw.in_blender().p.copy()
    f = filter_track(raw, PRESETS["smooth"])
    assert np.abs(f.in_blender().p - before).max() > 1e-4  # it moved
    assert np.std(f.in_blender().p[90:], axis=0).max() < 0.5 * np.std(before[90:], axis=0).min()
    assert np.array_equal(raw.in_blender().p, before)  # the raw track is untouched


def _root_jitter(path) -> float:
    """RMS of the second difference of a BVH's root position channels (its first three)."""
    text = path.read_text()
    rows = [ln.split()[:3] for ln in text[text.index("Frame Time"):].splitlines()[1:] if ln.strip()]
    m = np.array(rows, dtype=float)
    return float(np.sqrt(np.mean(np.diff(m, 2, axis=0) ** 2)))


def test_retarget_with_a_filter(tmp_path, cmu_clip, performer_avatar):
    from avatargo_addon.core.logio import write_log
    from avatargo_addon.core.walkin import walk_in_log

    noisy = tmp_path / "noisy.csv"  # the trackers' 2 mm of noise
    write_log(noisy, walk_in_log(cmu_clip, performer_avatar[1], scale=1.0, seed=3, max_seconds=12.0, noise_mm=2.0))
    rep = tmp_path / "r.json"
    r = run_cli("retarget", RIGS["mixamo"], str(noisy), "-o", str(tmp_path / "o.bvh"), "--filter", "smooth",
                "--fps", "90", "--report", str(rep))
    assert r.returncode == 0, r.stderr
    assert "filtered every device (One Euro: min_cutoff 1 Hz" in r.stderr
    # the filter is applied, not just announced: the baked root moves far more smoothly than without it
    r = run_cli("retarget", RIGS["mixamo"], str(noisy), "-o", str(tmp_path / "n.bvh"), "--fps", "90", "-q")
    assert r.returncode == 0, r.stderr
    ratio = _root_jitter(tmp_path / "o.bvh") / _root_jitter(tmp_path / "n.bvh")
    assert ratio < 0.6, ratio  # measured 0.27
    r = run_cli("retarget", RIGS["mixamo"], str(noisy), "-o", str(tmp_path / "p.bvh"), "--filter", "1,2")
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("avatargo: error: --filter 1,2")
