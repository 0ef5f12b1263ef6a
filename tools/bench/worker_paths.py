"""A 250-vehicle worker's receive path, log writing and status transport, each alone (issue 24).

One group node over N vehicles (the default layout: groups and radio modules of 5), its links
as a worker builds them (one UdpLink shared by every module's view, real sockets, a socket per
vehicle on the other side), hovering; each path measured on its own:

- receive: the vehicles send what they send in flight (ATTITUDE_QUATERNION at 50 Hz, SYS_STATUS
  at 2 Hz, HEARTBEAT at 1 Hz, one datagram a frame), then ``GroupNode._receive`` reads, parses
  and logs a tick's worth [us per tick, wall], and of it the bookkeeping of the parsed frames
  (``GroupTelemetry._feed_c``: sequence, loss, states);
- log: a flush's records of every vehicle into the tlog buffers, 14 batches of one record each as
  the node appends a tick's batch [us of CPU per flush], then one flush of the worker's
  FlightLog written in the caller [us of CPU per flush, process time], and of it the part that
  stays in the tick with a writer thread (``_take``);
- status: the worker's status message built and pickled, sent over a Channel and taken by the
  supervisor's NodeHandle, then its states (each tick) [us each], and the GroupStatus list (the
  dashboard's, a few Hz) where the message carries columns;
- send, at each of ``--send-sizes`` vehicles: every vehicle flying, poses on the bus each tick
  (so mocap frames are queued for some vehicles, as in flight), the position controller's
  output frozen; timed: ``_control`` less what comes before the codec (the controller, the
  reference's sample, the failsafe blend: timed and taken off), so its tail (the codec, the
  setpoints handed to the radio, the log), and the radio part of the tick (the hop
  cycles, the flush to the sockets by sendmmsg, ``_sent``: logging and counting) [us per tick,
  wall and CPU], and of it the C call that sends (sendmmsg calls of 32 through the link's one
  socket for its vehicles: the kernel's UDP work, about 4 us a datagram here, is a floor no
  batching in Python removes);
  then ``_mocap_frames`` (every vehicle's ATT_POS_MOCAP logged, a few queued) [us, wall].

Each figure is the median over ``--reps`` runs of the median over its ticks.  ``--before REV``
measures git revision REV's code too (its microswarm/, bridge/, mocap/ and planner/ extracted
under /tmp with its C libraries built, put first on the path of a child interpreter), the two
alternating in one run.  Wall and CPU times on a shared machine vary by tens of percent from
run to run: compare the figures of one run.

    .venv/bin/python tools/bench/worker_paths.py [--vehicles 250] [--reps 5] [--before REV]
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import types

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import revision  # noqa: E402 - tools/bench/revision.py: an older revision's tree, built once


def _udp_worker(n: int):
    """A worker's side of n loopback vehicles over real UDP: (cfg, specs, clock, the vehicles'
    sockets by channel, the endpoints by module, the links, the radio modules)."""
    from microswarm.bridge.daemon import workers
    from microswarm.bridge.daemon.radio import RadioModule
    from microswarm.bridge.daemon.supervisor import radio_timing
    from microswarm.clock import RealClock
    from microswarm.config import load_config

    cfg = load_config(None, n_sim=n)
    specs = list(cfg.vehicles)
    clock = RealClock()
    clock.wall_epoch = time.time()
    veh = {}
    for s in specs:
        sock = veh[s.channel] = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 0))
        sock.setblocking(False)
    udp = {}
    for s in specs:
        udp.setdefault(s.radio_module, {})[s.channel] = veh[s.channel].getsockname()
    links = workers._udp_links(clock, types.SimpleNamespace(udp=udp, name="w1"))
    modules = {m: RadioModule(m, links[m], list(udp[m]), radio_timing(cfg)) for m in udp}
    return cfg, specs, clock, veh, udp, links, modules


def measure(n: int) -> dict:
    import numpy as np
    from pymavlink.dialects.v20 import common as mavlink

    from microswarm.airframe import load_airframe
    from microswarm.bridge.daemon import workers
    from microswarm.bridge.daemon.group_node import GroupNode
    from microswarm.bridge.daemon.supervisor import node_settings
    from microswarm.bridge.logs.writer import FlightLog
    from microswarm.bridge.phases import Phase
    from microswarm.mocap.pose_bus import PoseBus

    cfg, specs, clock, veh, udp, links, modules = _udp_worker(n)
    out = {}
    with tempfile.TemporaryDirectory() as d, PoseBus(n) as bus:
        log = FlightLog(d, None, [s.sysid for s in specs])
        node = GroupNode("w1", specs, node_settings(cfg), load_airframe(), clock, bus, list(range(n)), modules,
                         log=log)
        node.take_over(0.0, {s.sysid: Phase.FLYING for s in specs})
        mavs = {s.channel: mavlink.MAVLink(None, srcSystem=s.sysid, srcComponent=1) for s in specs}
        local = next(iter(links.values())).shared.local_addresses

        def send_tick(k: int) -> None:
            for s in specs:
                mav, c = mavs[s.channel], k + s.channel
                msgs = [mav.attitude_quaternion_encode(10 * k, 1.0, 0, 0, 0, 0.01, 0.02, 0.03)] if c % 2 == 0 else []
                if c % 100 == 0:
                    msgs.append(mav.heartbeat_encode(2, 0, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 2, 4))
                if c % 50 == 25:
                    msgs.append(mav.sys_status_encode(0, 0, 0, 0, 12000, -1, 80, 0, 0, 0, 0, 0, 0))
                for m in msgs:
                    veh[s.channel].sendto(m.pack(mav), local[s.channel])
                    mav.seq = (mav.seq + 1) % 256

        ticks, feeds = [], []
        feed_c, fed = node.telemetry._feed_c, [0.0]

        def timed_feed(*args):                     # the bookkeeping of the parsed frames, alone
            t0 = time.perf_counter()
            r = feed_c(*args)
            fed[0] += time.perf_counter() - t0
            return r
        node.telemetry._feed_c = timed_feed
        for k in range(300):
            send_tick(k)
            time.sleep(0.002)                      # the datagrams are in the sockets
            node.t = t = clock.now()
            node._stamp = log.stamp(clock.unix_time())
            fed[0] = 0.0
            t0 = time.perf_counter()
            node._receive(t)
            ticks.append(time.perf_counter() - t0)
            feeds.append(fed[0])
            node._stamp = None
            _discard(log)
        assert sum(v.tm.frames for v in node.vehicles) > 300 * n // 3, "telemetry did not arrive"
        out["receive_us_per_tick"] = 1e6 * statistics.median(ticks[30:])
        out["feed_us_per_tick"] = 1e6 * statistics.median(feeds[30:])

        record = log.stamp(time.time()) + bytes(50)
        flushes, takes, fills = [], [], []
        bufs = [log.buffer(s.sysid) for s in specs]
        files = log.files([s.sysid for s in specs]) if hasattr(log, "append") else None
        batch_of = record * n                     # one record of every vehicle, as the node builds them
        ends = np.arange(1, n + 1, dtype=np.int64) * len(record)
        view = memoryview(batch_of)
        for k in range(100):
            # a 50 ms flush's records: setpoints, targets, mocap, telemetry; put in as the node puts a
            # tick's batch of records in: one append (FlightLog.append), or one per vehicle (before)
            c0 = time.process_time()
            for _ in range(14):
                if files is not None:
                    log.append(files, batch_of, ends)
                else:
                    for b, e in zip(bufs, ends.tolist()):
                        b += view[e - len(record):e]
            fills.append(time.process_time() - c0)
            c0 = time.process_time()
            batch = log._take()                   # the tick's part (with a writer thread) ...
            c1 = time.process_time()
            log._write_batch(batch)               # ... and the writer thread's
            flushes.append(time.process_time() - c0)
            takes.append(c1 - c0)
        log.close()
        out["log_cpu_us_per_flush"] = 1e6 * statistics.median(flushes[10:])
        out["log_take_us"] = 1e6 * statistics.median(takes[10:])
        out["log_fill_us"] = 1e6 * statistics.median(fills[10:])

        node.t, node.ref_now = 1.0, node.references.sample(1.0)
        node.latency.extend(np.random.default_rng(0).uniform(0.001, 0.003, 20000))
        node._tick_ms.extend([1.0] * 200)
        for m in modules.values():
            if hasattr(m, "table"):                # channel figures as numpy columns (radio.ChannelTable)
                rows = np.array([m.row[c] for c in m.channels])
                for x in np.linspace(0.0, 1.0, 100):
                    m.table.sent_times.push(rows, np.full(len(rows), x))
                for x in np.linspace(0.0, 1.0, 53):
                    counts = np.zeros(m.table.n, np.int32)
                    counts[rows] = 1
                    m.table.rx_times.add(counts, x)
                m.table.last_age[rows] = 0.001
                continue
            for st in m.stats.values():
                st.sent_times.extend(np.linspace(0.0, 1.0, 100).tolist())
                st.rx_times.extend(np.linspace(0.0, 1.0, 53).tolist())
                st.last_age = 0.001
        node.seen[:] = 0.99
        ch = workers.Channel()
        columns = hasattr(workers, "status_message")
        handle = workers.NodeHandle.__new__(workers.NodeHandle)
        handle.status, handle.events, handle.final, handle.scheduling = ch, [], None, None
        if columns:
            handle.columns, handle._references, handle._latest, handle._states, handle.arrivals = None, None, None, None, 0
        else:
            handle.latest = None
        ov, sent = workers.Overruns(0.01), None
        build, transport, states, groups = [], [], [], []
        for k in range(40):
            t0 = time.perf_counter()
            if columns:
                msg, sent = workers.status_message(node, ov, [], sent)
            else:
                msg = ("status", (ov.stamp(node.status()), []))
            size = len(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))
            t1 = time.perf_counter()
            assert ch.put(msg)
            handle.drain_status()
            t2 = time.perf_counter()
            if columns:
                handle.states()
            else:
                {v.sysid: v.state for g in handle.latest for v in g.vehicles}
            t3 = time.perf_counter()
            assert len(handle.latest) == len(node.groups)
            t4 = time.perf_counter()
            build.append(t1 - t0)
            transport.append(t2 - t1)
            states.append(t3 - t2)
            groups.append(t4 - t3)
        ch.close()
        out.update(status_build_us=1e6 * statistics.median(build), status_transport_us=1e6 * statistics.median(transport),
                   states_us=1e6 * statistics.median(states), group_status_us=1e6 * statistics.median(groups),
                   status_bytes=size)
    for s in veh.values():
        s.close()
    for link in {id(v.shared): v.shared for v in links.values()}.values():
        link.close()
    return out


def measure_send(n: int, ticks: int = 300) -> dict:
    import numpy as np

    from microswarm.airframe import load_airframe
    from microswarm.bridge.daemon.group_node import GroupNode
    from microswarm.bridge.daemon.supervisor import node_settings
    from microswarm.bridge.logs.writer import FlightLog
    from microswarm.bridge.mavlink.boundary import time_boot_ms
    from microswarm.bridge.phases import Phase
    from microswarm.mocap.pose_bus import PoseBus

    cfg, specs, clock, veh, udp, links, modules = _udp_worker(n)
    control, radio, cpu, syscalls, mocap = [], [], [], [], []

    class Timed:                        # the C send call (the kernel's sendmmsg work, mostly), timed
        def __init__(self, lib):
            self.lib, self.spent = lib, 0.0

        def __getattr__(self, name):
            return getattr(self.lib, name)

        def msio_send(self, *args):
            t0 = time.perf_counter()
            r = self.lib.msio_send(*args)
            self.spent += time.perf_counter() - t0
            return r

    sends = []
    for link in {id(v.shared): v.shared for v in links.values()}.values():
        link._batch._lib = Timed(link._batch._lib)
        sends.append(link._batch._lib)
    received = 0
    with tempfile.TemporaryDirectory() as d, PoseBus(n) as bus:
        log = FlightLog(d, None, [s.sysid for s in specs])
        node = GroupNode("w1", specs, node_settings(cfg), load_airframe(), clock, bus, list(range(n)), modules,
                         log=log)
        node.take_over(clock.now(), {s.sysid: Phase.FLYING for s in specs})
        start = np.array([s.start for s in specs], float)
        quat = np.tile([1.0, 0, 0, 0], (n, 1))
        # what _control does before the codec is not this path's: the controller (frozen: its first
        # output again), the reference's sample and the failsafe blend (timed and taken off)
        before_codec = [0.0]

        def timed(fn):
            def call(*args, **kw):
                t0 = time.perf_counter()
                r = fn(*args, **kw)
                before_codec[0] += time.perf_counter() - t0
                return r
            return call

        for name in ("update", "control"):               # control: a controller that blends the failsafe in
            if hasattr(node.controller, name):
                frozen = {}

                def once(*args, _fn=getattr(node.controller, name), _out=frozen, **kw):
                    if "out" not in _out:
                        _out["out"] = _fn(*args, **kw)
                    return _out["out"]
                setattr(node.controller, name, timed(once))
        node.references.sample = timed(node.references.sample)
        import microswarm.bridge.daemon.group_node as gn
        if hasattr(gn, "failsafe_attitude"):
            gn.failsafe_attitude = timed(gn.failsafe_attitude)
        act = None
        for k in range(ticks):
            t = clock.now()
            pos = start + [0.0, 0.0, 1.0 + 1e-4 * k]
            bus.publish(np.arange(n), t - 0.002, pos, quat, pos, np.zeros((n, 3)))
            node.t, node._ms_now, node._stamp = t, time_boot_ms(t), log.stamp(clock.unix_time())
            node._poses(t)
            if act is None:
                act = node._supervise(t)
            for lib in sends:
                lib.spent = 0.0
            before_codec[0] = 0.0
            c0, w0 = time.process_time(), time.perf_counter()
            node._control(t, act)
            w1 = time.perf_counter()
            spent = before_codec[0]
            if hasattr(node, "_transmit"):
                node._transmit(t)
            else:                                   # the code before the batched hop cycle
                for m in node.modules.values():
                    m.link.cork()
                sent = []
                try:
                    for m in node.modules.values():
                        sent.append((m.name, m.run_frame(t)))
                finally:
                    for m in node.modules.values():
                        m.link.flush()
                node._sent(sent)
            w2, c2 = time.perf_counter(), time.process_time()
            node._mocap_frames(t)                   # queued for the next tick's slots
            mocap.append(time.perf_counter() - w2)
            node._ms_now = node._stamp = None
            control.append(w1 - w0 - spent)
            radio.append(w2 - w1)
            cpu.append(c2 - c0 - spent)
            syscalls.append(sum(lib.spent for lib in sends))
            for sock in veh.values():
                while True:
                    try:
                        sock.recv(65535)
                        received += 1
                    except BlockingIOError:
                        break
            _discard(log)
            time.sleep(0.002)
        log.close()
    for s in veh.values():
        s.close()
    for link in {id(v.shared): v.shared for v in links.values()}.values():
        link.close()
    skip = ticks // 10
    return {"control_us": 1e6 * statistics.median(control[skip:]), "radio_us": 1e6 * statistics.median(radio[skip:]),
            "send_path_us": 1e6 * statistics.median(np.add(control, radio)[skip:].tolist()),
            "send_path_cpu_us": 1e6 * statistics.median(cpu[skip:]), "sendmmsg_us": 1e6 * statistics.median(syscalls[skip:]),
            "mocap_frames_us": 1e6 * statistics.median(mocap[skip:]),
            "delivered": received / (n * ticks)}


def _discard(log) -> None:
    """Drop the log's buffered records unwritten (per-vehicle bytearrays before issue 24's
    buffering, one buffer of records after)."""
    if hasattr(log, "_buf"):
        for b in log._buf.values():
            b.clear()
    else:
        log._take()


def _run_variant(n: int, tree: str | None, mode: str = "--one") -> dict:
    env = revision.env_of(tree)
    out = subprocess.run([sys.executable, os.path.abspath(__file__), mode, str(n)], capture_output=True,
                         text=True, env=env, timeout=600)
    if out.returncode:
        raise RuntimeError(f"{tree or 'working tree'}: {out.stderr.strip()[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=250)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--before", metavar="REV", help="also measure the code of this git revision")
    ap.add_argument("--send-sizes", default="20,250", help="vehicle counts of the send path (comma-separated)")
    ap.add_argument("--only-send", action="store_true", help="measure the send path only")
    ap.add_argument("--one", type=int, help=argparse.SUPPRESS)   # one measurement, here, printed as JSON
    ap.add_argument("--send", type=int, help=argparse.SUPPRESS)  # one send-path measurement, printed as JSON
    args = ap.parse_args()
    if args.one or args.send:
        r = measure(args.one) if args.one else measure_send(args.send)
        import microswarm.bridge.daemon.group_node as g
        r["code"] = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(g.__file__))))
        print(json.dumps(r))
        return
    variants = ([(f"before ({args.before})", revision.tree_of(args.before))] if args.before else []) + [("now", None)]
    runs: dict[str, list] = {name: [] for name, _ in variants}
    sizes = [int(x) for x in args.send_sizes.split(",") if x]
    send: dict[tuple, list] = {(name, n): [] for name, _ in variants for n in sizes}
    for _ in range(args.reps):                       # alternating, so both see the same machine
        for name, tree in variants:
            if not args.only_send:
                runs[name].append(_run_variant(args.vehicles, tree))
            for n in sizes:
                send[(name, n)].append(_run_variant(n, tree, "--send"))
    send_results = {}
    for (name, n), rs in send.items():
        if min(r["delivered"] for r in rs) < 0.98:
            raise RuntimeError(f"{name}, {n} vehicles: the vehicles' sockets got too few datagrams: {rs}")
        m = send_results.setdefault(name, {})[n] = {k: round(statistics.median(r[k] for r in rs), 1)
                                                    for k in rs[0] if k != "code"}
        print(f"{n:4d} vehicles, {name:>20}: send path {m['send_path_us']:6.0f} us/tick wall "
              f"({m['send_path_cpu_us']:6.0f} us CPU): _control's tail {m['control_us']:6.0f} us, hop cycles + flush + "
              f"_sent {m['radio_us']:6.0f} us (of which the C send call, the kernel's part: {m['sendmmsg_us']:5.0f} us); "
              f"_mocap_frames {m['mocap_frames_us']:5.0f} us",
              flush=True)
    results = {}
    for name, rs in runs.items():
        if not rs:
            continue
        med = {k: statistics.median(r[k] for r in rs) for k in rs[0] if k != "code"}
        results[name] = {k: round(v, 1) for k, v in med.items()}
        m = results[name]
        print(f"{args.vehicles} vehicles, {name:>20}: receive {m['receive_us_per_tick']:6.0f} us/tick (its telemetry "
              f"bookkeeping {m['feed_us_per_tick']:5.0f} us); log "
              f"{m['log_cpu_us_per_flush']:6.0f} us CPU/flush (the tick's part {m['log_take_us']:5.0f} us), its records put in {m['log_fill_us']:5.0f} us; status build+pickle {m['status_build_us']:6.0f} us, "
              f"transport {m['status_transport_us']:6.0f} us, states {m['states_us']:5.0f} us, GroupStatus "
              f"{m['group_status_us']:5.0f} us, {m['status_bytes']:.0f} bytes", flush=True)
    print(json.dumps({"bench": "worker_paths", "vehicles": args.vehicles, "reps": args.reps, "before": args.before,
                      "results": results, "send": send_results}))


if __name__ == "__main__":
    main()
