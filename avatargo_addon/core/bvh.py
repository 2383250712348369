"""A small Biovision (BVH) reader and forward kinematics, vectorised over frames (no bpy).

Used by the synthesiser to turn mocap into device trajectories; Blender's own BVH importer is used
for rigs. Both give the same joint positions (a test checks it). Output is in Blender space (the
BVH Y-up axes converted as ``(x, y, z) -> (x, -z, y)``, the same change of basis as SteamVR's).
A clip written Z up (its rest skeleton and its motion both stand along the file's Z) is read as
the same clip written Y up (:func:`_z_up_to_y_up`), so everything after reading sees Y up.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from . import rotations as rq
from .conventions import C_Q, C
from .errors import AvatarGoError, RigError
from .skeleton import Rig

#: metres per file unit, candidates tried in order of preference when guessing a clip's unit
UNIT_CANDIDATES = (("m", 1.0), ("cm", 0.01), ("cmu", 0.056444), ("inch", 0.0254), ("mm", 0.001), ("dm", 0.1))
#: the largest joint offset (a kilometre in millimetres) and motion value (a thousand kilometres in
#: millimetres, or a million turns in degrees) a BVH file may hold: beyond them, or not finite, the
#: file is refused with one line (Blender's importer fails on them with a traceback)
MAX_BVH_OFFSET = 1e6
MAX_BVH_VALUE = 1e9


@dataclass
class BvhClip:
    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray  # (J, 3) file units, file axes
    channels: list[list[str]]
    end_sites: dict[int, np.ndarray]  # joint -> end offset (file units)
    motion: np.ndarray  # (F, C)
    frame_time: float
    path: str = ""
    up: str = "Y"  # the file's up axis: "Z" for a clip written Z up (read as Y up: see read_bvh)

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def movers(self) -> list[int]:
        """The joints whose place the motion gives: the root, then every joint with a position
        channel (the hips under a still ``Reference`` root, as MotionBuilder exports them; every
        joint, in some exports). Their translations are :func:`local_rotations`' second array."""
        return [0] + [j for j, chs in enumerate(self.channels)
                      if j > 0 and any(c[1:].lower() == "position" for c in chs)]

    @property
    def mover_slots(self) -> dict[int, int]:
        """Each of the :attr:`movers`' row in their translations."""
        return {j: k for k, j in enumerate(self.movers)}


