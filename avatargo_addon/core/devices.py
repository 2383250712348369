"""The six tracked devices AvatarGo needs, their classes and the joints they drive (no bpy).

Every array laid out per device role (the solve's inputs, the calibration's offsets, the live
rings' role rows) follows :data:`DEVICE_ROLES`.
"""
from __future__ import annotations

from .errors import counted

#: the device roles, in the order of every per-role array
DEVICE_ROLES = ("head", "left_hand", "right_hand", "waist", "left_foot", "right_foot")
#: SteamVR device classes a log may name
CLASSES = ("hmd", "controller", "tracker")
#: how many devices of each class a session needs: an HMD, two controllers, three trackers
NEEDED = {"hmd": 1, "controller": 2, "tracker": 3}
#: the class of each role's device
CLASS_OF = {"head": "hmd", "left_hand": "controller", "right_hand": "controller", "waist": "tracker",
            "left_foot": "tracker", "right_foot": "tracker"}
#: the joint (humanoid role) each device drives
JOINT_OF = {"head": "head", "left_hand": "left_hand", "right_hand": "right_hand", "waist": "hips",
            "left_foot": "left_foot", "right_foot": "right_foot"}
#: the name of each device's end effector in reports (the joint it drives)
EFFECTOR_OF = {"head": "head", "left_hand": "left_wrist", "right_hand": "right_wrist", "waist": "root",
               "left_foot": "left_ankle", "right_foot": "right_ankle"}
#: rows of :data:`DEVICE_ROLES` that are controllers (the hands, whose triggers close the grip)
HAND_ROWS = tuple(k for k, r in enumerate(DEVICE_ROLES) if CLASS_OF[r] == "controller")


def needs_message(have: dict[str, int]) -> str:
    """What is missing of :data:`NEEDED` for the counts ``have`` (class -> devices), e.g.
    ``"1 controller, 2 trackers"``; empty when the set is complete."""
    short = [(c, NEEDED[c] - have.get(c, 0)) for c in CLASSES if have.get(c, 0) < NEEDED[c]]
    return ", ".join(counted(n, c) for c, n in short)


def counts_text(have: dict[str, int]) -> str:
    """``"1 hmd, 2 controllers, 3 trackers"`` for the counts ``have`` (class -> devices)."""
    return f"{have.get('hmd', 0)} hmd, {have.get('controller', 0)} controllers, {have.get('tracker', 0)} trackers"
