"""Live device sources (no bpy): a replay of a recorded log, and SteamVR through ``openvr``.

A source is polled once per tick and returns every sample that arrived since the last poll as one
:class:`Samples` batch, in the log's own terms: SteamVR standing-universe positions and quaternions,
device ids that are serial numbers, times in seconds on the source's clock. The live session (and
the recorder) never see where the samples came from, so a replayed log and a headset take the same
code path.
"""
from __future__ import annotations

import contextlib
import ctypes
import time
from dataclasses import dataclass

import numpy as np

from . import rotations as rq
from .errors import SourceError
from .logio import CONTROLLER_KEY, TrackerLog
from .silence import silenced

_FIELDS = ("t", "dev", "p", "q", "valid", "trigger", "grip", "arrived")


@dataclass
class DeviceInfo:
    serial: str
    cls: str  # hmd | controller | tracker
    hint: str = ""  # a role the source names (SteamVR's left/right hand; a log's role column)
    model: str = ""  # render model or controller type, for the panel
    index: int = -1  # SteamVR's device index (changes when a device reconnects; never a key)
    connected: bool = True


@dataclass
class Samples:
    """A batch of samples in time order. ``dev`` indexes :attr:`Source.devices`."""

    t: np.ndarray  # (n,)
    dev: np.ndarray  # (n,) int
    p: np.ndarray  # (n, 3) SteamVR space
    q: np.ndarray  # (n, 4) (w, x, y, z), SteamVR space
    valid: np.ndarray  # (n,) bool
    trigger: np.ndarray  # (n,) 0..1, NaN: none
    grip: np.ndarray  # (n,) 0..1, NaN: none
    #: (n,) when each sample reached this process (``time.perf_counter`` seconds): the start of the
    #: latency the tick adds (None: now)
    arrived: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.arrived is None:
            self.arrived = np.full(self.t.shape[0], time.perf_counter())

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    def select(self, keep: np.ndarray) -> Samples:
        """The samples where ``keep`` (n,) is True."""
        return Samples(*(getattr(self, f)[keep] for f in _FIELDS))

    @classmethod
    def concat(cls, parts: list[Samples]) -> Samples:
        """Consecutive batches as one."""
        return parts[0] if len(parts) == 1 else cls(*(np.concatenate([getattr(x, f) for x in parts]) for f in _FIELDS))


class Source:
    """Base: ``devices`` grows as devices appear (never reordered); ``status`` is a plain sentence
    for the panel when something is wrong ("" when all is well)."""

    kind = "source"

    def __init__(self) -> None:
        self.devices: list[DeviceInfo] = []
        self.status = ""
        self.meta: dict[str, str] = {}

    def now(self) -> float:
        raise NotImplementedError

    def poll(self) -> Samples | None:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def wait(self, timeout: float) -> None:
        """Sleep until the next tick is due (``timeout`` seconds); a source whose samples can be
        waited for (VMC) wakes up as soon as one arrives."""
        if timeout > 0:
            time.sleep(timeout)

    def roles_known(self, roles: dict[str, str]) -> None:
        """The T-pose identified the devices' roles (role -> device id); a source may use it (VMC:
        which controller a hand's trigger messages belong to)."""

    @property
    def finished(self) -> bool:
        return False