def read_bvh(path: str | os.PathLike) -> BvhClip:
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            text = fh.read()
    except OSError as exc:
        raise RigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    tokens_lines = text.split("\n")
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []
    i = 0
    in_end = False
    pending_end: list[float] | None = None

    def bad(why: str) -> RigError:
        return RigError(f"{path}:{i}: not a readable BVH file ({why})")

    try:
        while i < len(tokens_lines):
            parts = tokens_lines[i].split()
            i += 1
            if not parts:
                continue
            key = parts[0].upper()
            if key in ("ROOT", "JOINT"):
                if (key == "JOINT") != bool(stack) or in_end:
                    raise bad(f"{key} {'outside' if key == 'JOINT' else 'inside'} a joint's braces")
                names.append(" ".join(parts[1:]))
                parents.append(stack[-1] if stack else -1)
                offsets.append([0.0, 0.0, 0.0])
                channels.append([])
            elif key == "END":
                if not stack:
                    raise bad("an End Site outside a joint")
                in_end = True
            elif key == "{":
                if not in_end:
                    if not names or (stack and stack[-1] == len(names) - 1):
                        raise bad("a brace that opens no joint")
                    stack.append(len(names) - 1)
            elif key == "}":
                if in_end:
                    in_end = False
                    if pending_end is not None:
                        end_sites[stack[-1]] = np.array(pending_end)
                        pending_end = None
                elif not stack:
                    raise bad("a closing brace without its joint")
                else:
                    stack.pop()
            elif key == "OFFSET":
                vals = [float(x) for x in parts[1:]]
                if len(vals) != 3 or not names:
                    raise bad("an OFFSET needs three numbers, inside a joint")
                if in_end:
                    pending_end = vals
                else:
                    offsets[-1] = vals
            elif key == "CHANNELS":
                chs = parts[2:]
                if not names or len(parts) < 2 or int(parts[1]) != len(chs) or not all(
                        c[:1].upper() in "XYZ" and c[1:].lower() in ("position", "rotation") and len(c) > 1
                        for c in chs):
                    raise bad("CHANNELS needs its count, then as many of X/Y/Z position/rotation")
                channels[-1] = chs
            elif key == "MOTION":
                break
        if not names:
            raise RigError(f"{path}: not a BVH file (no ROOT joint in a HIERARCHY section)")
        if stack or in_end:
            raise bad("a joint's braces are not closed before MOTION")
        if i >= len(tokens_lines):
            raise RigError(f"{path}: not a complete BVH file (no MOTION section)")
        n_frames = int(tokens_lines[i].split(":")[1])
        frame_time = float(tokens_lines[i + 1].split(":")[1])
        data = " ".join(tokens_lines[i + 2 :]).split()
        nch = sum(len(c) for c in channels)
        if n_frames < 1:
            raise RigError(f"{path}: no motion in the BVH file (Frames: {n_frames}; at least one frame is needed)")
        if not (math.isfinite(frame_time) and frame_time > 0):
            raise RigError(f"{path}: 'Frame Time: {frame_time}' is not a positive number of seconds")
        if len(data) < n_frames * nch:
            raise _frame_error(path, tokens_lines, i + 2, n_frames, nch) or RigError(
                f"{path}: the MOTION section has {len(data)} values for {n_frames} frames of {nch} channels (is the "
                "file cut short?)")
        try:
            motion = np.array(data[: n_frames * nch], dtype=np.float64).reshape(n_frames, nch)
        except ValueError:
            raise _frame_error(path, tokens_lines, i + 2, n_frames, nch) or RigError(
                f"{path}: a motion value is not a number") from None
    except (ValueError, IndexError) as exc:
        raise RigError(f"{path}: not a readable BVH file ({exc})") from None
    sites = np.array(list(end_sites.values())).reshape(-1, 3)
    checks: list[tuple[str, np.ndarray, float]] = [
        ("a joint offset", np.array(offsets, dtype=np.float64), MAX_BVH_OFFSET),
        ("an End Site", sites, MAX_BVH_OFFSET), ("a motion value", motion, MAX_BVH_VALUE)]
    for what, arr, bound in checks:
        wrong = ~np.isfinite(arr) | (np.abs(arr) > bound)
        if wrong.any():
            v = float(arr[wrong][0])
            raise RigError(f"{path}: {what} is {v:g}: not finite, or beyond the {bound:g} a BVH file may hold")
    clip = BvhClip(names, np.array(parents), np.array(offsets), channels, end_sites, motion, frame_time, path)
    return _z_up_to_y_up(clip) if _stands_along_z(clip) else clip


#: how much of the root-to-head direction (averaged over the rest and over the frames) must lie along
#: the file's Z, against less along its Y, for a clip to count as written Z up
Z_UP_SHARE = 0.5


def _stands_along_z(clip: BvhClip) -> bool:
    """Whether the clip was written Z up: the root-to-head direction (the first joint named like a
    head) lies mostly along the file's +Z both at rest and on average over its frames (up to 200 of
    them). Both are asked, so that a Y-up clip of someone lying down is kept as it is, and so is a
    Z-up rest whose motion turns the body Y up (some exporters do)."""
    head = next((j for j, n in enumerate(clip.names) if "head" in n.lower()), None)
    if head is None or head == 0:
        return False
    rest, _ = rest_positions(clip)
    d_rest = rest[head] - rest[0]
    n = float(np.linalg.norm(d_rest))
    if n <= 0 or d_rest[2] / n <= Z_UP_SHARE or d_rest[2] <= abs(d_rest[1]):
        return False
    frames = np.unique(np.linspace(0, clip.n_frames - 1, min(clip.n_frames, 200)).astype(np.int64))
    lq, rt = local_rotations(clip, frames)
    wp, _ = _fk_file(clip, lq, rt)
    d = wp[:, head] - wp[:, 0]
    d = (d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)).mean(axis=0)
    return bool(d[2] > Z_UP_SHARE and d[2] > abs(d[1]))


