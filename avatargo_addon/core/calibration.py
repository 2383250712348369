"""Walk-In-Avatar calibration (paper 3.2-3.3): roles, scale, mannequin placement, offsets (no bpy).

Two moments matter: the T-pose press (roles, forward, eye height -> scale, and where the
scaled avatar is shown) and the capture press, after the user has walked into the avatar (the exact
offsets between every device and its joint: eq. 1-3). All quantities are in Blender world space.
This module works on device poses; :mod:`.batch` finds the moments in a recorded log and
:mod:`.live` in a running session, and both call :func:`tpose_step` and :func:`capture_step`.
"""
from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import rotations as rq
from .conventions import DEVICE_FORWARD, DEVICE_UP
from .devices import CLASS_OF, DEVICE_ROLES, JOINT_OF, NEEDED, counts_text
from .errors import CalibrationError, counted
from .sampling import PoseTrack, mean_pose, untracked_at
from .skeleton import UP, Rig, TPose, right_of

#: how the offsets are found: "exact", measured at the walk-in (the paper's method), or "fixed",
#: constants (the paper's baseline)
OFFSET_MODES = ("exact", "fixed")

#: ``--offsets fixed``: the paper's baseline, no per-user measurement. Joint = device + offset, the
#: offset fixed in the device's own frame (Blender device axes: +Y forward, +Z up) for the HMD and
#: controllers, and in the body frame of the T-pose press (forward, right, up) for the trackers.
FIXED_DEVICE_OFFSETS = {
    "head": np.array([0.0, -0.08, -0.09]),  # head joint 8 cm behind and 9 cm below the HMD
    "left_hand": np.array([0.0, -0.10, 0.0]),  # wrist 10 cm behind the controller origin
    "right_hand": np.array([0.0, -0.10, 0.0]),
}
FIXED_BODY_OFFSETS = {  # (forward, right, up) metres
    "waist": np.array([0.0, 0.0, 0.0]),  # root at the back tracker
    "left_foot": np.array([-0.09, 0.0, 0.0]),  # ankle 9 cm behind the tracker on the instep
    "right_foot": np.array([-0.09, 0.0, 0.0]),
}


def check_offsets_mode(mode: str) -> str:
    """``mode`` when it is one of :data:`OFFSET_MODES`, else a one-line error."""
    if mode not in OFFSET_MODES:
        raise CalibrationError(f"unknown offsets mode '{mode}' ({' or '.join(OFFSET_MODES)})")
    return mode


@dataclass
class Identification:
    roles: dict[str, str]  # role -> device id
    forward: np.ndarray  # user's forward, horizontal unit
    normal: np.ndarray  # oriented plane normal
    hmd_height: float  # above the floor
    warnings: list[str] = field(default_factory=list)
    #: the floor's height in the log's space (0: SteamVR's floor; see :func:`floor_from_feet`)
    floor: float = 0.0


def identify_roles(
    points: dict[str, tuple[str, np.ndarray, np.ndarray]], hints: dict[str, str] | None = None
) -> Identification:
    """Identify device roles from the T-pose geometry; when the geometry cannot decide but the log's
    role hints name all six devices consistently, use the hints (with a warning)."""
    _check_space(points)  # a log in another space is refused whatever its hints say
    try:
        return _identify_geometric(points, hints)
    except CalibrationError as exc:
        hinted = {r: d for d, r in (hints or {}).items() if r and d in points}
        if sorted(hinted) != sorted(DEVICE_ROLES) or any(points[d][0] != CLASS_OF[r] for r, d in hinted.items()):
            raise
        hmd = hinted["head"]
        p_h, q_h = points[hmd][1], points[hmd][2]
        fwd = rq.qrot(q_h, DEVICE_FORWARD)
        fwd = fwd - UP * np.dot(fwd, UP)
        fwd = fwd / max(np.linalg.norm(fwd), 1e-9)
        return Identification(
            roles=hinted,
            forward=fwd,
            normal=fwd,
            hmd_height=float(p_h[2]),
            warnings=[f"the T-pose geometry was not usable ({exc}); using the roles named in the log"],
        )