class VirtualClock:
    """A clock that moves only when told: ``--fast`` replays, tests and the benchmark."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


class ReplaySource(Source):
    """A recorded log played back on a clock: in real time (``time.perf_counter``), at ``speed``,
    looping when asked (each loop's times continue after the last, so a recording of a looped
    replay is a valid log), or on a :class:`VirtualClock`."""

    kind = "replay"

    def __init__(self, log: TrackerLog, speed: float = 1.0, loop: bool = False, clock=None) -> None:
        super().__init__()
        if not (0.05 <= speed <= 20.0):
            raise SourceError(f"replay speed {speed:g}: must be between 0.05 and 20")
        self.log = log
        self.speed = float(speed)
        self.loop = bool(loop)
        self.clock = clock or time.perf_counter
        self.devices = [DeviceInfo(d.id, d.cls, d.role, model="replay") for d in log.devices.values()]
        self.meta = {k: v for k, v in log.meta.items() if k == CONTROLLER_KEY}
        tracks = list(log.devices.values())
        n = [d.n for d in tracks]
        t = np.concatenate([d.t for d in tracks])
        dev = np.repeat(np.arange(len(tracks)), n)
        order = np.lexsort((dev, t))  # time, then device order: the order the log is written in
        trig = [d.trigger if d.trigger is not None else np.full(d.n, np.nan) for d in tracks]
        grip = [d.grip if d.grip is not None else np.full(d.n, np.nan) for d in tracks]
        self._t = t[order]
        self._dev = dev[order]
        self._p = np.concatenate([d.p for d in tracks])[order]
        self._q = np.concatenate([d.q for d in tracks])[order]
        self._valid = np.concatenate([d.valid for d in tracks])[order]
        self._trig = np.concatenate(trig)[order]
        self._grip = np.concatenate(grip)[order]
        self.t0 = float(self._t[0])
        step = float(np.median(np.diff(tracks[0].t))) if tracks[0].n > 1 else 1.0 / 90.0
        self.period = float(self._t[-1] - self._t[0]) + step  # one loop, in log seconds
        self._start = self.clock()
        self._next = 0  # next row to deliver
        self._loops = 0

    def now(self) -> float:
        return self.t0 + (self.clock() - self._start) * self.speed

    def rewind(self) -> None:
        """Start again from the log's first sample, now."""
        self._start, self._next, self._loops = self.clock(), 0, 0

    def use_clock(self, clock) -> None:
        """Play on ``clock`` from where the replay is now (a :class:`VirtualClock` for ``--fast``)."""
        at = self.now()
        self.clock = clock
        self._start = clock() - (at - self.t0) / self.speed

    @property
    def finished(self) -> bool:
        return not self.loop and self._next >= self._t.shape[0]

    def poll(self) -> Samples | None:
        now = self.now()
        parts = []
        while True:
            off = self._loops * self.period
            end = int(np.searchsorted(self._t, now - off, side="right"))
            if end > self._next:
                s = slice(self._next, end)
                if self.clock is time.perf_counter:  # each sample arrived when it fell due
                    arrived = self._start + (self._t[s] + off - self.t0) / self.speed
                else:
                    arrived = np.full(end - self._next, time.perf_counter())
                parts.append(Samples(self._t[s] + off, self._dev[s], self._p[s], self._q[s], self._valid[s],
                                     self._trig[s], self._grip[s], arrived))
                self._next = end
            if self.loop and self._next >= self._t.shape[0]:
                self._loops += 1
                self._next = 0
                continue
            break
        return Samples.concat(parts) if parts else None


# --- SteamVR --------------------------------------------------------------------------------

_CLASS = {1: "hmd", 2: "controller", 3: "tracker"}  # TrackedDeviceClass: HMD, Controller, GenericTracker
_HAND = {1: "left_hand", 2: "right_hand"}  # ETrackedControllerRole
_RUNNING_OK = 200  # ETrackingResult.TrackingResult_Running_OK
_BUTTON_GRIP = 2  # EVRButtonId.k_EButton_Grip


def openvr_message(exc: BaseException) -> str:
    """A plain sentence for an OpenVR initialisation failure."""
    name = type(exc).__name__
    if "PathRegistryNotFound" in name or "InstallationNotFound" in name or "InstallationCorrupt" in name:
        return "SteamVR is not installed on this computer: install Steam and SteamVR, or use Replay with a recorded log"
    if "NoServerForBackgroundApp" in name or "NoServer" in name or "IPCFailed" in name or "Connect" in name:
        return "SteamVR is not running: start SteamVR, then press Connect"
    if "HmdNotFound" in name or "NotReady" in name or "HmdDriverIdIsNone" in name:
        return "SteamVR found no headset: connect it and wake it up (put it on or move it), then press Connect"
    return f"SteamVR could not be reached ({name}); is SteamVR running?"


def _pose_dtype(openvr) -> np.dtype:
    """``TrackedDevicePose_t`` as a numpy record, laid out from the ctypes structure itself."""
    T = openvr.TrackedDevicePose_t
    return np.dtype({"names": ["m", "result", "valid", "connected"],
                     "formats": [("<f4", (3, 4)), "<i4", "u1", "u1"],
                     "offsets": [T.mDeviceToAbsoluteTracking.offset, T.eTrackingResult.offset, T.bPoseIsValid.offset,
                                 T.bDeviceIsConnected.offset],
                     "itemsize": ctypes.sizeof(T)})