#: a Z-up file's axes as Y-up ones, (x, y, z) -> (x, z, -y); its channels: a turn about Z is one
#: about Y, one about Y is one about -Z, a Y position is a -Z one and a Z position a Y one
_Z_TO_Y_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
_Z_TO_Y_CHANNEL = {"x": ("X", 1.0), "y": ("Z", -1.0), "z": ("Y", 1.0)}


def _z_up_to_y_up(clip: BvhClip) -> BvhClip:
    """The Z-up clip written Y up: the same motion, every offset and channel in the turned axes."""
    chans, sign = [], []
    for chs in clip.channels:
        row = []
        for ch in chs:
            axis, sg = _Z_TO_Y_CHANNEL[ch[0].lower()]
            row.append(axis + ch[1:].lower())
            sign.append(sg)
        chans.append(row)
    return BvhClip(clip.names, clip.parents, clip.offsets @ _Z_TO_Y_AXES.T, chans,
                   {j: e @ _Z_TO_Y_AXES.T for j, e in clip.end_sites.items()}, clip.motion * np.array(sign),
                   clip.frame_time, clip.path, up="Z")


def _frame_error(path: str, lines: list[str], first: int, n_frames: int, nch: int) -> RigError | None:
    """The first frame line (one frame a line, as BVH files are written) that is not ``nch`` numbers,
    as a one-line error naming its line and what is wrong; None when every line is well formed."""
    frame = 0
    for k in range(first, len(lines)):
        vals = lines[k].split()
        if not vals:
            continue
        frame += 1
        if frame > n_frames:
            return None
        bad = next((v for v in vals if not _is_number(v)), None)
        if bad is not None:
            hint = ""
            if "," in bad:
                hint = " (commas? BVH numbers are separated by spaces and written with a decimal point)"
            return RigError(f"{path}:{k + 1}: frame {frame}: {bad!r} is not a number{hint}")
        if len(vals) != nch:
            return RigError(f"{path}:{k + 1}: frame {frame} has {len(vals)} values, the hierarchy's channels need "
                            f"{nch}")
    return None


