"""A stand-in for the one piece of hardware that is not here: SteamVR's ``IVRSystem``, answering
from a recorded tracker log with the real ``openvr`` package's structures (poses, controller states,
events), so :class:`SteamVRSource` runs its real code path. Devices can drop out and come back
under another index, as trackers do when they power-cycle."""
from __future__ import annotations

import numpy as np
import openvr

from avatargo_addon.core import rotations as rq
from avatargo_addon.core.conventions import blender_to_vr_pos, blender_to_vr_quat
from avatargo_addon.core.sampling import sample_track, sample_trigger

CLASS = {"hmd": openvr.TrackedDeviceClass_HMD, "controller": openvr.TrackedDeviceClass_Controller,
         "tracker": openvr.TrackedDeviceClass_GenericTracker}


class LogBackedVRSystem:
    def __init__(self, log, clock):
        self.log, self.clock = log, clock
        self.tracks = list(log.devices.values())
        self.index = {d.id: i + 1 for i, d in enumerate(self.tracks)}  # 0 is the HMD's slot in SteamVR
        hmd = next(d for d in self.tracks if d.cls == "hmd")
        others = [d for d in self.tracks if d is not hmd]
        self.index = {hmd.id: 0, **{d.id: k + 1 for k, d in enumerate(others)}}
        self.offline: set[str] = set()
        self.events: list[tuple[int, int]] = []
        self.hands = {}
        for d in self.tracks:
            if d.cls == "controller" and d.role in ("left_hand", "right_hand"):
                self.hands[d.id] = 1 if d.role == "left_hand" else 2

    def _by_index(self, i):
        for d in self.tracks:
            if self.index.get(d.id) == i and d.id not in self.offline:
                return d
        return None

    # --- what the tests do to the "hardware" ---
    def power_cycle(self, serial: str, new_index: int) -> None:
        self.events.append((openvr.VREvent_TrackedDeviceDeactivated, self.index[serial]))
        self.index[serial] = new_index
        self.events.append((openvr.VREvent_TrackedDeviceActivated, new_index))

    # --- IVRSystem ---
    def getTrackedDeviceClass(self, i):
        d = self._by_index(i)
        return CLASS[d.cls] if d else openvr.TrackedDeviceClass_Invalid

    def getStringTrackedDeviceProperty(self, i, prop):
        d = self._by_index(i)
        if d is None:
            return ""
        if prop == openvr.Prop_SerialNumber_String:
            return d.id
        if prop == openvr.Prop_RenderModelName_String:
            return {
                "hmd": "generic_hmd",
                "controller": "vr_controller_vive_1_5",
                "tracker": "{htc}vr_tracker_vive_3_0",
            }[d.cls]
        return ""

    def getControllerRoleForTrackedDeviceIndex(self, i):
        d = self._by_index(i)
        return self.hands.get(d.id, 0) if d else 0

    def pollNextEvent(self, event):
        if not self.events:
            return False
        kind, i = self.events.pop(0)
        event.eventType = kind
        event.trackedDeviceIndex = i
        return True

    def getDeviceToAbsoluteTrackingPose(self, universe, predicted, buf):
        assert universe == openvr.TrackingUniverseStanding
        t = self.clock()
        for i in range(len(buf)):
            buf[i].bDeviceIsConnected = False
            buf[i].bPoseIsValid = False
        for d in self.tracks:
            if d.id in self.offline:
                continue
            p, q, held = sample_track(d.in_blender(), np.array([t]))  # the pose now, as SteamVR predicts it
            m = np.zeros((3, 4))
            m[:, :3] = rq.qtomat(blender_to_vr_quat(q[0]))
            m[:, 3] = blender_to_vr_pos(p[0])
            pose = buf[self.index[d.id]]
            for r in range(3):
                for c in range(4):
                    pose.mDeviceToAbsoluteTracking[r][c] = float(m[r, c])
            pose.bDeviceIsConnected = True
            pose.bPoseIsValid = not bool(held[0])
            pose.eTrackingResult = (
                openvr.TrackingResult_Running_OK if not held[0] else openvr.TrackingResult_Running_OutOfRange
            )
        return buf

    def getControllerState(self, i):
        d = self._by_index(i)
        state = openvr.VRControllerState_t()
        if d is None:
            return False, state
        v = sample_trigger(d.in_blender(), np.array([self.clock()]))[0]
        state.rAxis[1].x = 0.0 if np.isnan(v) else float(v)
        return True, state