#: a foot tracker (strapped on the instep or the ankle) has its centre this high above the floor,
#: in metres: the puck's half-height over an instep (about 7 cm) or an ankle (about 8-10 cm, Drillis
#: and Contini's 0.039 of stature for the ankle joint, plus the strap and the puck). Outside the
#: range the floor the log gives is not the one the user stands on (SteamVR's Room Setup measured it
#: elsewhere, or the play space moved): the floor is then taken FOOT_TRACKER_HEIGHT_M below the
#: foot trackers, and the run says so.
FOOT_TRACKER_RANGE_M = (0.03, 0.25)
FOOT_TRACKER_HEIGHT_M = 0.1
#: the most the HMD's up may lean from the room's at the T-pose press (a head looking down at a
#: controller leans 30-45 deg; a quaternion with its components out of order, w last, turns the
#: HMD upside down)
MAX_HMD_TILT_DEG = 80.0
#: the HMD's height above the floor in a standing T-pose: lower, the user is not standing up; no
#: person's eyes are higher (the tallest on record, 2.72 m, had them at about 2.55 m)
MIN_EYE_HEIGHT_M, MAX_EYE_HEIGHT_M = 0.8, 2.6


def floor_from_feet(feet_z: list[float]) -> tuple[float, str | None]:
    """The floor's height from the foot trackers' heights at the T-pose: SteamVR's floor (0) while
    they sit where trackers on feet sit above it (:data:`FOOT_TRACKER_RANGE_M`), else
    :data:`FOOT_TRACKER_HEIGHT_M` below them, with the warning that says so."""
    z = float(np.mean(feet_z))
    lo, hi = FOOT_TRACKER_RANGE_M
    if lo <= z <= hi:
        return 0.0, None
    floor = z - FOOT_TRACKER_HEIGHT_M
    return floor, (f"T-pose: the foot trackers are {z:+.2f} m from the log's floor (trackers on the feet sit "
                   f"{lo:g}-{hi:g} m above it): the floor is taken {FOOT_TRACKER_HEIGHT_M:g} m below them, "
                   f"{floor:+.2f} m from the log's (recalibrate the floor in SteamVR's Room Setup)")


def _check_space(points: dict[str, tuple[str, np.ndarray, np.ndarray]]) -> None:
    """Refuse, in one line that says why, a T-pose in another space than SteamVR's, which would
    otherwise fail later on a misleading reason or not fail at all:

    - positions in a Z-up space (a recorder's own, Blender's): the HMD stands less than 0.5 m above
      the lowest tracker along SteamVR's up, and a person's eye height along another axis;
    - quaternions with their components out of order (w last): the HMD's up leans more than
      :data:`MAX_HMD_TILT_DEG` from the room's."""
    hmds = [d for d, (c, _, _) in points.items() if c == "hmd"]
    trackers = [d for d, (c, _, _) in points.items() if c == "tracker"]
    if len(hmds) != 1 or not trackers:
        return  # the identification says what is missing
    p_h, q_h = points[hmds[0]][1], points[hmds[0]][2]
    low = np.array([points[d][1] for d in trackers])

    def height(axis: int, sign: float) -> float:
        return float(sign * p_h[axis] - (sign * low[:, axis]).min())

    if height(2, 1.0) < 0.5:
        # Blender's axes as SteamVR names them (Blender x, y, z = SteamVR x, -z, y)
        names = {(0, 1.0): "+X", (0, -1.0): "-X", (1, 1.0): "-Z", (1, -1.0): "+Z", (2, -1.0): "-Y"}
        for (axis, sign), name in names.items():
            if MIN_EYE_HEIGHT_M <= height(axis, sign) <= MAX_EYE_HEIGHT_M:
                raise CalibrationError(f"T-pose: the devices stand along SteamVR's {name}, not its +Y: the log's "
                                       "positions are in another space (SteamVR's is right-handed, +Y up, "
                                       "-Z forward)")
    tilt = float(np.degrees(np.arccos(np.clip(rq.qrot(q_h, DEVICE_UP) @ UP, -1.0, 1.0))))
    if tilt > MAX_HMD_TILT_DEG:  # a head held level, or looking down at the controller: tens of degrees
        raise CalibrationError(
            f"T-pose: the HMD's up is {tilt:.0f} deg from the room's (upside down or on its side): are the "
            "quaternions in the columns as named, qw first? (SteamVR and numpy-quaternion write w first; "
            "Unity and SciPy write it last)")