def _is_number(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


def _axis_quat(axis: str, ang: np.ndarray) -> np.ndarray:
    v = {"X": [1.0, 0, 0], "Y": [0, 1.0, 0], "Z": [0, 0, 1.0]}[axis]
    return rq.qfrom_axis_angle(np.array(v), ang)


def local_rotations(clip: BvhClip, frames: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint local rotations (F, J, 4) in file axes, and the translations (F, M, 3) from their
    OFFSETs of the :attr:`BvhClip.movers` (the root first), in file units. A position channel gives
    its joint's place in its parent's frame itself, not a shift from its OFFSET, as Blender's
    importer reads it (and most readers do): the OFFSET counts only on an axis the joint has no
    position channel for."""
    m = clip.motion if frames is None else clip.motion[frames]
    F = m.shape[0]
    J = len(clip.names)
    q = np.zeros((F, J, 4))
    q[..., 0] = 1.0
    slot = clip.mover_slots
    move_t = np.zeros((F, len(slot), 3))
    col = 0
    for j, chs in enumerate(clip.channels):
        r = np.tile(np.array([1.0, 0, 0, 0]), (F, 1))
        for ch in chs:
            v = m[:, col]
            col += 1
            kind = ch[1:].lower()
            if kind == "rotation":
                r = rq.qmul(r, _axis_quat(ch[0].upper(), np.radians(v)))
            elif kind == "position":
                axis = "XYZ".index(ch[0].upper())
                move_t[:, slot[j], axis] = v - clip.offsets[j][axis]
        q[:, j] = r
    return q, move_t


def fk_world(clip: BvhClip, local_q: np.ndarray, move_t: np.ndarray, unit: float) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions (F, J, 3) metres and orientations (F, J, 4), in Blender space, from
    :func:`local_rotations`' two arrays."""
    wp, wq = _fk_file(clip, local_q, move_t)
    return (wp @ C.T) * unit, rq.qmul(rq.qmul(C_Q, wq), rq.qconj(C_Q))


def _fk_file(clip: BvhClip, local_q: np.ndarray, move_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions (F, J, 3) and orientations (F, J, 4) in file units and file axes, from
    :func:`local_rotations`' two arrays."""
    F, J = local_q.shape[:2]
    wq = np.empty_like(local_q)
    wp = np.empty((F, J, 3))
    slot = clip.mover_slots
    for j in range(J):
        p = clip.parents[j]
        off = clip.offsets[j] + move_t[:, slot[j]] if j in slot else clip.offsets[j]
        if p < 0:
            wq[:, j] = local_q[:, j]
            wp[:, j] = off
        else:
            wq[:, j] = rq.qmul(wq[:, p], local_q[:, j])
            wp[:, j] = wp[:, p] + rq.qrot(wq[:, p], off)
    return wp, wq


def rest_positions(clip: BvhClip) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Rest joint positions (J, 3) and end sites, file units and file axes."""
    J = len(clip.names)
    p = np.zeros((J, 3))
    for j in range(J):
        par = clip.parents[j]
        p[j] = clip.offsets[j] + (p[par] if par >= 0 else 0.0)
    ends = {j: p[j] + e for j, e in clip.end_sites.items()}
    return p, ends


#: joints only the CMU database's BVH conversion has (cgspeed's, in its own unit); a person is 0.8-2.3 m tall
CMU_JOINTS = ("LHipJoint", "RHipJoint", "LowerBack", "Neck1")
PERSON_HEIGHT_M = (0.8, 2.3)


def guess_unit(clip: BvhClip) -> tuple[str, float]:
    """Metres per file unit: CMU's own for the CMU conversion's skeleton when it gives a person's
    height (a child's too), else the candidate that makes the rest skeleton closest to 1.7 m tall
    (``--unit`` says otherwise)."""
    p, ends = rest_positions(clip)
    allp = np.concatenate([p] + [e[None] for e in ends.values()]) if ends else p
    height = float(allp[:, 1].max() - allp[:, 1].min())
    if height <= 0:
        return "m", 1.0
    cmu = dict(UNIT_CANDIDATES)["cmu"]
    if all(n in clip.names for n in CMU_JOINTS) and PERSON_HEIGHT_M[0] <= height * cmu <= PERSON_HEIGHT_M[1]:
        return "cmu", cmu
    return min(UNIT_CANDIDATES, key=lambda c: abs(np.log(height * c[1] / 1.7)))


def parse_unit(text: str) -> tuple[str, float]:
    """A ``--unit``: a unit's name (:data:`UNIT_CANDIDATES`) or metres per file unit."""
    names = dict(UNIT_CANDIDATES)
    if text in names:
        return text, names[text]
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (1e-5 <= v <= 100.0):  # written so that NaN fails too
        raise AvatarGoError(f"--unit {text}: give one of {', '.join(names)} or metres per file unit "
                            "(between 0.00001 and 100)")
    return "given", v


def rig_from_bvh(clip: BvhClip, unit: float, name: str = "bvh") -> Rig:
    """A :class:`Rig` for a BVH skeleton (bones along world axes at rest), Blender space, metres."""
    p, ends = rest_positions(clip)
    J = len(clip.names)
    heads = (p @ C.T) * unit
    tails = heads.copy()
    kids: dict[int, list[int]] = {}
    for j in range(J):
        if clip.parents[j] >= 0:
            kids.setdefault(int(clip.parents[j]), []).append(j)
    for j in range(J):
        if j in ends:
            tails[j] = (ends[j] @ C.T) * unit
        elif j in kids:
            tails[j] = heads[kids[j]].mean(axis=0)
        if np.linalg.norm(tails[j] - heads[j]) < 1e-6:
            tails[j] = heads[j] + np.array([0.0, 0.0, 0.01])
    rest = np.tile(np.eye(4), (J, 1, 1))
    rest[:, :3, 3] = heads
    return Rig(name=name, names=list(clip.names), parents=clip.parents, rest_local=rest, tails_local=tails,
               object_matrix=np.eye(4), floor=None)
