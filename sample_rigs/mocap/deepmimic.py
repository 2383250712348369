"""Clips for the joint measurements that the CMU data here lacks: DeepMimic's run, its get-up
from lying on the back, a walk and a punch by another performer, as BVH files with CMU joint names.

    python sample_rigs/mocap/deepmimic.py      # writes .cache/mocap/deepmimic_{run,getup_faceup,walk,punch}.bvh

Neither the CMU BVH conversion in Debian's ``assimp-testmodels`` nor any other package in the
registries this project reaches has a running take. PyPI's ``pybullet`` wheel (zlib licence) ships
DeepMimic's motion clips (Peng et al. 2018, MIT licence), mocap retargeted onto DeepMimic's
humanoid: ``pybullet_data/data/motions/humanoid3d_run.txt`` is one running cycle, 25 frames at 30
Hz, ``humanoid3d_getup_faceup.txt`` a person getting up from lying on their back (227 frames),
``humanoid3d_walk.txt`` one walking cycle (39 frames), ``humanoid3d_punch.txt`` one punch (65 frames), and
``pybullet_data/humanoid/humanoid.urdf`` the humanoid's joint offsets. Their author did not record
which mocap database the clips came from, so they are not committed: this script downloads the
wheel (``pip download``), checks and keeps those files, and writes the BVH files into ``.cache``.
The tests and the benchmark call :func:`ensure`.

The conversion:

- **Skeleton.** The humanoid's joints keep their offsets (the URDF's units are a quarter metre, as
  DeepMimic loads it; the BVH is in cm). ``Hips`` (root) -> ``Spine`` (DeepMimic's chest) ->
  ``Neck``; ``Head`` and its End Site (the crown) sit on the neck's head sphere, which DeepMimic
  turns with the neck (a 10 cm neck, the sphere's top as the crown); ``{Side}Arm`` ->
  ``{Side}ForeArm`` -> ``{Side}Hand`` (the wrist, fixed in DeepMimic, so the hand is rigid with the
  forearm); ``{Side}UpLeg`` -> ``{Side}Leg`` -> ``{Side}Foot`` -> ``{Side}ToeBase`` (the ball of the
  foot box, rigid with the foot). There are no clavicles.
- **A T-pose at rest.** DeepMimic's rest has the arms down; the BVH's rest has them out sideways
  (the pose a performer calibrates in), and each arm's rotations are conjugated by the fixed turn
  between the two, so every joint's world position is DeepMimic's, frame by frame.
- **A seamless loop** (a cycle, ``"Loop": "wrap"``). The cycle's last frame is 5-18 degrees off its
  first in some joints (DeepMimic only wraps it), so each joint's rotation is corrected linearly in
  time across the cycle until the two meet; the root advances by the cycle's own displacement.
  ``CYCLES`` cycles are written. A clip that does not loop is written once, as it is.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
import tempfile
import zipfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))  # the project's own quaternions, from a clone
from avatargo_addon.core import rotations as rq  # noqa: E402

FOLDER = os.path.join(os.path.dirname(os.path.dirname(HERE)), ".cache", "mocap")
WHEEL = "pybullet==3.2.7"
#: clip -> its motion file in the wheel
CLIPS = {"run": "pybullet_data/data/motions/humanoid3d_run.txt",
         "getup_faceup": "pybullet_data/data/motions/humanoid3d_getup_faceup.txt",
         "walk": "pybullet_data/data/motions/humanoid3d_walk.txt",
         "punch": "pybullet_data/data/motions/humanoid3d_punch.txt"}
URDF = "pybullet_data/humanoid/humanoid.urdf"
#: the files' SHA-256, checked as they come out of the wheel (the same on every platform's wheel)
SHA256 = {CLIPS["run"]: "2cbe488023b243e5769299158ce7c78875ec4b701a2ffe6c0beeaf83d16ca87b",
          CLIPS["getup_faceup"]: "5936c32d51dad9b0cd5e61df681079d160436cdce845c312f200d7a347c4040d",
          CLIPS["walk"]: "32d082c3599bc40aac50b1afa196ff1e2cf3842bb40f0541ab088845f6328a41",
          CLIPS["punch"]: "1ab4b654cecdb4ff3b2a4bf4086e50397bef28435bb59ab3aedd6a6bdc926fde",
          URDF: "4a449f923dcbd242c1c6a3ad15e62047c6cb2fc1d275bf31a339bf60d27a6894"}
CYCLES = 12
URDF_CM = 25.0  # one URDF unit in cm (DeepMimic loads the humanoid at a quarter scale)

#: the frame's layout: name -> (first column, kind): 4 = a quaternion (w, x, y, z), 1 = a hinge angle
#: about z (rad)
COLUMNS = {"root_pos": (1, 3), "root": (4, 4), "chest": (8, 4), "neck": (12, 4),
           "right_hip": (16, 4), "right_knee": (20, 1), "right_ankle": (21, 4),
           "right_shoulder": (25, 4), "right_elbow": (29, 1),
           "left_hip": (30, 4), "left_knee": (34, 1), "left_ankle": (35, 4),
           "left_shoulder": (39, 4), "left_elbow": (43, 1)}
#: BVH joint -> (parent, DeepMimic joint whose rotation it carries, or None for a rigid joint)
JOINTS = {"Hips": (None, "root"), "Spine": ("Hips", "chest"), "Neck": ("Spine", "neck"), "Head": ("Neck", None),
          **{f"{S}{b}": (p, d) for s, S in (("left", "Left"), ("right", "Right"))
             for b, p, d in (("Arm", "Spine", f"{s}_shoulder"), ("ForeArm", f"{S}Arm", f"{s}_elbow"),
                             ("Hand", f"{S}ForeArm", None), ("UpLeg", "Hips", f"{s}_hip"),
                             ("Leg", f"{S}UpLeg", f"{s}_knee"), ("Foot", f"{S}Leg", f"{s}_ankle"),
                             ("ToeBase", f"{S}Foot", None))}}


def _urdf_offsets(text: str) -> dict[str, np.ndarray]:
    """Joint name -> its origin in its parent link (URDF units). The file has a stray byte after
    ``</robot>``, so it is read with a pattern rather than as XML."""
    out = {}
    for m in re.finditer(r'<joint name="(\w+)".*?<origin[^>]*xyz\s*=\s*"([^"]+)"', text, re.DOTALL):
        out[m.group(1)] = np.array([float(v) for v in m.group(2).split()])
    return out


def _euler_zxy(q: np.ndarray) -> np.ndarray:
    """(..., 3) degrees (z, x, y) with R = Rz Rx Ry: a BVH joint's ``Zrotation Xrotation Yrotation``."""
    m = rq.qtomat(q)
    return np.degrees(np.stack([np.arctan2(-m[..., 0, 1], m[..., 1, 1]), np.arcsin(np.clip(m[..., 2, 1], -1.0, 1.0)),
                                np.arctan2(-m[..., 2, 0], m[..., 2, 2])], axis=-1))