#: devices beyond the six (a spare tracker on the desk, a chest or knee tracker, a third controller)
#: are left out. The hands are the two controllers nearest shoulder height (SHOULDER_SHARE); the
#: body's plane is fitted again without the device farthest from it while that one is over
#: PLANE_OUTLIER_M away and its class has one to spare (a body's devices are within about 0.3 m of
#: it: feet trackers on the insteps, the waist's on the lower back); the waist is the tracker in
#: the torso band nearest WAIST_SHARE of the HMD's height (a lower-back tracker sits a little above
#: the hip joints, about 0.57 of the eye height: 0.53 and 0.936 of stature, Drillis and Contini
#: 1966; a chest tracker is higher); the feet are the lowest tracker on each side (a knee's is
#: higher). The plane and forward then come from the six alone, and the run names the others.
PLANE_OUTLIER_M = 0.5
WAIST_SHARE = 0.6
#: with more than two controllers, the hands are the two nearest this share of the HMD's height
#: (a T-pose holds them level with the shoulders: acromion 0.818 and eyes 0.936 of stature)
SHOULDER_SHARE = 0.874


def _identify_geometric(
    points: dict[str, tuple[str, np.ndarray, np.ndarray]], hints: dict[str, str] | None = None
) -> Identification:
    """Identify device roles from one T-pose sample (paper 3.2), for any facing direction.

    ``points``: device id -> (class, position (3,), quaternion (4,)) in Blender space.
    A plane is fitted through the devices by SVD; its normal is oriented with the HMD's forward
    (|cos| < 0.5 is refused); controllers split by side; the waist is the tracker in the torso band
    (nearest the HMD's vertical, or with more than three trackers nearest :data:`WAIST_SHARE` of
    its height); the feet are the low trackers, split by side. Devices beyond the six are left out
    (:data:`PLANE_OUTLIER_M`) and named in a warning.
    """
    hints = hints or {}
    hmds = [d for d, (c, _, _) in points.items() if c == "hmd"]
    ctrls = [d for d, (c, _, _) in points.items() if c == "controller"]
    trks = [d for d, (c, _, _) in points.items() if c == "tracker"]
    have = {"hmd": len(hmds), "controller": len(ctrls), "tracker": len(trks)}
    if have["hmd"] != 1 or any(have[c] < n for c, n in NEEDED.items()):
        raise CalibrationError(f"T-pose needs {counts_text(NEEDED)}; found {counts_text(have)}")
    hmd = hmds[0]
    fitted = list(points)
    if len(ctrls) > NEEDED["controller"]:  # the hands of a T-pose are level with the shoulders
        level = SHOULDER_SHARE * float(points[hmd][1][2])
        ctrls = sorted(ctrls, key=lambda d: abs(float(points[d][1][2]) - level))[: NEEDED["controller"]]
        fitted = [d for d in fitted if points[d][0] != "controller" or d in ctrls]
    while True:
        P = np.array([points[d][1] for d in fitted])
        c = P.mean(axis=0)
        _, _, vt = np.linalg.svd(P - c)
        n = vt[-1]
        spare = {k: sum(points[d][0] == k for d in fitted) - NEEDED[k] for k in NEEDED}
        far = [(abs(float(np.dot(points[d][1] - c, n))), d) for d in fitted
               if d != hmd and spare.get(points[d][0], 0) > 0]
        if not far or max(far)[0] <= PLANE_OUTLIER_M:
            break
        fitted.remove(max(far)[1])
    ctrls = [d for d in ctrls if d in fitted]
    trks = [d for d in trks if d in fitted]
    p_h, q_h = points[hmd][1], points[hmd][2]
    look = rq.qrot(q_h, DEVICE_FORWARD)
    cos = float(np.dot(n, look))
    if abs(cos) < 0.5:
        raise CalibrationError(
            f"T-pose: the head is not facing the way the body faces (|cos| = {abs(cos):.2f} < 0.5): "
            "stand in a T-pose, arms out to the sides, looking straight ahead"
        )
    if cos < 0:
        n = -n
    fwd = n - UP * np.dot(n, UP)
    if np.linalg.norm(fwd) < 0.5:
        raise CalibrationError("T-pose: the devices do not form an upright plane (arms out to the sides, standing)")
    fwd = fwd / np.linalg.norm(fwd)
    right = right_of(fwd)
    h = float(p_h[2])
    if h < MIN_EYE_HEIGHT_M:
        raise CalibrationError(
            f"T-pose: the HMD is {h:.2f} m above the floor; stand up straight (is the floor calibrated?)"
        )
    u = {d: float(np.dot(points[d][1] - p_h, right)) for d in points}
    roles: dict[str, str] = {"head": hmd}
    lefts = [d for d in ctrls if u[d] < 0]
    rights = [d for d in ctrls if u[d] >= 0]
    if len(lefts) != 1 or len(rights) != 1:
        raise CalibrationError(
            "T-pose: both controllers are on the same side of the body; hold one in each hand, arms out"
        )
    roles["left_hand"], roles["right_hand"] = lefts[0], rights[0]
    horiz = {d: float(np.linalg.norm((points[d][1] - p_h)[:2])) for d in trks}
    zs = {d: float(points[d][1][2]) for d in trks}
    band = [d for d in trks if 0.3 * h <= zs[d] <= 0.85 * h]
    if not band:
        raise CalibrationError("T-pose: no tracker at waist height (between 30 % and 85 % of the HMD's height)")
    if len(trks) > NEEDED["tracker"]:
        waist = min(band, key=lambda d: abs(zs[d] - WAIST_SHARE * h))
    else:
        waist = min(band, key=lambda d: horiz[d])
    roles["waist"] = waist
    low = [d for d in trks if d != waist and zs[d] < 0.3 * h]
    lf = [d for d in low if u[d] < 0]
    rf = [d for d in low if u[d] >= 0]
    if len(trks) > NEEDED["tracker"]:  # a knee tracker is on its foot's side too: the foot's is lower
        lf, rf = sorted(lf, key=lambda d: zs[d])[:1], sorted(rf, key=lambda d: zs[d])[:1]
    if len(lf) != 1 or len(rf) != 1:
        raise CalibrationError(
            f"T-pose: need one tracker on each foot; found {len(lf)} on the left and {len(rf)} on the right foot"
        )
    roles["left_foot"], roles["right_foot"] = lf[0], rf[0]
    used = set(roles.values())
    if len(used) < len(points):  # the body's plane and forward from the six alone
        ident = _identify_geometric({d: points[d] for d in points if d in used}, hints)
        unused = [f"{d} ({points[d][0]}, {float(points[d][1][2]):.2f} m high)" for d in points if d not in used]
        ident.warnings.append(f"T-pose: {counted(len(unused), 'device')} beyond the six, not used: {', '.join(unused)}")
        return ident
    warnings = []
    said = {d: (hint, next((r for r, dd in roles.items() if dd == d), None))
            for d, hint in hints.items() if hint and d in points}
    sided = {d: hg for d, hg in said.items() if hg[0].startswith(("left_", "right_"))}
    if len(sided) >= 2 and all(got is not None and got != hint and got.split("_", 1)[1] == hint.split("_", 1)[1]
                               for hint, got in sided.values()):
        # every sided hint on the other side: the log is a mirror image (a left-handed space, as Unity's
        # positions with z not negated), or its hints are
        warnings.append(f"the log's role hints put all {len(sided)} sided devices on the other side than the T-pose "
                        "geometry: is the log in a left-handed space (Unity's, z not negated)? Using the geometry, "
                        "which makes the avatar the user's mirror image if so")
        said = {d: hg for d, hg in said.items() if d not in sided}
    for d, (hint, got) in said.items():
        if got != hint:
            warnings.append(
                f"device {d}: the log says '{hint}', the T-pose geometry says '{got or 'unused'}'; using the geometry"
            )
    floor, floor_warning = floor_from_feet([zs[roles["left_foot"]], zs[roles["right_foot"]]])
    if floor_warning:
        warnings.append(floor_warning)
        if h - floor < MIN_EYE_HEIGHT_M:
            raise CalibrationError(f"T-pose: the HMD is {h - floor:.2f} m above the foot trackers' floor; "
                                   "stand up straight")
    if h - floor > MAX_EYE_HEIGHT_M:
        unit = next((u for u, k in (("millimetres", 1000.0), ("centimetres", 100.0), ("inches", 39.37),
                                    ("decimetres", 10.0)) if MIN_EYE_HEIGHT_M <= h / k <= MAX_EYE_HEIGHT_M), None)
        raise CalibrationError(
            f"T-pose: the HMD is {h:.2f} m above the log's floor, higher than any person's eyes; positions are "
            "metres" + (f" (this log's look like {unit})" if unit else ""))
    return Identification(roles=roles, forward=fwd, normal=n, hmd_height=h - floor, warnings=warnings, floor=floor)


