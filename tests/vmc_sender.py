"""A VMC performer for the tests: replays a tracker log as VMC bundles over UDP with python-osc's
own client, at the log's rate (one bundle per sample, its /VMC/Ext/T the sample's time).

    python tests/vmc_sender.py LOG PORT [--delay S] [--drop P] [--reorder P] [--malformed N]
                                        [--pause AT DURATION] [--restart] [--no-triggers] [--seed N]

Each device goes out as its raw pose (``/VMC/Ext/<Hmd|Con|Tra>/Pos/Local``) and as a scaled copy
(``.../Pos``, 0.9 times the position, as VirtualMotionCapture scales to its avatar): the receiver
must use the raw one. Trigger changes go out as ``/VMC/Ext/Con`` axis messages. Faults on request:
dropped and swapped bundles, garbage datagrams, a pause, a restart of the sender's clock.
"""
import argparse
import random
import socket
import sys
import time

from pythonosc import osc_bundle_builder, osc_message_builder, udp_client

sys.path.insert(0, __file__.rsplit("/tests/", 1)[0])
from avatargo_addon.core.logio import read_log
from avatargo_addon.core.vmc import vr_to_unity

ADDR = {"hmd": "Hmd", "controller": "Con", "tracker": "Tra"}


def message(address, *args):
    m = osc_message_builder.OscMessageBuilder(address=address)
    for a in args:
        m.add_arg(a)
    return m.build()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("log")
    ap.add_argument("port", type=int)
    ap.add_argument("--delay", type=float, default=1.0)
    ap.add_argument("--drop", type=float, default=0.0)
    ap.add_argument("--reorder", type=float, default=0.0)
    ap.add_argument("--malformed", type=int, default=0)
    ap.add_argument("--pause", type=float, nargs=2, metavar=("AT", "DURATION"))
    ap.add_argument("--restart", action="store_true", help="after the pause, the sender's clock starts again at 0")
    ap.add_argument("--no-triggers", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    rng = random.Random(a.seed)
    log = read_log(a.log)
    rows = []
    for d in log.devices.values():
        for k in range(d.n):
            trig = None if d.trigger is None else float(d.trigger[k])
            rows.append((float(d.t[k]), d, k, trig))
    rows.sort(key=lambda r: r[0])
    client = udp_client.SimpleUDPClient("127.0.0.1", a.port)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    time.sleep(a.delay)
    t0 = rows[0][0]
    start = time.perf_counter()
    last_trig = {}
    held = None
    clock_shift = 0.0
    paused = False
    garbage_every = max(1, len(rows) // a.malformed) if a.malformed else 0
    for i, (t, d, k, trig) in enumerate(rows):
        wait = start + (t - t0) - time.perf_counter()
        if a.pause and not paused and t - t0 >= a.pause[0]:
            paused = True
            time.sleep(a.pause[1])
            start += a.pause[1]
            if a.restart:
                clock_shift = -(t - t0)  # the sender's clock restarts at 0
            continue
        if wait > 0:
            time.sleep(wait)
        b = osc_bundle_builder.OscBundleBuilder(osc_bundle_builder.IMMEDIATELY)
        b.add_content(message("/VMC/Ext/OK", 1, 3, 0, 1))
        b.add_content(message("/VMC/Ext/T", float(t - t0 + clock_shift)))
        p, q = vr_to_unity(d.p[k], d.q[k])
        name = ADDR[d.cls]
        args = [float(v) for v in (*p, *q)]
        b.add_content(message(f"/VMC/Ext/{name}/Pos", d.id, *[v * 0.9 for v in args[:3]], *args[3:]))
        b.add_content(message(f"/VMC/Ext/{name}/Pos/Local", d.id, *args, 1.5, "extra"))  # extra arguments
        b.add_content(message("/VMC/Ext/Blend/Val", "A", 0.5))  # an address this receiver does not read
        if trig is not None and not a.no_triggers and last_trig.get(d.id) != trig:
            last_trig[d.id] = trig
            b.add_content(message("/VMC/Ext/Con", 2, "Trigger", 1 if d.role == "left_hand" else 0, 0, 1, trig, 0.0,
                                  0.0))
        dgram = b.build().dgram
        if rng.random() < a.drop:
            continue
        if held is None and rng.random() < a.reorder:
            held = dgram  # sent after the next one
            continue
        raw.sendto(dgram, ("127.0.0.1", a.port))
        if held is not None:
            raw.sendto(held, ("127.0.0.1", a.port))
            held = None
        if garbage_every and i % garbage_every == 0:
            raw.sendto(b"#bundle\0garbage" + bytes(rng.randrange(256) for _ in range(20)), ("127.0.0.1", a.port))
            raw.sendto(b"/VMC/Ext/Hmd/Pos\0\0\0\0,sfff\0\0\0", ("127.0.0.1", a.port))
    del client


if __name__ == "__main__":
    main()
