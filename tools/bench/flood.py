"""Floods on the operator's doors during a real-time hover: the control loop must not notice.

Three flights of 4 loopback vehicles in real time (`microswarm fly --sim 4 --gcs udpin:...
--socket ...`, `[gcs] commands = "any"`: the worst case, where a stranger's valid commands go
as far as the command server), the same seed, so the same room air at the same flight time:

1. quiet: no flood; each vehicle's hover deviation (RMS and max of |mocap - reference|) over
   the window [T0, T0 + --window] of flight time, then `estop` over the command socket;
2. the same window under a flood: SENDERS processes send datagrams to the ground-station
   port as fast as --rate asks (valid COMMAND_LONGs from many source systems,
   PARAM_REQUEST_READs, and garbage of random bytes), and one client floods the command
   socket with request lines; then, still flooding, `estop` over the command socket;
3. the same, then SIGUSR1 to the daemon.
The estop's delay is from sending it to each vehicle's flight-termination COMMAND_LONG in its
tlog (the frame handed to the link).

Judged (issue 23): every vehicle's flood deviation (RMS) within 2x its quiet value over the
same window, no vehicle out of the room, each estop at every vehicle within 100 ms.  Prints
the figures and one JSON line.

    .venv/bin/python tools/bench/flood.py [--rate 40000] [--window 8]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

EXE = str(Path(sys.executable).with_name("microswarm"))
SENDERS = 2
ROOM = 3.0          # [m] half-width of the default room of the 4-vehicle grid


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _datagrams(seed: int) -> list[bytes]:
    """A mix of what a hostile neighbour sends: valid commands (arm, take-off to 50 m) from many
    source systems, parameter reads, and random bytes."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import common as mavlink
    rng = np.random.default_rng(seed)
    out = []
    for k in range(600):
        mav = mavlink.MAVLink(None, srcSystem=int(rng.integers(1, 255)), srcComponent=190)
        kind = k % 3
        if kind == 0:
            msg = mav.command_long_encode(int(rng.integers(0, 5)), 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                          1, 0, 0, 0, 0, 0, 0)
        elif kind == 1:
            msg = mav.command_long_encode(int(rng.integers(0, 5)), 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0,
                                          0, 0, 0, 0, 0, 0, 50.0)
        else:
            msg = mav.param_request_read_encode(int(rng.integers(1, 5)), 1, b"EST_KP", -1)
        out.append(msg.pack(mav))
        out.append(bytes(rng.integers(0, 256, int(rng.integers(8, 300)), dtype=np.uint8)))
    return out


def _sender(port: int, rate: float, seed: int, stop, counter, nice: int) -> None:
    os.nice(nice)
    data = _datagrams(seed)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setblocking(False)
    sent, t0, k = 0, time.monotonic(), 0
    while not stop.is_set():
        for _ in range(200):
            try:
                s.sendto(data[k % len(data)], ("127.0.0.1", port))
                sent += 1
            except (BlockingIOError, OSError):
                pass
            k += 1
        ahead = sent / rate - (time.monotonic() - t0)
        if ahead > 0:
            time.sleep(ahead)
    with counter.get_lock():
        counter.value += sent


def _line_flood(path: str, stop, counter, nice: int) -> None:
    """One client writing request lines as fast as the daemon takes them, reading what comes back."""
    os.nice(nice)
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(path)
    s.setblocking(False)
    chunk = (b'{"cmd": "ping"}\n' * 200) + (b'{"cmd": "status"}\n' * 20)
    lines = 0
    while not stop.is_set():
        try:
            s.send(chunk)
            lines += 220
        except (BlockingIOError, InterruptedError):
            time.sleep(0.001)
        except OSError:
            break
        try:
            while s.recv(1 << 16):
                pass
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            break
    with counter.get_lock():
        counter.value += lines


def _status(path: str) -> dict | None:
    from microswarm.bridge.operator.client import send_command
    try:
        reply = send_command(path, {"cmd": "status"}, timeout=1.0)
    except Exception:                       # noqa: BLE001 - not up yet
        return None
    return reply.get("status") if reply.get("ok") else None


def _deviation(v, t0: float, t1: float) -> tuple[float, float]:
    """(RMS, max) of |mocap - reference| [m] over mocap samples recorded in [t0, t1] (Unix s)."""
    sel = (v.mocap_rec_t >= t0) & (v.mocap_rec_t <= t1)
    if not sel.any() or len(v.ref_t) < 2:
        return float("nan"), float("nan")
    t = v.mocap_rec_t[sel]
    ref = np.stack([np.interp(t, v.ref_t, v.ref_pos[:, k]) for k in range(3)], axis=1)
    err = np.linalg.norm(v.mocap_pos[sel] - ref, axis=1)
    return float(np.sqrt(np.mean(err ** 2))), float(err.max())