@dataclass
class Placement:
    """Where the scaled avatar stands: ``x_world = centre + Rz(yaw) s (x - anchor)``."""

    scale: float
    yaw: float
    centre: np.ndarray  # on the floor below the HMD at the T-pose press
    anchor: np.ndarray  # the avatar's eye point dropped to its floor

    def rotation(self) -> np.ndarray:
        return rq.qfrom_axis_angle(UP, np.array(self.yaw))

    def apply_points(self, x: np.ndarray) -> np.ndarray:
        return self.centre + rq.qrot(self.rotation(), self.scale * (x - self.anchor))

    def apply_rotations(self, q: np.ndarray) -> np.ndarray:
        return rq.qmul(self.rotation(), q)


def place_avatar(
    tpose: TPose, ident: Identification, scale: float | None = None, hmd_pos: np.ndarray | None = None
) -> Placement:
    """Scale the avatar to the user's eye height and stand it where the user stands, facing forward.

    The avatar's eye point goes to the HMD's position, its feet to the floor, its forward to the
    calibrated forward: the user then walks into it (paper 3.2).
    """
    eye_h = tpose.eye_height
    if eye_h <= 0.1:
        raise CalibrationError(f"the avatar's eye height is {eye_h:.3f} m; is the rig upright and in metres?")
    s = float(scale) if scale is not None else ident.hmd_height / eye_h
    f0, f1 = tpose.forward, ident.forward
    yaw = float(np.arctan2(f0[0] * f1[1] - f0[1] * f1[0], f0[0] * f1[0] + f0[1] * f1[1]))
    anchor = np.array([tpose.eye[0], tpose.eye[1], tpose.floor])
    hp = hmd_pos if hmd_pos is not None else np.zeros(3)
    centre = np.array([hp[0], hp[1], ident.floor])
    return Placement(scale=s, yaw=yaw, centre=centre, anchor=anchor)


