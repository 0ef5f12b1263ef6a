"""A ground station made of MAVSDK (the mavsdk Python package, a native binding): connects
to one vehicle, asks what the tests ask, prints one JSON object of {what: [seconds, result]}
and exits hard (MAVSDK's threads may still be blocked in a call that timed out).

    python tests/mavsdk_client.py udpout://127.0.0.1:PORT
"""
import asyncio
import json
import os
import sys
import time

TIMEOUT = 10.0


async def _timed(out, name, fn, timeout=TIMEOUT):
    t = time.monotonic()
    try:
        value = await asyncio.wait_for(fn(), timeout)
        out[name] = [round(time.monotonic() - t, 3), "ok", _plain(value)]
    except asyncio.TimeoutError:
        out[name] = [round(time.monotonic() - t, 3), "timeout", None]
    except Exception as exc:          # MAVSDK raises <Plugin>Error with its result enum
        result = getattr(exc, "result", None)
        out[name] = [round(time.monotonic() - t, 3), "error", getattr(result, "name", None) or str(exc)[:200]]


def _plain(v):
    if hasattr(v, "name") and not isinstance(v, (str, bytes)):
        return v.name
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return {k: _plain(x) for k, x in vars(v).items()} if hasattr(v, "__dict__") else str(v)


async def _first(agen):
    try:
        return await agen.__anext__()
    finally:
        await agen.aclose()


async def main(url: str) -> dict:
    import mavsdk
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.ftp import FtpAsync
    from mavsdk.asyncio.plugins.info import InfoAsync
    from mavsdk.asyncio.plugins.mission import MissionAsync
    from mavsdk.asyncio.plugins.param import ParamAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    mavsdk.log_subscribe(lambda *a: True)          # quiet
    out: dict = {}
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await sdk.add_any_connection(url)
    t = time.monotonic()
    system = await sdk.first_autopilot(timeout_s=TIMEOUT)
    out["discovery"] = [round(time.monotonic() - t, 3), "ok" if system is not None else "timeout", None]
    if system is None:
        return out
    info, param, tel = InfoAsync(system), ParamAsync(system), TelemetryAsync(system)
    await _timed(out, "info.version", info.get_version)
    await _timed(out, "param.get EST_KP", lambda: param.get_param_float("EST_KP"))
    await _timed(out, "param.set EST_KP 0.5", lambda: param.set_param_float("EST_KP", 0.5))
    await _timed(out, "param.get EST_KP again", lambda: param.get_param_float("EST_KP"))
    await _timed(out, "param.set EST_KP 1e9", lambda: param.set_param_float("EST_KP", 1e9))
    await _timed(out, "param.get NO_SUCH", lambda: param.get_param_float("NO_SUCH"))
    await _timed(out, "param.all", lambda: _count(param))
    await _timed(out, "telemetry.armed", lambda: _first(tel.subscribe_armed()))
    await _timed(out, "telemetry.health", lambda: _first(tel.subscribe_health()))
    await _timed(out, "telemetry.landed_state", lambda: _first(tel.subscribe_landed_state()))
    action = ActionAsync(system)
    await _timed(out, "action.arm", action.arm)
    await _timed(out, "telemetry.armed after arm", lambda: _armed_within(tel, 0.5))
    await _timed(out, "action.takeoff", action.takeoff)
    await _timed(out, "mission.download", MissionAsync(system).download_mission)
    await _timed(out, "ftp.list_directory", lambda: FtpAsync(system).list_directory("/"))
    return out


async def _count(param):
    a = await param.get_all_params()
    return len(a.float_params) + len(a.int_params) + len(a.custom_params)


async def _armed_within(tel, seconds):
    deadline = time.monotonic() + seconds
    async for armed in tel.subscribe_armed():
        if armed or time.monotonic() > deadline:
            return armed


if __name__ == "__main__":
    result = asyncio.new_event_loop().run_until_complete(main(sys.argv[1]))
    print(json.dumps(result), flush=True)
    os._exit(0)
