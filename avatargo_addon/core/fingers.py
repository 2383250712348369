"""Finger grip (paper 3.4, "Fingers IK"): every finger closes onto the controller's capsule (no bpy).

Each finger has up to three joints; joint ``j`` of finger ``f`` turns about its axis by
``theta_lo + t[f, j] * theta_range`` from the rest pose, which is the slerp from the open pose to the
closed one (eq. 7's interpolation factors ``t`` in [0, 1]; open is the rig's rest fingers, the thumb a
little extended). The axes come from the hand's geometry (palm normal, finger
direction, side), never from the bones' local axes, so any bone roll works. Everything is expressed
in the *hand frame*: the hand bone's reference orientation, its head at the origin.

The cost of a finger is eq. 6: the capsule SDF (eq. 5, radius plus a finger thickness) at the
points the finger's joints move (the middle and distal joints and the fingertip); a negative
distance is multiplied by the penalty factor before taking its absolute value (the kink smoothed
over a fraction of a millimetre). Two planes keep the
hand on the controller the way it is held: the four fingers stay below the separator plane (on the
handle, off the trackpad) and the thumb stays in the controller's mid-plane, on top. When the log
carries a trigger value, the index finger rests on the trigger: released, the trigger holds the
fingertip off the handle; pressed, the finger curls onto the handle.

Two descents minimise it, both vectorised over frames, hands and fingers:

* ``"paper"``: eq. 7 with a forward-difference gradient, one step per joint per tick, proximal to
  distal, a finger skipped once its cost is below 0.001 (the original's constants). Kept as the
  reference and as the benchmark's baseline.
* ``"gauss-newton"`` (the default): the same residuals with their analytic Jacobian (every point is
  a sum of constant vectors weighted by cos and sin of the joint angles), damped Gauss-Newton steps
  on each finger's 3 x 3 system with the joints at a limit held out, several per call, stopping once
  a step promises almost nothing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import rotations as rq
from .conventions import vr_to_blender_pos
from .errors import ControllerError
from .humanoid import FINGERS, SIDES

NJ = 3  # joints per finger

#: default closing angle of every non-thumb joint (degrees); ``--finger-curl`` changes it
CURL_DEG = 110.0
#: the thumb's own limits (degrees from its rest pose) for its three joints: palmar abduction at the
#: base (towards the front of the palm), then flexion towards the little finger; its open pose is the
#: low end (the thumb a little extended), its closed pose the high end
THUMB_DEG = ((-40.0, 40.0), (-35.0, 55.0), (-20.0, 75.0))
#: eq. 6: negative distances count this many times (the original used 2; 4 keeps joints within 1 mm of the surface)
PENALTY = 4.0
THICKNESS = 0.005  # finger radius added to the capsule (metres): the joints are on the bone axis
TIP_FRACTION = 0.75  # the fingertip pad: this fraction of the distal bone's length along it
SEPARATOR_WEIGHT = 1.0
#: how much of a released trigger's lift each index point takes (middle joint, distal joint, fingertip)
TRIGGER_SHARE = np.array([0.0, 0.5, 1.0])
SMOOTH = 3e-4  # metres: the width over which the penalty and the separator's hinge are smoothed
THUMB_PLANE_WEIGHT = 0.15
MIN_GAIN = 1e-9  # m^2: a frame stops once a step promises less than this off its cost
CONVERGE_ITERATIONS = 50  # steps at most to solve a grip from open fingers to convergence
DAMPING = 4e-4  # Levenberg damping (m^2 per unit t^2): keeps the steps short where a point cannot reach


# --------------------------------------------------------------------------------------------------
# controllers


@dataclass(frozen=True)
class ControllerModel:
    """A controller's handle as a capsule, in the log's device frame converted to Blender device
    axes (+X right, +Y forward, +Z up; see :mod:`.conventions`). Lengths in metres.

    The trigger is under the top of the handle: the grip puts the index finger level with it
    (``trigger_along`` from ``a`` along the handle); released, it holds the index fingertip
    ``trigger_travel`` off the handle, fully pressed the fingertip is on the handle."""

    name: str
    label: str
    a: np.ndarray  # capsule end near the tracking head (top of the handle)
    b: np.ndarray  # capsule end at the bottom of the handle
    radius: float
    trigger_along: float
    trigger_travel: float
    source: str

    @property
    def axis(self) -> np.ndarray:
        d = self.b - self.a
        return d / np.linalg.norm(d)


def _ovr(*xyz: float) -> np.ndarray:
    """A point in OpenVR's native device frame (-Z forward, +Y up) -> Blender device axes."""
    return vr_to_blender_pos(np.array(xyz, dtype=np.float64))


CONTROLLERS: dict[str, ControllerModel] = {
    "vive_wand": ControllerModel(
        "vive_wand",
        "HTC Vive wand",
        _ovr(0.0, -0.01, 0.02),
        _ovr(0.0, -0.015, 0.16),
        0.02,
        0.015,
        0.012,
        "capsule of the original AvatarGo (Unity), converted to OpenVR's raw pose frame; trigger estimated",
    ),
    "index": ControllerModel(
        "index",
        "Valve Index controller",
        _ovr(0.0, -0.012, 0.035),
        _ovr(0.0, -0.004, 0.135),
        0.018,
        0.012,
        0.010,
        "estimated from the SteamVR render model (trigger pivot about 5 cm behind the raw origin) and the "
        "handle's size; approximate",
    ),
    "quest_touch": ControllerModel(
        "quest_touch",
        "Meta Quest Touch",
        _ovr(0.0, -0.020, 0.025),
        _ovr(0.0, -0.035, 0.115),
        0.019,
        0.010,
        0.010,
        "estimated from the controller's size; approximate",
    ),
}
DEFAULT_CONTROLLER = "vive_wand"