def mannequin(tpose: TPose, placement: Placement) -> tuple[np.ndarray, np.ndarray]:
    """World bone heads (B, 3) and orientations (B, 4) of the scaled, placed T-pose avatar."""
    return placement.apply_points(tpose.pos), placement.apply_rotations(tpose.rot)


def shown_joints(rig: Rig, tpose: TPose, placement: Placement) -> dict[str, np.ndarray]:
    """role -> world position of the avatar's joint for that role (hips, head, wrists, ankles) where
    the tool shows the mannequin to walk into: what a user sees, and what the report's
    ``mannequin`` lists; ``forward`` is the way it faces."""
    pos, _ = mannequin(tpose, placement)
    shown = {role: pos[rig.idx(JOINT_OF[role])] for role in DEVICE_ROLES}
    shown["forward"] = rq.qrot(placement.rotation(), tpose.forward)
    return shown


@dataclass
class Calibration:
    """Everything the per-frame solve needs from the walk-in, independent of Blender.

    ``offsets[role] = (o, Q)``: the joint is at ``p_T + R_T o`` with orientation ``R_T Q`` (eq. 2-3,
    with ``o = R_0(T)^-1 v_0(TJ)`` and ``Q = R_0(T)^-1 R_0(J)`` precomputed).
    """

    mode: str
    roles: dict[str, str]
    placement: Placement
    forward: np.ndarray
    offsets: dict[str, tuple[np.ndarray, np.ndarray]]
    w0: np.ndarray
    t_tpose: float
    t_capture: float
    rig_name: str = ""
    warnings: list[str] = field(default_factory=list)
    #: device poses (p, q) the offsets were measured from, per role (needed to rescale)
    device_poses: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    @property
    def scale(self) -> float:
        return self.placement.scale

    def to_json(self) -> dict:
        pl = self.placement
        return {
            "format": "avatargo-calibration",
            "version": 1,
            "mode": self.mode,
            "rig": self.rig_name,
            "roles": dict(self.roles),
            "scale": pl.scale,
            "yaw": pl.yaw,
            "centre": pl.centre.tolist(),
            "anchor": pl.anchor.tolist(),
            "forward": self.forward.tolist(),
            "offsets": {r: {"position": o.tolist(), "rotation": q.tolist()} for r, (o, q) in self.offsets.items()},
            "w0": self.w0.tolist(),
            "t_tpose": self.t_tpose,
            "t_capture": self.t_capture,
            "space": "blender world (Z up, metres); offsets in each device's frame",
            "warnings": list(self.warnings),
            "device_poses": {
                r: {"position": p.tolist(), "rotation": q.tolist()} for r, (p, q) in self.device_poses.items()
            },
        }

    @classmethod
    def from_json(cls, d: Any, source: str = "calibration") -> Calibration:
        """A calibration from :meth:`to_json`'s shape; anything else (another JSON value, missing or
        mistyped keys, non-finite numbers, a scale that is not positive, an unknown mode or role)
        raises :class:`CalibrationError` naming ``source`` and what is wrong."""

        def vec(v: Any, n: int, what: str) -> np.ndarray:
            a = np.array(v, dtype=float)
            if a.shape != (n,) or not np.isfinite(a).all():
                raise ValueError(f"'{what}' must be {n} finite numbers")
            return a

        def num(v: Any, what: str) -> float:
            if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v):
                raise ValueError(f"'{what}' must be a finite number")
            return float(v)

        def quat(v: Any, what: str) -> np.ndarray:
            q = vec(v, 4, what)
            if np.linalg.norm(q) < 1e-9:
                raise ValueError(f"'{what}' is a zero quaternion")
            return rq.qnormalize(q)

        def poses(v: Any, what: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
            if not isinstance(v, dict) or not all(isinstance(x, dict) for x in v.values()):
                raise ValueError(f"'{what}' must be an object of role -> {{position, rotation}}")
            unknown = [r for r in v if r not in DEVICE_ROLES]
            if unknown:
                raise ValueError(f"unknown role(s) in '{what}': {', '.join(map(repr, unknown))}")
            return {r: (vec(x["position"], 3, f"{what}.{r}.position"), quat(x["rotation"], f"{what}.{r}.rotation"))
                    for r, x in v.items()}

        try:
            if not isinstance(d, dict):
                raise ValueError(f"a JSON object is needed, not {type(d).__name__}")
            if d.get("format") != "avatargo-calibration":
                raise ValueError("its 'format' is not 'avatargo-calibration'")
            scale = num(d["scale"], "scale")
            if not scale > 0:
                raise ValueError(f"'scale' must be positive, not {scale:g}")
            pl = Placement(scale=scale, yaw=num(d["yaw"], "yaw"), centre=vec(d["centre"], 3, "centre"),
                           anchor=vec(d["anchor"], 3, "anchor"))
            offs = poses(d["offsets"], "offsets")
            roles = d["roles"]
            if not isinstance(roles, dict) or not all(isinstance(x, str) and x for x in roles.values()):
                raise ValueError("'roles' must be an object of role -> device serial")
            missing = [r for r in DEVICE_ROLES if r not in offs or r not in roles]
            if missing:
                raise ValueError(f"no offsets or device for {', '.join(missing)}")
            mode = d["mode"]
            if mode not in OFFSET_MODES:
                raise ValueError(f"'mode' must be one of {', '.join(OFFSET_MODES)}")
            return cls(mode=mode, roles={r: roles[r] for r in DEVICE_ROLES}, placement=pl,
                       forward=vec(d["forward"], 3, "forward"), offsets=offs, w0=vec(d["w0"], 3, "w0"),
                       t_tpose=num(d["t_tpose"], "t_tpose"), t_capture=num(d["t_capture"], "t_capture"),
                       rig_name=str(d.get("rig", "")), device_poses=poses(d.get("device_poses", {}), "device_poses"))
        except KeyError as exc:
            raise CalibrationError(f"{source}: not a valid avatargo calibration (no {exc})") from None
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{source}: not a valid avatargo calibration ({exc})") from None

    def rescaled(self, scale: float) -> Calibration:
        """The same calibration for the avatar at another scale: the joints (and so the offsets)
        move with the avatar, scaled about the point on the floor below the user's eyes."""
        c = copy.deepcopy(self)
        k = scale / self.placement.scale
        c.placement.scale = scale
        if self.mode == "fixed":
            return c  # fixed offsets are constants, not measurements
        centre = self.placement.centre
        for role, (o, Q) in self.offsets.items():
            if role not in self.device_poses:
                raise CalibrationError(f"calibration has no device pose for {role}; it cannot be rescaled")
            pT, qT = self.device_poses[role]
            joint = pT + rq.qrot(qT, o)
            c.offsets[role] = (rq.qrot(rq.qconj(qT), centre + k * (joint - centre) - pT), Q)
        c.w0 = self.w0 * k
        return c

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=1)


