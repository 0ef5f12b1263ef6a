"""``fly --foxglove PORT``: a WebSocket client (the `websockets` package, speaking Foxglove's
protocol as its docs define it) against the live server of a loopback flight."""
import asyncio
import base64
import json
import os
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
import websockets
from mcap.records import Schema
from mcap_protobuf.decoder import DecoderFactory

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01          # binary opcode: subscription id u32, log time u64 [ns], payload (little endian)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _listen(port: int, topics: list[str], until: float) -> tuple[dict, dict]:
    """Connect (retrying while the daemon starts), subscribe to ``topics``, collect messages until
    every topic has some and /vehicle1/pose reached the hover height, or ``until`` (monotonic)."""
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None)
            break
        except OSError:
            if time.monotonic() > until:
                raise
            await asyncio.sleep(0.1)
    channels, got, subscribed = {}, {t: [] for t in topics}, {}
    async with ws:
        while time.monotonic() < until:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.01, until - time.monotonic()))
            except (asyncio.TimeoutError, websockets.ConnectionClosed):
                break
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "advertise":
                    new = [c for c in m["channels"] if c["topic"] in topics and c["topic"] not in subscribed]
                    for c in new:
                        channels[c["id"]] = c
                        subscribed[c["topic"]] = len(subscribed) + 1
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": subscribed[c["topic"]], "channelId": c["id"]} for c in new]}))
                continue
            if msg[0] != MESSAGE_DATA:
                continue
            sub, log_time = struct.unpack_from("<IQ", msg, 1)
            topic = next(t for t, k in subscribed.items() if k == sub)
            got[topic].append((log_time, msg[13:]))
            poses = got.get("/vehicle1/pose", [])
            if all(got.values()) and len(poses) > 30 and _z(channels, "/vehicle1/pose", poses[-1][1]) > 0.9:
                break
    return channels, got


def _decoder(channels: dict, topic: str):
    c = next(c for c in channels.values() if c["topic"] == topic)
    if c["encoding"] == "json":
        return json.loads
    data = base64.b64decode(c["schema"]) if c.get("schemaEncoding", "protobuf") == "protobuf" else c["schema"]
    return DecoderFactory().decoder_for("protobuf", Schema(id=1, name=c["schemaName"], encoding="protobuf", data=data))


def _z(channels, topic, payload) -> float:
    return _decoder(channels, topic)(payload).pose.position.z


@pytest.mark.flight
def test_a_foxglove_client_sees_the_flight_live(tmp_path):
    """GIVEN `fly --sim 2 --fast --headless --foxglove PORT --log DIR` flying a 10 s hover
    WHEN a WebSocket client speaking Foxglove's protocol connects during the flight and subscribes
    THEN it is advertised the export's topics with Foxglove's schemas (PoseInFrame, SceneUpdate,
    Log) and gets poses in the world frame that climb to the hover height, the room and the scene
    of both vehicles, and the vehicles' states; the flight ends 0 and its summary counts the
    snapshots handed to the server and the ones dropped."""
    port = _free_port()
    env = dict(os.environ)
    proc = subprocess.Popen([sys.executable, "-m", "microswarm.cli", "fly", "--sim", "2", "--duration", "10",
                             "--fast", "--headless", "--foxglove", str(port), "--log", str(tmp_path / "log")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        topics = ["/vehicle1/pose", "/vehicle2/pose", "/room", "/scene", "/vehicle1/state", "/vehicle1/reference"]
        channels, got = asyncio.run(_listen(port, topics, time.monotonic() + 60))
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    schemas = {c["topic"]: c["schemaName"] for c in channels.values()}
    assert schemas["/vehicle1/pose"] == "foxglove.PoseInFrame" and schemas["/scene"] == "foxglove.SceneUpdate"
    assert all(got[t] for t in topics), {t: len(v) for t, v in got.items()}
    pose = _decoder(channels, "/vehicle1/pose")
    poses = [pose(p) for _, p in got["/vehicle1/pose"]]
    assert {p.frame_id for p in poses} == {"world"}
    z = np.array([p.pose.position.z for p in poses])
    assert z.max() > 0.9                                     # took off, z up
    t = np.array([lt for lt, _ in got["/vehicle1/pose"]]) * 1e-9
    assert abs(t[-1] - time.time()) < 120                    # live: wall-clock log times
    room = _decoder(channels, "/room")(got["/room"][0][1])
    assert room.entities[0].id == "room" and len(room.entities[0].lines[0].points) == 24
    scene = _decoder(channels, "/scene")(got["/scene"][-1][1])
    assert [e.id for e in scene.entities] == ["vehicle1", "vehicle2"]
    states = {json.loads(p)["state"] for _, p in got["/vehicle1/state"]}
    assert states & {"taking off", "flying"}
    summary = json.loads((tmp_path / "log" / "manifest.json").read_text())["summary"]["foxglove"]
    assert summary["url"] == f"ws://127.0.0.1:{port}" and summary["snapshots_sent"] > 10
    assert summary["snapshots_dropped"] >= 0


def test_a_port_in_use_is_refused_before_the_flight(tmp_path):
    """GIVEN a port another process listens on
    WHEN `fly --foxglove PORT` starts
    THEN it exits 2 with one line naming --foxglove and the port, and writes no flight log."""
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        res = subprocess.run([sys.executable, "-m", "microswarm.cli", "fly", "--sim", "1", "--duration", "1",
                              "--fast", "--headless", "--foxglove", str(port)], capture_output=True, text=True,
                             timeout=60, cwd=tmp_path)
    assert res.returncode == 2, res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "--foxglove" in lines[0] and str(port) in lines[0]
    assert not (tmp_path / "flights").exists()