def controller_for(name: str | None, where: str = "") -> ControllerModel:
    """The controller model called ``name`` (aliases and case allowed; None: the default). An
    unknown name raises :class:`ControllerError`, its message starting with ``where`` when given."""
    key = (name or DEFAULT_CONTROLLER).strip().lower().replace("-", "_").replace(" ", "_")
    aliases = {
        "vive": "vive_wand",
        "htc_vive": "vive_wand",
        "wand": "vive_wand",
        "knuckles": "index",
        "valve_index": "index",
        "quest": "quest_touch",
        "touch": "quest_touch",
        "oculus_touch": "quest_touch",
    }
    key = aliases.get(key, key)
    if key not in CONTROLLERS:
        raise ControllerError(
            f"{where + ': ' if where else ''}unknown controller model '{name}' (known: {', '.join(CONTROLLERS)})"
        )
    return CONTROLLERS[key]


# --------------------------------------------------------------------------------------------------
# the hand model


@dataclass
class Hands:
    """Both hands' fingers in their hand frames, as N = hands x 5 fingers of 3 joints each.

    Each finger turns about a *base* axis at its first joint and about a *chain* axis at its other
    two (for the four fingers both are the same flexion axis; the thumb's base axis is its
    opposition). A finger with fewer than three bones has zero-range joints at the end; a missing
    finger has all three at zero range (``present`` False).
    """

    sides: tuple[str, ...]
    hand_bones: np.ndarray  # (H,) the hand bone of each side
    finger_hand: np.ndarray  # (N,) which hand each finger belongs to
    kind: np.ndarray  # (N,) 0 thumb, 1 index, ... 4 little
    bones: np.ndarray  # (N, 3) bone index per joint, -1 when padded
    present: np.ndarray  # (N,) bool
    pivot: np.ndarray  # (N, 3) first joint (hand frame, metres)
    seg: np.ndarray  # (N, 3, 3) open-pose vectors joint1->joint2, joint2->joint3, joint3->tip
    axis: np.ndarray  # (N, 3, 3) rotation axis per joint in the open pose (hand frame)
    theta_lo: np.ndarray  # (N, 3) radians: the open pose's angle from the rest pose (0 but the thumb)
    theta_range: np.ndarray  # (N, 3) radians: closed minus open; 0 for padded joints
    axis_local: np.ndarray  # (N, 3, 3) the same axes in each bone's own rest frame
    palm_normal: np.ndarray  # (H, 3) out of the palm
    finger_dir: np.ndarray  # (H, 3) wrist -> knuckles
    knuckle_dir: np.ndarray  # (H, 3) little -> index knuckle (towards the thumb side)
    knuckles: np.ndarray  # (H, 3) mean of the four fingers' first joints
    index_knuckle: np.ndarray  # (H, 3)
    scale: float = 1.0
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.live = self.theta_range > 0
        self._feat_arg, self._feat_off, self._coef = _feature_tables(self)
        #: the share of a released trigger's travel each moved point keeps off the handle
        self.lift_share = TRIGGER_SHARE * (self.kind == 1)[:, None]
        thumb = (self.kind == 0)[:, None]
        w_sep = np.where(thumb, 0.0, SEPARATOR_WEIGHT) * self.live
        self._w_side = np.where(thumb, THUMB_PLANE_WEIGHT * np.array([0.0, 1.0, 1.0]), 0.0) * self.live
        # the smoothed rows of _residuals: distances (3), then heights above the separator (3)
        live = self.live.astype(np.float64)
        self._k6 = np.concatenate((np.full(live.shape, 1.0 / SMOOTH), np.full(live.shape, -1.0 / SMOOTH)), axis=-1)
        self._a6 = np.concatenate((live, np.zeros(live.shape)), axis=-1)
        self._b6 = np.concatenate(((PENALTY - 1.0) * live, w_sep), axis=-1)

    @property
    def joint_bones(self) -> np.ndarray:
        """Bones the grip turns, flattened in (finger, joint) order (padding dropped)."""
        return self.bones[self.bones >= 0]

    @property
    def n(self) -> int:
        return len(self.kind)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


#: the most a fingertip bone may point away from the finger's line before its own direction is
#: not believed: the open hand's fingers are nearly straight, so a distal bone pointing sideways
#: is a bone axis the importer got wrong (an FBX written with X- or Z-along bones read as Y-along)
TIP_MAX_DEG = 45.0


def _tip_direction(own: np.ndarray, along: np.ndarray) -> np.ndarray:
    """The fingertip bone's direction (unit, hand frame): its own ``own``, or the finger's line
    ``along`` (the previous segment, or the hand to the knuckle) when ``own`` turns more than
    :data:`TIP_MAX_DEG` away from it."""
    a = _unit(along)
    return own if float(own @ a) >= math.cos(math.radians(TIP_MAX_DEG)) else a