def poses_at(tracks: dict[str, tuple[str, PoseTrack]], t: float) -> tuple[
        dict[str, tuple[str, np.ndarray, np.ndarray]], dict[str, tuple[str, float, float]]]:
    """The devices' poses at a press (T-pose or capture), batch's and live's: device id ->
    (class, position, quaternion), each averaged over the moment before ``t``
    (:func:`.sampling.mean_pose`), of the devices tracked then; and, of those that were not
    (lost: :func:`.sampling.untracked_at`), the class and the stretch without a valid sample around ``t``. A
    lost device's pose would be a guess (held from seconds away, or interpolated across the gap):
    it is never used for a T-pose or a capture."""
    pts, lost = {}, {}
    for dev, (cls, track) in tracks.items():
        gap = untracked_at(track, t)
        if gap is None:
            pts[dev] = (cls,) + mean_pose(track, t)
        else:
            lost[dev] = (cls,) + gap
    return pts, lost


def lost_text(step: str, t: float, lost: dict[str, tuple[str, float, float]],
              roles: dict[str, str] | None = None) -> str:
    """One clause naming the devices lost at a press (:func:`poses_at`), by role when known:
    "the left foot device LHR-1 (no valid sample from 5.00 to 7.00 s) was not tracked at the
    capture (6.51 s)"."""
    role_of = {dev: r for r, dev in (roles or {}).items()}
    parts = []
    for dev, (cls, a, b) in lost.items():
        name = f"the {role_of[dev].replace('_', ' ')} device {dev}" if dev in role_of else f"the {cls} {dev}"
        span = (f"from {a:.2f} to {b:.2f} s" if math.isfinite(a) and math.isfinite(b)
                else f"after {a:.2f} s" if math.isfinite(a) else f"before {b:.2f} s" if math.isfinite(b) else "at all")
        parts.append(f"{name} (no valid sample {span})")
    verb = "was" if len(parts) == 1 else "were"
    return f"{' and '.join(parts)} {verb} not tracked at the {step} ({t:.2f} s)"


