"""The VMC protocol (OSC over UDP, protocol.vmc.info) in and out (no bpy).

**In** (:class:`VMCSource`): a live device source beside SteamVR and Replay. It listens on a UDP port
(:data:`VMC_PORT`, on 127.0.0.1 unless another address is asked for) and reads what a VMC
performer (VirtualMotionCapture, SlimeVR...) sends:

- device poses ``/VMC/Ext/Hmd/Pos``, ``/VMC/Ext/Con/Pos``, ``/VMC/Ext/Tra/Pos`` ``(serial, px, py,
  pz, qx, qy, qz, qw)``: the class comes from the address, the device is keyed by its serial, and
  roles still come from the T-pose geometry. When a device also comes as ``.../Pos/Local`` (the raw
  device pose, VMC 2.3+), the raw one is used and the other ignored (``raw`` says which);
- ``/VMC/Ext/T (time)``: the sender's clock. Samples are timed by it (shifted onto this source's
  clock at the first message, and again when the sender restarts), so a packet that arrives late
  or out of order is dropped instead of moving a device back in time;
- ``/VMC/Ext/OK (loaded, ...)`` and ``/VMC/Ext/Con (active, name, is_left, is_touch, is_axis, x,
  y, z)``: a button or axis whose name holds "trigger" is the controller's trigger (the axis value,
  or 1/0 for a click). Unknown addresses and extra arguments are ignored, as the protocol requires;
  datagrams that do not parse, and messages with the wrong arguments, are counted, never raised.

The protocol's coordinates are Unity's: left-handed, Y up, Z forward. The log's (SteamVR's) are
right-handed, Y up, -Z forward: the mirror through the XY plane, ``p = (x, y, -z)`` and
``q = (w, -x, -y, z)`` (:func:`unity_to_vr`; its own inverse).

A background thread only receives datagrams and stamps their arrival (``time.perf_counter``); the
tick parses them. **Out** (:class:`VMCSender`): the driven avatar as a VMC performer.
"""
from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections import deque

import numpy as np

from . import rotations as rq
from .conventions import blender_to_vr_pos, blender_to_vr_quat
from .errors import SourceError
from .logio import MAX_POSITION_M
from .sources import DeviceInfo, Samples, Source

VMC_PORT = 39539  # the Marionette's (receiver's) conventional port
DEVICE_CLASSES = {"Hmd": "hmd", "Con": "controller", "Tra": "tracker"}
#: the sender's clock jumping back by more than this (seconds) is a restart: samples are re-timed
RESTART_S = 0.5
#: no datagram for this long (seconds) and the panel says so (the poses are held meanwhile)
SILENT_S = 1.0
MAX_QUEUE = 200_000  # datagrams kept between two ticks at most (a stalled Blender drops the oldest)


def unity_to_vr(p: np.ndarray, q_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unity (left-handed, Y up, Z forward) position and ``(x, y, z, w)`` quaternion -> SteamVR's
    right-handed space: position and ``(w, x, y, z)`` quaternion. The mirror z -> -z."""
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q_xyzw, dtype=np.float64)
    return p * np.array([1.0, 1.0, -1.0]), np.stack((q[..., 3], -q[..., 0], -q[..., 1], q[..., 2]), axis=-1)


def vr_to_unity(p: np.ndarray, q_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`unity_to_vr`: SteamVR position and ``(w, x, y, z)`` -> Unity position
    and ``(x, y, z, w)``."""
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q_wxyz, dtype=np.float64)
    return p * np.array([1.0, 1.0, -1.0]), np.stack((-q[..., 1], -q[..., 2], q[..., 3], q[..., 0]), axis=-1)