def build_hands(
    rig,
    ref_pos: np.ndarray,
    ref_rot: np.ndarray,
    scale: float = 1.0,
    curl_deg: float = CURL_DEG,
    thumb_deg: tuple[tuple[float, float], ...] = THUMB_DEG,
) -> Hands | None:
    """The hand model from the humanoid mapping and a reference pose (world heads ``ref_pos`` and
    orientations ``ref_rot``, e.g. the placed T-pose mannequin; the fingers are open there).
    ``scale`` is the factor from the rig's rest lengths to the reference (calibration scale).
    Returns None when neither hand has a usable finger; :attr:`Hands.notes` says what was skipped."""
    fingers = rig.hmap.fingers if rig.hmap else {}
    length = np.linalg.norm(rig.rest_tails - rig.rest_pos, axis=-1) * scale
    rows: list[dict] = []
    per_hand: list[tuple] = []
    notes: list[str] = []
    for side in SIDES:
        if not fingers.get(side) or not rig.has(f"{side}_hand"):
            notes.append(f"{side} hand: no finger bones")
            continue
        hb = rig.idx(f"{side}_hand")
        qh = ref_rot[hb]

        def to_h(p: np.ndarray, qh: np.ndarray = qh, hb: int = hb) -> np.ndarray:
            return rq.qrot(rq.qconj(qh), p - ref_pos[hb])

        chains = {}
        for f, name in enumerate(FINGERS):
            ch = list(fingers[side].get(name, []))
            if len(ch) > NJ:  # a metacarpal in the chain stays with the hand
                ch = ch[-NJ:]
            if ch:
                chains[f] = ch
        four = [f for f in (1, 2, 3, 4) if f in chains]
        missing = [FINGERS[f] for f in range(5) if f not in chains]
        if not four or (len(four) < 2 and 0 not in chains):
            notes.append(f"{side} hand: too few finger bones to find the palm; grip skipped")
            continue
        if missing:
            notes.append(f"{side} hand: no {', '.join(missing)} bones")
        mcp = {f: to_h(ref_pos[chains[f][0]]) for f in chains}
        kn = np.mean([mcp[f] for f in four], axis=0)
        D = _unit(kn)
        K = mcp[four[0]] - mcp[four[-1]] if len(four) >= 2 else mcp[0] - mcp[four[0]]
        K = _unit(K - (K @ D) * D)
        n = _unit(np.cross(K, D) if side == "right" else np.cross(D, K))
        h = len(per_hand)
        per_hand.append((side, hb, n, D, K, kn, mcp[four[0]]))
        for f in range(5):
            row: dict[str, Any] = {
                "hand": h,
                "kind": f,
                "bones": [-1] * NJ,
                "pivot": np.zeros(3),
                "seg": np.zeros((NJ, 3)),
                "axis": np.tile([1.0, 0.0, 0.0], (NJ, 1)),
                "lo": np.zeros(NJ),
                "range": np.zeros(NJ),
                "axis_local": np.tile([1.0, 0.0, 0.0], (NJ, 1)),
                "present": f in chains,
            }
            if f in chains:
                ch = chains[f]
                heads = np.array([to_h(ref_pos[b]) for b in ch])
                last = ch[-1]
                tip_dir = _tip_direction(rq.qrot(rq.qconj(qh), rq.qrot(ref_rot[last], np.array([0.0, 1.0, 0.0]))),
                                         heads[-1] - heads[-2] if len(heads) > 1 else heads[-1])
                pts = np.vstack((heads, heads[-1] + TIP_FRACTION * length[last] * tip_dir))  # joints, tip
                k = len(ch)
                d = _unit(pts[1] - pts[0])
                flex = _unit(np.cross(d, n - (n @ d) * d))  # turns the finger towards the palm
                if f == 0:
                    # thumb: the base swings in front of the palm (opposition), the other joints
                    # curl towards the little finger's knuckle
                    target = mcp[four[-1]] - pts[0]
                    w = _unit(target - (target @ d) * d)
                    curl = _unit(np.cross(d, w))
                    axes = [flex, curl, curl]
                    lims = np.radians(np.asarray(thumb_deg, dtype=np.float64))
                else:
                    axes = [flex, flex, flex]
                    lims = np.radians(np.array([(0.0, curl_deg)] * NJ))
                row["pivot"] = pts[0]
                for j in range(NJ):
                    row["axis"][j] = axes[j]
                    row["axis_local"][j] = rq.qrot(rq.qconj(ref_rot[ch[min(j, k - 1)]]), rq.qrot(qh, axes[j]))
                for j in range(k):
                    row["bones"][j] = ch[j]
                    row["seg"][j] = pts[j + 1] - pts[j]
                    row["lo"][j] = lims[j][0]
                    row["range"][j] = lims[j][1] - lims[j][0]
            rows.append(row)
    if not per_hand:
        return None
    def st(key: str) -> np.ndarray:
        return np.array([r[key] for r in rows])

    def ph(i: int) -> np.ndarray:
        return np.array([p[i] for p in per_hand])

    return Hands(
        sides=tuple(p[0] for p in per_hand),
        hand_bones=np.array([p[1] for p in per_hand], dtype=np.int64),
        finger_hand=st("hand").astype(np.int64),
        kind=st("kind").astype(np.int64),
        bones=st("bones").astype(np.int64),
        present=st("present").astype(bool),
        pivot=st("pivot"),
        seg=st("seg"),
        axis=st("axis"),
        theta_lo=st("lo"),
        theta_range=st("range"),
        axis_local=st("axis_local"),
        palm_normal=ph(2),
        finger_dir=ph(3),
        knuckle_dir=ph(4),
        knuckles=ph(5),
        index_knuckle=ph(6),
        scale=scale,
        notes=notes,
    )