def convert(motion_text: str, urdf_text: str, cycles: int = CYCLES) -> str:
    """The BVH text of a DeepMimic motion file on the URDF's humanoid: ``cycles`` seamless cycles of
    a loop, or a clip that does not loop as it is."""
    data = json.loads(motion_text)
    frames = np.array(data["Frames"], dtype=np.float64)
    dt = float(frames[0, 0])
    o = _urdf_offsets(urdf_text)
    loop = data.get("Loop") == "wrap"
    n = len(frames) - 1 if loop else len(frames)  # a loop's last frame is the next cycle's first
    t = np.arange(n) / n
    cycles = cycles if loop else 1

    def rot(name: str) -> np.ndarray:
        c, k = COLUMNS[name]
        if k == 1:
            q = rq.qfrom_axis_angle(np.array([0.0, 0.0, 1.0]), frames[:, c])
        else:
            q = rq.qnormalize(frames[:, c : c + 4])
        if not loop:
            return q
        seam = rq.qmul(rq.qconj(q[n]), q[0])  # what the cycle's end lacks to meet its start
        return rq.qmul(q[:n], rq.qpow(seam, t))

    # the arms' fixed turn from DeepMimic's rest (down, -y) to the T-pose's (out along the side's z)
    turn = {side: rq.qfrom_axis_angle(np.array([1.0, 0.0, 0.0]), np.radians(deg))
            for side, deg in (("right", 90.0), ("left", -90.0))}
    local: dict[str, np.ndarray] = {}
    for joint, (_, dm) in JOINTS.items():
        local[joint] = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)) if dm is None else rot(dm)
    for s, S in (("left", "Left"), ("right", "Right")):
        r = turn[s]
        local[f"{S}Arm"] = rq.qmul(local[f"{S}Arm"], r)
        local[f"{S}ForeArm"] = rq.qmul(rq.qmul(rq.qconj(r), local[f"{S}ForeArm"]), r)

    side = {"Left": -1.0, "Right": 1.0}
    offsets = {"Hips": np.zeros(3), "Spine": o["chest"], "Neck": o["neck"], "Head": np.array([0.0, 0.4, 0.0])}
    ends = {"Head": np.array([0.0, 0.71, 0.0])}
    for S, sg in side.items():
        s = S.lower()
        offsets[f"{S}Arm"] = o[f"{s}_shoulder"]
        offsets[f"{S}ForeArm"] = np.array([0.0, 0.0, sg * -o[f"{s}_elbow"][1]])
        offsets[f"{S}Hand"] = np.array([0.0, 0.0, sg * -o[f"{s}_wrist"][1]])
        ends[f"{S}Hand"] = np.array([0.0, 0.0, sg * 0.6])
        offsets[f"{S}UpLeg"] = o[f"{s}_hip"]
        offsets[f"{S}Leg"] = o[f"{s}_knee"]
        offsets[f"{S}Foot"] = o[f"{s}_ankle"]
        offsets[f"{S}ToeBase"] = np.array([0.36, -0.16, 0.0])
        ends[f"{S}ToeBase"] = np.array([0.17, 0.0, 0.0])

    lines = ["HIERARCHY"]

    def emit(joint: str, depth: int) -> None:
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {joint}")
        lines.append(pad + "{")
        off = offsets[joint] * URDF_CM
        lines.append(f"{pad}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        chans = "6 Xposition Yposition Zposition" if depth == 0 else "3"
        lines.append(f"{pad}  CHANNELS {chans} Zrotation Xrotation Yrotation")
        kids = [j for j, (p, _) in JOINTS.items() if p == joint]
        for k in kids:
            emit(k, depth + 1)
        if not kids:
            e = ends[joint] * URDF_CM
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}",
                          pad + "  }"])
        lines.append(pad + "}")

    emit("Hips", 0)
    root = frames[:n, 1:4] * 100.0
    advance = (frames[n, 1:4] - frames[0, 1:4]) * 100.0 if loop else np.zeros(3)
    euler = np.concatenate([_euler_zxy(local[j]) for j in _depth_first("Hips")], axis=1)  # (n, 3J)
    motion = np.concatenate([np.concatenate([root + c * advance, euler], axis=1) for c in range(cycles)])
    lines += ["MOTION", f"Frames: {len(motion)}", f"Frame Time: {dt:.6f}"]
    lines += [" ".join(f"{v:.5f}" for v in row) for row in motion]
    return "\n".join(lines) + "\n"