class _QuietOsc(logging.Filter):
    """python-osc logs what it cannot parse on the root logger; the source counts it instead."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "pythonosc" not in record.pathname


logging.getLogger().addFilter(_QuietOsc())


def _parse(dgram: bytes):
    """The messages of one datagram, as (address, params) pairs; raises ValueError when it does not parse."""
    from pythonosc.osc_packet import OscPacket, ParseError  # noqa: PLC0415 - only VMC sessions need it

    try:
        return [(m.message.address, m.message.params) for m in OscPacket(dgram).messages]
    except (ParseError, IndexError, TypeError, struct.error, UnicodeDecodeError, OverflowError) as exc:
        raise ValueError(str(exc)) from None


def _finite(*v) -> bool:
    return all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)


class VMCSource(Source):
    """Device poses from a VMC performer over UDP (see the module docstring). ``first`` is the source
    time of the first datagram (None before it); ``malformed`` counts what was ignored as broken."""

    kind = "vmc"

    def __init__(self, port: int = VMC_PORT, host: str = "127.0.0.1", clock=None) -> None:
        super().__init__()
        if not (1 <= int(port) <= 65535):
            raise SourceError(f"VMC port {port}: must be between 1 and 65535")
        self.port, self.host = int(port), host
        self.clock = clock or time.perf_counter
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((host, self.port))
        except OSError as exc:
            self._sock.close()
            if exc.errno in (98, 48, 10048):  # EADDRINUSE on Linux, macOS, Windows
                raise SourceError(f"UDP port {self.port} on {host} is already in use (another VMC receiver, such as "
                                  "VSeeFace or VirtualMotionCapture, is listening there): close it or pick another "
                                  "port") from None
            raise SourceError(f"cannot listen for VMC on {host}:{self.port}: {exc.strerror or exc}") from None
        self._sock.settimeout(0.1)
        self._queue: deque[tuple[float, bytes]] = deque(maxlen=MAX_QUEUE)
        self._stop = threading.Event()
        self._arrived = threading.Event()  # set by the receiving thread: a tick may run at once
        self._start = self.clock()
        self._thread = threading.Thread(target=self._receive, name="avatargo-vmc", daemon=True)
        self._thread.start()
        self._rows: dict[str, int] = {}
        self.raw: dict[str, bool] = {}  # serial -> its poses are the raw /Local ones
        self.trigger = {"left": math.nan, "right": math.nan}  # the latest trigger value per hand
        self._side: dict[int, str] = {}  # controller row -> hand, once the roles are known
        self._offset: float | None = None  # source time = sender time + offset
        self._last_sender_t = -math.inf
        self.first: float | None = None
        self.last_arrival: float | None = None
        self.malformed = 0
        self.unknown = 0
        self.datagrams = 0
        self.sender_ok: int | None = None
        self.meta = {"vmc": f"{host}:{self.port}"}
        self._status()

    # --- the receiving thread (nothing else) --------------------------------------------------------
    def _receive(self) -> None:
        sock = self._sock
        while not self._stop.is_set():
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return  # closed
            self._queue.append((time.perf_counter(), data))
            self._arrived.set()

    # --- Source ---------------------------------------------------------------------------------------
    def now(self) -> float:
        return self.clock() - self._start

    def wait(self, timeout: float) -> None:
        """Until a datagram arrives or ``timeout`` seconds pass (headless ticks wake on data)."""
        if timeout > 0 and not self._queue:
            self._arrived.wait(timeout)
        self._arrived.clear()

    def roles_known(self, roles: dict[str, str]) -> None:
        """The T-pose named the hands: their controllers carry their own hand's trigger from now on."""
        self._side = {self._rows[s]: r.split("_")[0] for r, s in roles.items()
                      if r.endswith("_hand") and s in self._rows}

    def _row(self, serial: str, cls: str) -> int:
        row = self._rows.get(serial)
        if row is None:
            row = len(self.devices)
            self.devices.append(DeviceInfo(serial, cls, model="vmc"))
            self._rows[serial] = row
        return row

    def poll(self) -> Samples | None:
        q = self._queue
        n = len(q)
        T, DEV, P, Q, TR, AR = [], [], [], [], [], []
        for _ in range(n):
            arrived, data = q.popleft()
            self.datagrams += 1
            t_arr = arrived - self._start if self.clock is time.perf_counter else self.now()
            if self.first is None:
                self.first = t_arr
            self.last_arrival = t_arr
            try:
                msgs = _parse(data)
            except ValueError:
                self.malformed += 1
                continue
            t_sample = None
            for addr, params in msgs:  # the datagram's time and trigger first: its poses are at that moment
                if addr == "/VMC/Ext/T":
                    if params and _finite(params[0]):
                        t_sample = self._sender_time(float(params[0]), t_arr)
                    else:
                        self.malformed += 1
                elif addr == "/VMC/Ext/Con":
                    self._controller_input(params)
                elif addr == "/VMC/Ext/OK" and params and isinstance(params[0], int):
                    self.sender_ok = int(params[0])
                elif addr.endswith("/Pos/Local") and params and isinstance(params[0], str):
                    self.raw[params[0]] = True  # before its scaled twin in the same datagram is read
            for addr, params in msgs:
                parts = addr.split("/")
                # /VMC/Ext/<Hmd|Con|Tra>/Pos[/Local]
                if not (len(parts) in (5, 6) and parts[1:3] == ["VMC", "Ext"] and parts[3] in DEVICE_CLASSES
                        and parts[4] == "Pos" and (len(parts) == 5 or parts[5] == "Local")):
                    if addr not in ("/VMC/Ext/T", "/VMC/Ext/Con", "/VMC/Ext/OK"):
                        self.unknown += 1
                    continue
                if len(params) < 8 or not isinstance(params[0], str) or not params[0] or not _finite(*params[1:8]) \
                        or max(abs(v) for v in params[1:4]) > MAX_POSITION_M or max(abs(v) for v in params[4:8]) > 1e3:
                    self.malformed += 1  # (positions no room holds are refused, as in a log)
                    continue
                serial, local = params[0], len(parts) == 6
                if self.raw.get(serial) and not local:
                    continue  # the raw pose of this device is what counts
                p, qv = unity_to_vr(np.array(params[1:4]), np.array(params[4:8]))
                nq = float(np.linalg.norm(qv))
                if nq < 1e-6:
                    self.malformed += 1
                    continue
                cls = DEVICE_CLASSES[parts[3]]
                row = self._row(serial, cls)
                T.append(t_sample if t_sample is not None else t_arr)
                DEV.append(row)
                P.append(p)
                Q.append(qv / nq)
                AR.append(arrived)
                TR.append(self._trigger_of(row) if cls == "controller" else math.nan)
        self._status()
        if not T:
            return None
        dev = np.array(DEV, dtype=np.int64)
        trig = np.array(TR)
        t = np.array(T)
        order = np.argsort(t, kind="stable")
        return Samples(t[order], dev[order], np.array(P)[order], np.array(Q)[order], np.ones(dev.size, dtype=bool),
                       trig[order], np.full(dev.size, np.nan), np.array(AR)[order])

    def _trigger_of(self, row: int) -> float:
        """The trigger of the controller at ``row``: its hand's once the roles are known, before
        that either hand's (a press on any controller is the T-pose)."""
        side = self._side.get(row)
        if side is not None:
            return self.trigger[side]
        v = [x for x in self.trigger.values() if not math.isnan(x)]
        return max(v) if v else math.nan

    @property
    def clock_offset(self) -> float | None:
        """Source time less the sender's time (seconds): None before the first timed message."""
        return self._offset

    def _sender_time(self, ts: float, t_arr: float) -> float:
        """A sender time on this source's clock (shifted at the first one and at a restart)."""
        if self._offset is None or ts < self._last_sender_t - RESTART_S or abs(ts + self._offset - t_arr) > 5.0:
            self._offset = t_arr - ts
        self._last_sender_t = ts
        return ts + self._offset

    def _controller_input(self, params) -> None:
        if len(params) < 8 or not isinstance(params[1], str):
            self.malformed += 1
            return
        active, name, is_left, _touch, is_axis, x = params[:6]
        if "trigger" not in name.lower() or not _finite(active, is_left, is_axis, x):
            return
        side = "left" if is_left else "right"
        if is_axis:
            self.trigger[side] = float(min(max(x, 0.0), 1.0))
        elif active in (0, 1):
            self.trigger[side] = float(active)

    def _status(self) -> None:
        if self.first is None:
            self.status = f"waiting for VMC data on {self.host}:{self.port}"
        elif self.last_arrival is not None and self.now() - self.last_arrival > SILENT_S:
            self.status = (f"no VMC data for {self.now() - self.last_arrival:.0f} s (is the sender running and "
                           f"sending to port {self.port}?); the last poses are held")
        else:
            self.status = ""

    def close(self) -> None:
        self._stop.set()
        self._sock.close()
        self._thread.join(timeout=1.0)