def tpose_from(tracks: dict[str, tuple[str, PoseTrack]], t: float, tpose: TPose, hints: dict[str, str] | None,
               scale: float | None, again: str) -> tuple[Identification, Placement,
                                                         dict[str, tuple[str, np.ndarray, np.ndarray]], list[str]]:
    """The T-pose press from the devices' samples (batch's and live's): :func:`tpose_step` on
    their poses at ``t`` (:func:`poses_at`). A device lost then is left out: when a role is then
    missing the error names it and ``again`` (what to do), else a warning says so (a device beyond
    the six). Returns the identification, the placement, the poses and the warnings."""
    pts, lost = poses_at(tracks, t)
    try:
        ident, placement = tpose_step(pts, tpose, hints, scale)
    except CalibrationError as exc:
        if not lost:
            raise
        raise CalibrationError(f"{exc}: {lost_text('T-pose', t, lost)}; {again}") from None
    return ident, placement, pts, [f"{lost_text('T-pose', t, lost)}: left out"] if lost else []


def capture_poses(tracks: dict[str, tuple[str, PoseTrack]], roles: dict[str, str], t: float,
                  again: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The role devices' poses at the capture press (batch's and live's), for :func:`capture_step`.
    A role device lost then, or never tracked, has no offset to measure: the error names it and
    ``again`` (what to do)."""
    poses, lost = poses_at({dev: tracks[dev] for dev in roles.values() if dev in tracks}, t)
    lost.update({dev: ("device", math.inf, math.inf) for dev in roles.values() if dev not in tracks})
    if lost:
        raise CalibrationError(f"{lost_text('capture', t, lost, roles)}: {again}")
    return {dev: (p, q) for dev, (_, p, q) in poses.items()}


def tpose_step(
    pts: dict[str, tuple[str, np.ndarray, np.ndarray]],
    tpose: TPose,
    hints: dict[str, str] | None = None,
    scale: float | None = None,
) -> tuple[Identification, Placement]:
    """The T-pose press: device roles from the geometry, the avatar scaled to the user's eye height
    and placed where the user stands. ``pts``: device id -> (class, position, quaternion), Blender
    space, each averaged over the moment before the press (:func:`sampling.mean_pose`)."""
    ident = identify_roles(pts, hints)
    placement = place_avatar(tpose, ident, scale=scale, hmd_pos=pts[ident.roles["head"]][1])
    return ident, placement


def capture_step(
    rig: Rig,
    tpose: TPose,
    ident: Identification,
    placement: Placement,
    pts: dict[str, tuple[str, np.ndarray, np.ndarray]],
    capture: dict[str, tuple[np.ndarray, np.ndarray]],
    mode: str,
    t_tpose: float,
    t_capture: float,
) -> Calibration:
    """The capture press, once the user stands inside the avatar: the offset between every device
    and its joint (eq. 1-3). ``capture``: device id -> (position, quaternion) at the capture
    (exact offsets); ``pts`` the T-pose poses (fixed offsets)."""
    check_offsets_mode(mode)
    roles = ident.roles
    man_pos, man_rot = mannequin(tpose, placement)
    offsets: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    device_poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    right = right_of(ident.forward)
    for role in DEVICE_ROLES:
        dev = roles[role]
        j = rig.idx(JOINT_OF[role])
        pJ, qJ = man_pos[j], man_rot[j]
        if mode == "exact":
            pT, qT = capture[dev]
            o = rq.qrot(rq.qconj(qT), pJ - pT)
        else:
            pT, qT = pts[dev][1], pts[dev][2]
            if role in FIXED_DEVICE_OFFSETS:
                o = FIXED_DEVICE_OFFSETS[role].copy()
            else:
                f, r, u = FIXED_BODY_OFFSETS[role]
                o = rq.qrot(rq.qconj(qT), f * ident.forward + r * right + u * UP)
        Q = rq.qmul(rq.qconj(qT), qJ)
        offsets[role] = (o, Q)
        device_poses[role] = (pT, qT)
    w0 = man_pos[rig.idx("head")] - man_pos[rig.idx("hips")]
    return Calibration(
        mode=mode,
        roles=dict(roles),
        placement=placement,
        forward=ident.forward,
        offsets=offsets,
        w0=w0,
        t_tpose=float(t_tpose),
        t_capture=float(t_capture),
        rig_name=rig.name,
        warnings=list(ident.warnings),
        device_poses=device_poses,
    )