class SteamVRSource(Source):
    """Poses from a running SteamVR, as a background application (never a scene application: it
    would take over the compositor). Polled without blocking, once per tick. Devices are keyed by
    serial number: a tracker that reconnects under a new index keeps its place and its role.
    ``system`` replaces ``openvr.init`` (tests: an object with the same methods, fed from a log)."""

    kind = "steamvr"

    def __init__(self, system=None, clock=None) -> None:
        super().__init__()
        try:
            import openvr  # noqa: PLC0415 - only a SteamVR session needs it (a replay does not)
        except ImportError:
            raise SourceError("the openvr package is not available: reinstall the AvatarGo extension") from None
        self.openvr = openvr
        self.clock = clock or time.perf_counter
        self._owns = system is None
        if system is None:
            try:
                with silenced("stderr"):  # libopenvr_api prints its own diagnostics; ours is plainer
                    system = openvr.init(openvr.VRApplication_Background)
            except openvr.error_code.InitError as exc:
                raise SourceError(openvr_message(exc)) from None
            except OSError as exc:  # the bundled libopenvr_api did not load
                raise SourceError(f"the OpenVR library could not be loaded ({exc})") from None
        self.vr = system
        n = openvr.k_unMaxTrackedDeviceCount
        self._buf = (openvr.TrackedDevicePose_t * n)()
        self._n = n
        self._raw = np.frombuffer(self._buf, dtype=_pose_dtype(openvr), count=n)
        self._by_index: dict[int, int] = {}  # SteamVR index -> row in self.devices
        self._by_serial: dict[str, int] = {}
        self._event = openvr.VREvent_t()
        self._start = self.clock()
        self._last_t = -1.0
        self.meta = {}

    def now(self) -> float:
        return self.clock() - self._start

    def _device_at(self, i: int) -> int | None:
        """Row of the device at SteamVR index ``i``, looked up (and keyed by serial) on first sight."""
        row = self._by_index.get(i)
        if row is not None:
            return row
        ov = self.openvr
        cls = _CLASS.get(int(self.vr.getTrackedDeviceClass(i)))
        if cls is None:
            return None
        serial = self._string(i, ov.Prop_SerialNumber_String)
        if not serial:
            return None  # not ready yet: asked again on the next poll
        model = self._string(i, ov.Prop_RenderModelName_String)
        if cls == "controller" and "tracker" in model.lower():
            cls = "tracker"  # trackers sometimes report the controller class
        hint = _HAND.get(int(self.vr.getControllerRoleForTrackedDeviceIndex(i)), "") if cls == "controller" else ""
        row = self._by_serial.get(serial)
        if row is None:
            row = len(self.devices)
            self.devices.append(DeviceInfo(serial, cls, hint, model=model, index=i))
            self._by_serial[serial] = row
        else:
            d = self.devices[row]
            d.index, d.connected = i, True
            d.hint = hint or d.hint
        self._by_index[i] = row
        return row

    def _string(self, i: int, prop) -> str:
        try:
            return self.vr.getStringTrackedDeviceProperty(i, prop)
        except self.openvr.error_code.TrackedPropertyError:
            return ""

    def _events(self) -> None:
        ov = self.openvr
        while self.vr.pollNextEvent(self._event):
            kind = self._event.eventType
            i = int(self._event.trackedDeviceIndex)
            if kind in (ov.VREvent_TrackedDeviceActivated, ov.VREvent_TrackedDeviceDeactivated):
                row = self._by_index.pop(i, None)  # look the index up again: it may be another device now
                if row is not None and kind == ov.VREvent_TrackedDeviceDeactivated:
                    self.devices[row].connected = False

    def poll(self) -> Samples | None:
        ov = self.openvr
        try:
            self._events()
            t = self.now()
            if t <= self._last_t:
                t = self._last_t + 1e-6
            self.vr.getDeviceToAbsoluteTrackingPose(ov.TrackingUniverseStanding, 0.0, self._buf)
            raw = self._raw  # the pose array seen through numpy: no per-device ctypes access
            connected = raw["connected"] != 0
            for i in [i for i in self._by_index if not connected[i]]:
                self.devices[self._by_index.pop(i)].connected = False
            idx, rows = [], []
            for i in np.flatnonzero(connected).tolist():
                row = self._device_at(i)
                if row is not None:
                    self.devices[row].connected = True
                    idx.append(i)
                    rows.append(row)
            M = raw["m"][idx].astype(np.float64)
            V = (raw["valid"][idx] != 0) & (raw["result"][idx] == _RUNNING_OK)
            TR, GR = [], []
            for i, row in zip(idx, rows):
                trig = grip = np.nan
                if self.devices[row].cls == "controller":
                    ok, state = self.vr.getControllerState(i)
                    if ok:
                        trig = float(min(max(state.rAxis[1].x, 0.0), 1.0))
                        grip = 1.0 if (int(state.ulButtonPressed) >> _BUTTON_GRIP) & 1 else 0.0
                TR.append(trig)
                GR.append(grip)
        except (self.openvr.error_code.OpenVRError, OSError) as exc:  # SteamVR went away: hold the poses, say so
            self.status = f"SteamVR stopped answering ({type(exc).__name__}); the last poses are held"
            return None
        self.status = ""
        self._last_t = t
        if not rows:
            return None
        q = rq.qfrommat(M[:, :, :3], orthonormal=True)  # an all-zero matrix (no pose yet) gives the identity
        return Samples(np.full(len(rows), t), np.array(rows), M[:, :, 3], q, V, np.array(TR), np.array(GR))

    def close(self) -> None:
        if self._owns and self.vr is not None:
            with contextlib.suppress(self.openvr.error_code.OpenVRError, OSError):
                self.openvr.shutdown()
        self.vr = None