# --------------------------------------------------------------------------------------------------
# where a controller sits in a hand


GRIP_PROXIMAL = 0.012  # the handle's axis is this far towards the wrist from the knuckles
PALM_DEPTH = 0.013  # knuckle joint centre to the skin of the palm


def grip_frame(
    K: np.ndarray, D: np.ndarray, n: np.ndarray, knuckles: np.ndarray, index_knuckle: np.ndarray, ctrl: ControllerModel
) -> tuple[np.ndarray, np.ndarray]:
    """The controller pose (position, quaternion) in a hand frame for a natural power grip: the
    handle under the palm along the knuckle line, its top towards the index, the trackpad facing
    the wrist, the index finger level with the trigger. ``K`` little->index, ``D`` wrist->knuckles,
    ``n`` out of the palm, ``knuckles`` the knuckle line's centre, all in the hand frame."""
    h_dev = ctrl.axis  # top -> bottom of the handle, device frame
    up_dev = np.array([0.0, 0.0, 1.0])
    u_dev = _unit(up_dev - (up_dev @ h_dev) * h_dev)
    src = np.stack((h_dev, u_dev, np.cross(h_dev, u_dev)), axis=-1)
    u_hand = _unit(-D - (-D @ K) * K)
    dst = np.stack((-K, u_hand, np.cross(-K, u_hand)), axis=-1)
    R = dst @ src.T
    # the handle's axis: under the palm, a little towards the wrist from the knuckles
    axis_pt = knuckles - GRIP_PROXIMAL * D + (ctrl.radius + PALM_DEPTH) * n
    # along it: the trigger level with the index knuckle
    along_trig = ctrl.trigger_along
    along_index = (index_knuckle - knuckles) @ -K  # (negative: the index is towards the top)
    handle_pt = ctrl.a + (along_trig - along_index) * h_dev
    return axis_pt - R @ handle_pt, rq.qfrommat(R)


def grip_in_hands(hands: Hands, ctrl: ControllerModel) -> tuple[np.ndarray, np.ndarray]:
    """(H, 3), (H, 4): :func:`grip_frame` for each hand of the model."""
    out = [
        grip_frame(
            hands.knuckle_dir[h],
            hands.finger_dir[h],
            hands.palm_normal[h],
            hands.knuckles[h],
            hands.index_knuckle[h],
            ctrl,
        )
        for h in range(len(hands.sides))
    ]
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


# --------------------------------------------------------------------------------------------------
# forward kinematics, residuals, Jacobian


def angles(hands: Hands, t: np.ndarray) -> np.ndarray:
    """Joint angles (radians from the rest pose) for interpolation factors ``t`` in [0, 1]."""
    return hands.theta_lo + t * hands.theta_range