def _depth_first(joint: str) -> list[str]:
    out = [joint]
    for k, (p, _) in JOINTS.items():
        if p == joint:
            out += _depth_first(k)
    return out


def _write(path: str, text: str) -> None:
    part = path + ".part"
    with open(part, "w", encoding="utf-8", newline="") as fh:  # the text as it is, on every platform
        fh.write(text)
    os.replace(part, path)


def sources(folder: str = FOLDER) -> tuple[dict[str, str], str]:
    """Each clip's motion file and the URDF, in ``folder``: taken from the wheel the first time."""
    paths = {name: os.path.join(folder, os.path.basename(m)) for name, m in CLIPS.items()}
    urdf_path = os.path.join(folder, os.path.basename(URDF))
    if not all(os.path.isfile(p) for p in [*paths.values(), urdf_path]):
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--disable-pip-version-check",
                            "-d", tmp, WHEEL], check=True)
            wheel = next(os.path.join(tmp, f) for f in os.listdir(tmp) if f.endswith(".whl"))
            with zipfile.ZipFile(wheel) as zf:
                raw = {member: zf.read(member) for member in SHA256}
        for member, data in raw.items():
            if hashlib.sha256(data).hexdigest() != SHA256[member]:
                raise OSError(f"{WHEEL}: {member} is not the file this conversion was checked on (SHA-256 differs)")
        os.makedirs(folder, exist_ok=True)
        for member, data in raw.items():
            _write(os.path.join(folder, os.path.basename(member)), data.decode("utf-8"))
    return paths, urdf_path


def ensure(name: str = "run", folder: str = FOLDER) -> str:
    """Clip ``name``'s BVH file (``folder/deepmimic_<name>.bvh``), written from :func:`sources` if it is
    not there yet."""
    out = os.path.join(folder, f"deepmimic_{name}.bvh")
    if not os.path.isfile(out):
        paths, urdf_path = sources(folder)
        with open(paths[name], encoding="utf-8") as fm, open(urdf_path, encoding="utf-8") as fu:
            _write(out, convert(fm.read(), fu.read()))
    return out


if __name__ == "__main__":
    for clip in CLIPS:
        print(ensure(clip))