# --- out: the avatar as a VMC performer -----------------------------------------------------------

#: Unity's HumanBodyBones names for this tool's roles (the spine chain fills Spine, Chest, UpperChest)
UNITY_LIMBS = {
    "upper_leg": "UpperLeg", "lower_leg": "LowerLeg", "foot": "Foot", "toes": "Toes", "shoulder": "Shoulder",
    "upper_arm": "UpperArm", "lower_arm": "LowerArm", "hand": "Hand",
}
UNITY_SPINE = ("Spine", "Chest", "UpperChest")


def blender_to_unity(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blender world position and ``(w, x, y, z)`` rotation -> Unity position and ``(x, y, z, w)``."""
    return vr_to_unity(blender_to_vr_pos(p), blender_to_vr_quat(q))


class VMCSender:
    """Sends each pose of a solved avatar to a VMC receiver (VSeeFace, VRM4U, Unity, another
    Blender) as a performer: ``/VMC/Ext/Root/Pos`` (the room's origin), ``/VMC/Ext/Bone/Pos`` for
    every humanoid bone the rig maps (Unity names; the hips in room coordinates, every other bone
    relative to its humanoid parent), ``/VMC/Ext/OK 1`` and ``/VMC/Ext/T``, in one bundle.

    The rotations are a humanoid's *normalised* ones, as the protocol's receivers apply them to their
    own model: each bone's turn from the avatar's T-pose facing Unity's +Z, relative to its parent's;
    the positions are the T-pose's bone offsets (metres, the avatar's scale). So a receiver that runs
    forward kinematics on the same T-pose puts every joint where this avatar's are."""

    def __init__(self, host: str, port: int, setup) -> None:
        if not (1 <= int(port) <= 65535):
            raise SourceError(f"VMC output port {port}: must be between 1 and 65535")
        try:
            self.addr = (socket.gethostbyname(host), int(port))
        except OSError:
            raise SourceError(f"VMC output: cannot resolve the host '{host}'") from None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0
        self.errors = 0
        if setup is not None:
            self.prepare(setup)

    def prepare(self, setup) -> None:
        """The bone table of a solve setup (again after each calibration)."""
        rig = setup.rig
        hm = rig.hmap
        roles = hm.roles
        names: list[tuple[str, int]] = [("Hips", roles["hips"])]
        spine = [b for b in hm.spine_chain if b != roles.get("neck")]
        names += [(UNITY_SPINE[k], b) for k, b in enumerate(spine[: len(UNITY_SPINE)])]
        if "neck" in roles:
            names.append(("Neck", roles["neck"]))
        names.append(("Head", roles["head"]))
        for side in ("left", "right"):
            for role, unity in UNITY_LIMBS.items():
                b = roles.get(f"{side}_{role}")
                if b is not None and b < rig.n_real:
                    names.append((f"{side.capitalize()}{unity}", b))
        # each bone's humanoid parent: its nearest ancestor in the table
        sent = {b for _, b in names}
        parents = []
        for _, b in names:
            p = int(rig.parents[b])
            while p >= 0 and p not in sent:
                p = int(rig.parents[p])
            parents.append(p)
        self.names = [n for n, _ in names]
        self.bones = np.array([b for _, b in names])
        self.parent_rows = np.array([-1 if p < 0 else int(np.flatnonzero(self.bones == p)[0]) for p in parents])
        fwd = setup.calib.forward
        # the placed T-pose faces the calibrated forward; the normalised one faces Unity's +Z, which is
        # SteamVR's -Z and Blender's +Y (conventions: Blender = (x, -z, y) of SteamVR)
        yaw = math.atan2(float(fwd[1]), float(fwd[0])) - 0.5 * math.pi  # about the vertical, from +Y
        self.face = rq.qfrom_axis_angle(np.array([0.0, 0.0, 1.0]), np.array(yaw))
        ref = setup.ref_pos[self.bones]
        off = np.where((self.parent_rows >= 0)[:, None], ref - ref[np.maximum(self.parent_rows, 0)], ref)
        self.offsets = rq.qrot(rq.qconj(self.face), off)  # in the normalised (Unity-facing) T-pose, Blender axes

    def message_args(self, pose) -> list[tuple[str, list]]:
        """The bundle's messages for the first frame of ``pose``: (address, arguments)."""
        D = pose.deltas[0, self.bones]  # world deltas from the placed T-pose
        W = rq.qmul(D, self.face)  # from the normalised T-pose (facing +Z in Unity)
        par = self.parent_rows
        L = np.where((par >= 0)[:, None], rq.qmul(rq.qconj(W[np.maximum(par, 0)]), W), W)
        pos = self.offsets.copy()
        pos[0] = pose.pos[0, self.bones[0]]  # the hips in the room
        up, uq = blender_to_unity(pos, L)
        out: list[tuple[str, list]] = [("/VMC/Ext/Root/Pos", ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])]
        for k, name in enumerate(self.names):
            out.append(("/VMC/Ext/Bone/Pos", [name, *(float(v) for v in up[k]), *(float(v) for v in uq[k])]))
        out.append(("/VMC/Ext/OK", [1]))
        out.append(("/VMC/Ext/T", [float(time.perf_counter())]))
        return out

    def send(self, pose) -> None:
        from pythonosc import osc_bundle_builder, osc_message_builder  # noqa: PLC0415

        b = osc_bundle_builder.OscBundleBuilder(osc_bundle_builder.IMMEDIATELY)
        for address, args in self.message_args(pose):
            m = osc_message_builder.OscMessageBuilder(address=address)
            for a in args:
                m.add_arg(a)
            b.add_content(m.build())
        try:
            self._sock.sendto(b.build().dgram, self.addr)
            self.sent += 1
        except OSError:
            self.errors += 1  # nobody listening is no error for UDP; a full buffer drops a pose

    def close(self) -> None:
        self._sock.close()