def _feature_tables(hands: Hands) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constants of :func:`_kinematics`.

    The first joint turns the finger by R1 = A + cos(t1) B + sin(t1) K about its base axis (A the
    axis' outer product, B = I - A, K its cross-product matrix); the other two turn about the chain
    axis by the cumulated angles phi2 = t2, phi3 = t2 + t3, so in R1's frame each point is a constant
    vector plus cos/sin(phi) times constant vectors. Hence every moved point, and its derivative by
    each joint angle, is ``u (x) v`` (u = [1, cos t1, sin t1], v = [1, cos phi2, sin phi2, cos phi3,
    sin phi3], or their derivatives) times one constant (15 x 9) matrix per finger. All four rows
    (the points, then d/dt1, d/dt2, d/dt3) come from cosines of affine functions of ``t``:
    cos(x), sin(x) = cos(x - pi/2), -sin(x) = cos(x + pi/2), 1 = cos(0), 0 = cos(pi/2)."""
    N = len(hands.kind)
    h = 0.5 * np.pi
    # 32 cosine arguments: U (4 rows x 3) then V (4 rows x 5); each is k1*t1 + k2*phi2 + k3*phi3 + off
    k = np.zeros((32, 3))
    off = np.zeros(32)
    u_rows = [
        [(None, 0.0), (0, 0.0), (0, -h)],
        [(None, h), (0, h), (0, 0.0)],
        [(None, 0.0), (0, 0.0), (0, -h)],
        [(None, 0.0), (0, 0.0), (0, -h)],
    ]
    v0 = [(None, 0.0), (1, 0.0), (1, -h), (2, 0.0), (2, -h)]
    v_rows = [
        v0,
        v0,
        [(None, h), (1, h), (1, 0.0), (2, h), (2, 0.0)],
        [(None, h), (None, h), (None, h), (2, h), (2, 0.0)],
    ]
    i = 0
    for rows in (u_rows, v_rows):
        for row in rows:
            for which, o in row:
                if which is not None:
                    k[i, which] = 1.0
                off[i] = o
                i += 1
    # x = (t1, phi2, phi3) = lo' + t @ L with phi3 = t2 + t3 (angles = lo + t * range)
    lo, rg = hands.theta_lo, hands.theta_range
    L = np.zeros((N, 3, 3))
    L[:, 0, 0] = rg[:, 0]
    L[:, 1, 1] = L[:, 1, 2] = rg[:, 1]
    L[:, 2, 2] = rg[:, 2]
    x0 = np.stack((lo[:, 0], lo[:, 1], lo[:, 1] + lo[:, 2]), axis=-1)
    arg = L @ k.T  # (N, 3, 32)
    arg_off = x0 @ k.T + off  # (N, 32)
    # constant vectors: q_k in R1's frame as coefficients of v, then A, B, K applied for u
    a1, a2 = hands.axis[:, 0], hands.axis[:, 1]
    seg = hands.seg
    par = np.sum(seg[:, 1:] * a2[:, None], axis=-1, keepdims=True) * a2[:, None]
    perp = seg[:, 1:] - par
    cr = np.cross(a2[:, None], seg[:, 1:])
    Q = np.zeros((N, 5, 3, 3))  # (v feature, point, xyz)
    Q[:, 0, 0] = seg[:, 0]
    Q[:, 0, 1] = seg[:, 0] + par[:, 0]
    Q[:, 0, 2] = seg[:, 0] + par[:, 0] + par[:, 1]
    Q[:, 1, 1:] = perp[:, 0, None]
    Q[:, 2, 1:] = cr[:, 0, None]
    Q[:, 3, 2] = perp[:, 1]
    Q[:, 4, 2] = cr[:, 1]
    A = a1[:, :, None] * a1[:, None, :]
    Kx = np.zeros((N, 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -a1[:, 2], a1[:, 1], -a1[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = a1[:, 2], -a1[:, 1], a1[:, 0]
    M = np.stack((A, np.eye(3) - A, Kx), axis=1)  # (N, 3 u, 3, 3)
    C = np.einsum("nuij,nvkj->nuvki", M, Q).reshape(N, 15, 9)
    return arg, arg_off, C


_EYE3 = np.eye(3)


def _kinematics(hands: Hands, t: np.ndarray, want_grad: bool, tables: tuple[np.ndarray, np.ndarray] | None = None):
    """``t`` (F, N, 3) -> the moved points (F, N, 3, 3) (joint 2, joint 3, fingertip) and, with
    ``want_grad``, their derivatives by ``t`` as (F, N, 3 joints, 3 points, 3). See
    :func:`_feature_tables`: one matrix product per finger, a dozen numpy calls in all. With
    ``tables`` (:meth:`GripTarget.cap_tables`) the results come out in the capsule's frame."""
    F, N = t.shape[0], t.shape[1]
    cosv = np.cos((t[:, :, None, :] @ hands._feat_arg)[:, :, 0] + hands._feat_off)  # (F, N, 32)
    U = cosv[..., :12].reshape(F, N, 4, 3, 1)
    V = cosv[..., 12:].reshape(F, N, 4, 1, 5)
    coef, pivot = (hands._coef, hands.pivot) if tables is None else tables
    out = (U * V).reshape(F, N, 4, 15) @ coef  # (F, N, 4, 9)
    pts = pivot[:, None, :] + out[:, :, 0].reshape(F, N, 3, 3)
    if not want_grad:
        return pts, None
    return pts, (out[:, :, 1:] * hands.theta_range[:, :, None]).reshape(F, N, 3, 3, 3)


def finger_points(hands: Hands, t: np.ndarray) -> np.ndarray:
    """(..., N, 3) factors -> (..., N, 3, 3) moved points (joint 2, joint 3, fingertip), hand frame."""
    t = np.asarray(t, dtype=np.float64)
    lead = t.shape[:-2]
    pts, _ = _kinematics(hands, t.reshape((-1,) + t.shape[-2:]), False)
    return pts.reshape(lead + pts.shape[-3:])


@dataclass
class GripTarget:
    """The controller per frame and finger: its origin (F, N, 3) and axes (F, N, 3, 3: columns
    right, forward, up) in the finger's hand frame, the capsule in the controller's own frame, and
    how far off the handle each moved point should stay (F, N, 3): zero but for the index finger
    while the trigger is not fully pressed."""

    origin: np.ndarray
    axes: np.ndarray
    ctrl: ControllerModel
    lift: np.ndarray
    const: bool = False  # the same controller pose in every frame (the live and batch solves)

    def __post_init__(self) -> None:
        self._tables: tuple[np.ndarray, np.ndarray] | None = None
        c = self.ctrl
        self.radius = c.radius + THICKNESS
        self.a_c = np.asarray(c.a, dtype=np.float64)
        self.ab_c = np.asarray(c.b, dtype=np.float64) - self.a_c
        # the capsule's own frame: origin at a, y along a -> b, x the device's right (the capsule lies
        # in the device's mid-plane x = 0), in which the SDF needs no projection
        y = self.ab_c / np.linalg.norm(self.ab_c)
        x = np.array([1.0, 0.0, 0.0])
        cap = np.stack((x, y, np.cross(x, y)), axis=-1)  # columns, device frame
        self.length = float(np.linalg.norm(self.ab_c))
        self.up_cap = cap.T @ np.array([0.0, 0.0, 1.0])  # the device's up in the capsule frame
        self.up0 = float(self.a_c[2])
        self.origin_cap = self.origin + self.axes @ self.a_c
        self.axes_cap = self.axes @ cap
        self.rl = self.radius + self.lift

    def take(self, idx) -> GripTarget:
        if self.const:
            return self.with_lift(self.lift[idx], self.origin[idx], self.axes[idx])
        return GripTarget(self.origin[idx], self.axes[idx], self.ctrl, self.lift[idx])

    def cap_tables(self, hands: Hands) -> tuple[np.ndarray, np.ndarray] | None:
        """For a constant controller: the kinematics' tables moved into the capsule's frame, so
        that points and derivatives come out there with no per-step transform."""
        if not self.const:
            return None
        if self._tables is None:
            A = self.axes_cap[0]  # (N, 3, 3)
            N = hands.n
            coef = (hands._coef.reshape(N, 15, 3, 3) @ A[:, None]).reshape(N, 15, 9)
            pivot = ((hands.pivot - self.origin_cap[0])[:, None, :] @ A)[:, 0]
            self._tables = (coef, pivot)
        return self._tables

    @property
    def frames(self) -> int:
        return self.origin.shape[0]

    @property
    def a(self) -> np.ndarray:
        return self.origin_cap

    @property
    def b(self) -> np.ndarray:
        return self.origin + self.axes @ (self.a_c + self.ab_c)

    def with_lift(self, lift: np.ndarray, origin=None, axes=None) -> GripTarget:
        """The same controller with other trigger lifts (no recomputation of the frames); for a
        constant controller ``origin`` and ``axes`` may give it another number of frames."""
        out = object.__new__(GripTarget)
        out.__dict__.update(self.__dict__)
        out.lift = lift
        out.rl = self.radius + lift
        if origin is not None:
            F = lift.shape[0]
            out.origin, out.axes = origin, axes
            out.origin_cap = np.broadcast_to(self.origin_cap[:1], (F,) + self.origin_cap.shape[1:])
            out.axes_cap = np.broadcast_to(self.axes_cap[:1], (F,) + self.axes_cap.shape[1:])
        return out


def pressed_if_missing(trigger: np.ndarray) -> np.ndarray:
    """Trigger values with NaN (no trigger data) counted as pressed: the index finger then holds
    the handle like the others."""
    v = np.asarray(trigger, dtype=np.float64)
    return np.where(np.isnan(v), 1.0, v) if np.isnan(v).any() else v


def finger_triggers(hands: Hands, trigger: np.ndarray) -> np.ndarray:
    """(F, H) trigger values per hand -> (F, N) each finger's hand's value in [0, 1] (NaN: pressed,
    see :func:`pressed_if_missing`)."""
    return pressed_if_missing(np.asarray(trigger, dtype=np.float64)[:, hands.finger_hand]).clip(0.0, 1.0)


def trigger_lift(hands: Hands, ctrl: ControllerModel, trigger: np.ndarray) -> np.ndarray:
    """(F, H) trigger values (NaN: none) -> (F, N, 3) how far each moved point stays off the handle."""
    return (1.0 - finger_triggers(hands, trigger))[..., None] * hands.lift_share * ctrl.trigger_travel


def grip_target(
    hands: Hands,
    ctrl: ControllerModel,
    pos: np.ndarray,
    quat: np.ndarray,
    trigger: np.ndarray | None = None,
    const: bool = False,
) -> GripTarget:
    """The controller at ``pos`` (F, H, 3), ``quat`` (F, H, 4) in the hand frames; ``trigger`` (F, H)
    in [0, 1] (NaN or None: no trigger data, the index holds the handle like the others)."""
    pos = np.asarray(pos, dtype=np.float64)[:, hands.finger_hand]
    quat = np.asarray(quat, dtype=np.float64)[:, hands.finger_hand]
    axes = rq.qtomat(quat)
    lift = np.zeros(pos.shape) if trigger is None else trigger_lift(hands, ctrl, trigger)
    return GripTarget(origin=pos, axes=axes, ctrl=ctrl, lift=lift, const=const)


def capsule_sdf(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 5: signed distance of points ``p`` (..., 3) to the capsule (a, b, r), and its gradient."""
    v1 = p - a
    v2 = b - a
    h = np.clip(np.sum(v1 * v2, axis=-1) / np.sum(v2 * v2, axis=-1), 0.0, 1.0)
    w = v1 - v2 * h[..., None]
    dist = np.sqrt(np.sum(w * w, axis=-1))
    return dist - r, w / np.maximum(dist, 1e-12)[..., None]


def _residuals(hands: Hands, g: GripTarget, pts: np.ndarray, dp: np.ndarray | None, in_cap: bool = False):
    """Residual rows per finger (F, N, 6): the penalised SDF of the three points (less the trigger's
    lift), then the three points' plane terms, evaluated in the capsule's own frame where the
    capsule and the planes are constants. With ``dp`` (the points' derivatives, hand frame) also the
    Jacobian's transpose (F, N, 3, 6).

    Both the penalty and the separator's hinge are smoothed over :data:`SMOOTH`:
    r = b (A + B s(k b)), s the logistic function, b the distance (or the height above the
    separator), so the descent settles instead of bouncing on a kink. For the distance
    (k = 1/SMOOTH, A = 1, B = PENALTY - 1) r is d outside and PENALTY d inside; for the separator
    (k = -1/SMOOTH, A = 0, B = weight) it is 0 below and the height above."""
    # (F, N, 3, 3) points in the capsule frame (already there with in_cap)
    pc = pts if in_cap else (pts - g.origin_cap[:, :, None, :]) @ g.axes_cap
    y = pc[..., 1]
    w = pc.copy()
    w[..., 1] = y - y.clip(0.0, g.length)
    dist = np.sqrt((w * w).sum(-1))
    base = np.concatenate((dist - g.rl, pc @ g.up_cap + g.up0), axis=-1)  # (F, N, 6)
    x = base * hands._k6
    s = 1.0 / (1.0 + np.exp(x.clip(-50.0, 50.0)))
    bs = hands._b6 * s
    r = base * (hands._a6 + bs)
    side = pc[..., 0]
    r[..., 3:] += hands._w_side * side
    if dp is None:
        return r, None
    slope = hands._a6 + bs * (1.0 - x * (1.0 - s))
    # the Jacobian's transpose directly: d r / d t = slope * (d base / d p) . (d p / d t)
    dpc = dp if in_cap else dp @ g.axes_cap[:, :, None]  # (F, N, 3 joints, 3 points, 3), capsule frame
    JT = np.empty(r.shape[:-1] + (3, 6))
    JT[..., :3] = (dpc * w[:, :, None]).sum(-1) * (slope[..., :3] / np.maximum(dist, 1e-12))[:, :, None]
    JT[..., 3:] = (dpc @ g.up_cap) * slope[:, :, None, 3:] + dpc[..., 0] * hands._w_side[:, None]
    return r, JT


def paper_cost(hands: Hands, g: GripTarget, t: np.ndarray) -> np.ndarray:
    """Eq. 6 per finger, plus the plane terms: the sum of the absolute residuals (F, N)."""
    pts, _ = _kinematics(hands, t, False)
    r, _ = _residuals(hands, g, pts, None)
    return np.sum(np.abs(r), axis=-1)


# --------------------------------------------------------------------------------------------------
# descents


@dataclass
class GripResult:
    t: np.ndarray  # (F, N, 3)
    iterations: np.ndarray  # (F,) steps taken per frame
    cost: np.ndarray  # (F, H) paper cost per hand


def step_gauss_newton(
    hands: Hands, g: GripTarget, t: np.ndarray, iters: int = 4, damping: float = DAMPING
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Up to ``iters`` damped Gauss-Newton steps on every finger of every frame at once (``t`` and
    ``g`` with a leading frame axis F). A frame stops once its step promises less than
    :data:`MIN_GAIN` off the cost (the sum of squared residuals). Returns the new ``t`` (F, N, 3),
    the steps per frame (F,) and which frames stopped that way (converged) rather than by running
    out of steps (F,)."""
    t = np.array(t, dtype=np.float64)
    F = t.shape[0]
    taken = np.zeros(F, dtype=np.int64)
    done = np.zeros(F, dtype=bool)
    active = None  # all frames
    lam = damping * _EYE3
    for _ in range(iters):
        ga = g if active is None else g.take(active)
        ta = t if active is None else t[active]
        tables = ga.cap_tables(hands)
        pts, dp = _kinematics(hands, ta, True, tables)
        r, JT = _residuals(hands, ga, pts, dp, tables is not None)  # JT (F, N, 3, 6)
        g_vec = JT @ r[..., None]
        # joints at a limit that the descent pushes past stay there; the others solve without them
        free = ~(((ta <= 0.0) & (g_vec[..., 0] > 0.0)) | ((ta >= 1.0) & (g_vec[..., 0] < 0.0)))
        JTf = JT * free[..., None]
        gf = g_vec * free[..., None]
        step = np.linalg.solve(JTf @ JTf.swapaxes(-1, -2) + lam + (~free)[..., None] * _EYE3, gf)[..., 0]
        tn = (ta - step).clip(0.0, 1.0)
        # go on while a step still promises to lower the cost (sum of squares) noticeably
        moving = (gf[..., 0] * step).reshape(F if active is None else active.size, -1).sum(-1) >= MIN_GAIN
        if active is None:
            t = tn
            taken += 1
            done = ~moving
            cont = np.nonzero(moving)[0]
        else:
            t[active] = tn
            taken[active] += 1
            done[active] = ~moving
            cont = active[moving]
        if cont.size == 0:
            break
        active = None if cont.size == F else cont
    return t, taken, done


PAPER_STEP = 0.02  # forward-difference step in t
PAPER_RATE = 0.1  # learning rate
PAPER_SKIP = 1e-3  # a finger whose cost is below this is left alone


def step_paper(hands: Hands, g: GripTarget, t: np.ndarray) -> np.ndarray:
    """One tick of the paper's descent (eq. 7): per joint, proximal to distal, a forward-difference
    derivative of the finger's cost and one step of the learning rate; fingers already below
    :data:`PAPER_SKIP` are skipped. Vectorised over frames and fingers."""
    t = np.array(t, dtype=np.float64)
    c0 = paper_cost(hands, g, t)
    live = (c0 >= PAPER_SKIP) & hands.present
    for j in range(NJ):
        tj = t.copy()
        tj[..., j] += PAPER_STEP
        c1 = paper_cost(hands, g, tj)
        t[..., j] = np.where(live, np.clip(t[..., j] - PAPER_RATE * (c1 - c0) / PAPER_STEP, 0.0, 1.0), t[..., j])
        c0 = paper_cost(hands, g, t)
    return t


def solve_grip(hands: Hands, g: GripTarget, t0: np.ndarray | None = None, iters: int = 4) -> GripResult:
    """Solve F frames with Gauss-Newton. ``t0`` (N, 3) warm start; without one the first frame is
    solved to convergence from open fingers and its grip starts every frame (a warm start from the
    held grip). The frame-by-frame paths (live, the paper's descent) are in :mod:`.grip`."""
    F = g.frames
    t = np.zeros((F, hands.n, NJ))
    its = np.zeros(F, dtype=np.int64)
    if t0 is not None:
        t[:] = t0
    else:
        first, k0, _ = step_gauss_newton(hands, g.take(slice(0, 1)), t[:1], iters=CONVERGE_ITERATIONS)
        t[:] = first[0]
        its[0] += k0[0]
    t, k, _ = step_gauss_newton(hands, g, t, iters)
    return GripResult(t=t, iterations=its + k, cost=hand_cost(hands, g, t))


def hand_cost(hands: Hands, g: GripTarget, t: np.ndarray) -> np.ndarray:
    """(F, H): the paper's cost summed over each hand's fingers."""
    c = paper_cost(hands, g, t)
    return np.stack([c[:, hands.finger_hand == h].sum(axis=-1) for h in range(len(hands.sides))], axis=-1)


def basis_quats(hands: Hands, t: np.ndarray) -> np.ndarray:
    """Finger ``matrix_basis`` rotations (..., n, 4) in :attr:`Hands.joint_bones` order: the open
    pose is the rest pose turned by ``theta_lo``, so each is a turn about the bone's own local axis."""
    m = hands.bones >= 0
    half = 0.5 * angles(hands, t)[..., m][..., None]
    return np.concatenate((np.cos(half), np.sin(half) * hands.axis_local[m]), axis=-1)


def point_sdf(hands: Hands, g: GripTarget, t: np.ndarray) -> np.ndarray:
    """(F, N, 3) the capsule SDF (finger thickness included) of the moved points, metres."""
    pts, _ = _kinematics(hands, t, False)
    return capsule_sdf(pts, g.a[:, :, None, :], g.b[:, :, None, :], g.radius)[0]


def distinct_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The distinct rows of a 2-D array, in order of first appearance: (first, inverse, counts),
    so that ``a[first][inverse]`` is ``a``. Rows are compared bit for bit, through a dict of their
    bytes: linear time (``np.unique(axis=0)`` sorts them: seconds for an hour's grips)."""
    a = np.ascontiguousarray(a)
    rows = a.view(np.dtype((np.void, a.dtype.itemsize * a.shape[1]))).ravel().tolist()
    index: dict[bytes, int] = {}
    inv = np.fromiter((index.setdefault(r, len(index)) for r in rows), dtype=np.int64, count=len(rows))
    first = np.unique(inv, return_index=True)[1]
    return first, inv, np.bincount(inv, minlength=len(index))


def metrics(hands: Hands, g: GripTarget, t: np.ndarray) -> dict[str, dict[str, float]]:
    """Per hand: mean |SDF| of the finger joints the grip moves (mm; the index points a released
    trigger holds off the handle are measured against that lift instead), the largest penetration
    (mm), the frame-to-frame jitter of the finger angles (deg, mean absolute change per frame)."""
    F = t.shape[0]
    # frames with the same grip (the same trigger values) have the same SDF: each distinct grip
    # and lift once, weighted by how many frames hold it
    lift = np.broadcast_to(g.lift, t.shape)
    rows = np.concatenate((t.reshape(F, -1), lift.reshape(F, -1)), axis=1)
    first, _, counts = distinct_rows(rows)
    gu = g.take(first) if g.lift.shape[0] == F else g
    sdf = point_sdf(hands, gu, t[first])
    d = sdf - lift[first]
    w = counts / F
    out = {}
    for h, side in enumerate(hands.sides):
        m = (hands.finger_hand == h)[:, None] & hands.live
        dh = d[:, m]
        ang = np.degrees(t[:, m] * hands.theta_range[m])
        jit = float(np.mean(np.abs(np.diff(ang, axis=0)))) if ang.shape[0] > 1 else 0.0
        pen = -np.min(sdf[:, m])
        out[side] = {
            "mean_abs_sdf_mm": round(float(w @ np.mean(np.abs(dh), axis=1)) * 1000, 3),
            "max_penetration_mm": round(float(max(0.0, pen)) * 1000, 3),
            "jitter_deg": round(jit, 4),
        }
    return out