def _termination_times(path: Path) -> float | None:
    """Unix time of the first flight-termination COMMAND_LONG the daemon sent in a tlog."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(str(path), dialect="common")
    while True:
        msg = m.recv_match(type="COMMAND_LONG")
        if msg is None:
            return None
        if msg.command == 185 and msg.get_srcSystem() == 255 and msg.param1 > 0.5:
            return msg._timestamp


T0 = 8.0            # [s] flight time the window starts at: armed, taken off (2.5 s) and settled (2 s) by then


def fly_once(work: Path, how: str, rate: float, window: float, flood: bool, nice: int = 10) -> dict:
    from microswarm.bridge.logs.reader import read_log
    from microswarm.bridge.operator.client import send_command
    port, sock, log = _free_port(), str(work / f"{how}.sock"), work / f"log-{how}"
    cfg = work / "flood.toml"
    cfg.write_text('[gcs]\ncommands = "any"\n')
    fly = subprocess.Popen([EXE, "fly", str(cfg), "--sim", "4", "--scenario", "hover", "--duration", str(4 * window + 20),
                            "--headless", "--log", str(log), "--socket", sock, "--gcs", f"udpin:127.0.0.1:{port}"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = {"how": how}
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            st = _status(sock)
            if st and st["t"] >= T0 - 0.02:
                break
            time.sleep(0.01)
        else:
            raise RuntimeError("the flight never reached its window")
        vehicles = [v for g in st.get("groups", []) for v in g["vehicles"]]
        if not all(v["state"] == "flying" for v in vehicles):
            raise RuntimeError(f"not every vehicle hovers at t = {st['t']:.1f} s: {[v['state'] for v in vehicles]}")
        stop = mp.Event()
        sent, lines = mp.Value("q", 0), mp.Value("q", 0)
        procs = [mp.Process(target=_sender, args=(port, rate / SENDERS, k, stop, sent, nice)) for k in range(SENDERS)]
        procs.append(mp.Process(target=_line_flood, args=(sock, stop, lines, nice)))
        if flood:
            for p in procs:
                p.start()
        f0 = time.time()
        while (_status(sock) or {"t": 0})["t"] < T0 + window:
            time.sleep(0.1)
        t_stop = time.time()
        if how == "socket":
            t_stop = time.time()
            reply = send_command(sock, {"cmd": "estop"}, timeout=5.0)
            out["estop_reply_s"] = round(time.time() - t_stop, 4)
            out["estop_ok"] = bool(reply.get("ok"))
        else:
            t_stop = time.time()
            fly.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        stop.set()
        for p in procs if flood else ():
            p.join(timeout=5)
        out["flood_s"] = round(time.time() - f0, 2)
        out["datagrams_per_s"] = round(sent.value / out["flood_s"])
        out["socket_lines_per_s"] = round(lines.value / out["flood_s"])
        fly.communicate(timeout=60)
    finally:
        if fly.poll() is None:
            fly.kill()
            fly.communicate()
    data = read_log(log)
    summary = json.loads((log / "manifest.json").read_text()).get("summary", {})
    out["gcs"] = {k: summary.get("gcs", {}).get(k) for k in ("datagrams", "dropped_rate", "dropped_total_rate",
                                                             "dropped_command_rate", "commands", "garbage_bytes")}
    epoch = summary["clock_epoch_unix"]
    out["vehicles"] = {}
    for sysid, v in sorted(data.vehicles.items()):
        rms, peak = _deviation(v, epoch + T0, epoch + T0 + window)
        t_term = _termination_times(v.path)
        inside = bool(np.all(np.abs(v.mocap_pos[:, :2]) <= ROOM)) if len(v.mocap_pos) else False
        out["vehicles"][str(sysid)] = {"rms_m": round(rms, 4), "max_m": round(peak, 4), "in_room": inside,
                                       "estop_ms": round(1e3 * (t_term - t_stop), 1) if t_term is not None else None}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=40000.0, help="datagrams/s to the ground-station port, all senders")
    ap.add_argument("--window", type=float, default=8.0, help="quiet and flood windows [s]")
    ap.add_argument("--sender-nice", type=int, default=10,
                    help="nice value of the flooding processes: they stand for machines on the network, whose "
                         "own CPU is not the daemon's to defend (on a 2-core host it would be taken from it)")
    args = ap.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory(prefix="microswarm-flood-") as d:
        for how, flood in (("socket", False), ("socket", True), ("sigusr1", True)):
            print(f"flight {'with a flood' if flood else 'without a flood'}, then an estop by {how} ...", flush=True)
            r = fly_once(Path(d), f"{how}-{'flood' if flood else 'quiet'}", args.rate, args.window, flood,
                         args.sender_nice)
            r["flood"] = flood
            results.append(r)
            if flood:
                print(f"  {r['datagrams_per_s']} datagrams/s to the GCS port, {r['socket_lines_per_s']} lines/s "
                      f"on the socket; router: {r['gcs']}")
            for s, v in r["vehicles"].items():
                q = results[0]["vehicles"][s]
                v["ratio"] = round(v["rms_m"] / q["rms_m"], 2) if q["rms_m"] > 0 else None
                print(f"  vehicle {s}: hover deviation RMS {1e3 * v['rms_m']:.1f} mm (x{v['ratio']} of the quiet "
                      f"flight's), max {1e3 * v['max_m']:.1f} mm; in the room: {v['in_room']}; estop at the link "
                      f"{v['estop_ms']} ms after it was sent")
    flooded = [v for r in results if r["flood"] for v in r["vehicles"].values()]
    worst_ratio = max(v["ratio"] or 0 for v in flooded)
    worst_estop = max((v["estop_ms"] if v["estop_ms"] is not None else float("inf"))
                      for r in results for v in r["vehicles"].values())
    ok = (worst_ratio <= 2.0 and worst_estop <= 100.0 and all(v["in_room"] for r in results for v in r["vehicles"].values())
          and all(r["datagrams_per_s"] >= 0.9 * args.rate for r in results if r["flood"]))
    print(f"worst deviation ratio x{worst_ratio}, worst estop {worst_estop} ms: {'PASS' if ok else 'FAIL'}")
    print(json.dumps({"bench": "flood", "rate": args.rate, "sender_nice": args.sender_nice, "window_s": args.window, "worst_ratio": worst_ratio,
                      "worst_estop_ms": worst_estop, "pass": ok, "flights": results}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
