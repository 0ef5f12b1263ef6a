#!/usr/bin/env python3
"""Write the seed corpus of the firmware's receive-path fuzzer (firmware_c/fuzz/corpus/).

Each seed is a sequence of radio packets in the harness's format (a length byte, then the
packet: fuzz/fuzz_rx.c), made of real MAVLink 2 frames from pymavlink as the base station
sends them: arm and disarm, attitude setpoints, mocap, parameter requests and sets, flight
termination, the base station's heartbeat; what ground stations ask (capabilities, message
requests and intervals, COMMAND_INT, missions, FTP, refused parameters); plus the broken
datagram of issue 13 (a header announcing 255 bytes) before good frames.  Usage: tools/fuzz_seeds.py [OUT_DIR]
"""
from __future__ import annotations

import sys
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink


def packets(*frames: bytes) -> bytes:
    return b"".join(bytes([len(f)]) + f for f in frames)


def main() -> int:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "firmware_c" / "fuzz" / "corpus"
    out.mkdir(parents=True, exist_ok=True)
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    arm = mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    disarm = mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav)
    term = mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    sp = mav.set_attitude_target_encode(10, 1, 1, 0, [1, 0, 0, 0], 0.1, -0.2, 0.0, 0.55).pack(mav)
    mocap = mav.att_pos_mocap_encode(1_700_000_000_000_000, [0.7071, 0, 0, 0.7071], 1.0, 2.0, -0.5,
                                     [float("nan")] + [0.0] * 20).pack(mav)
    hb = mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4).pack(mav)
    plist = mav.param_request_list_encode(1, 1).pack(mav)
    pread = mav.param_request_read_encode(1, 1, b"EST_KP", -1).pack(mav)
    pset = mav.param_set_encode(1, 1, b"ATT_KR_X", 0.12, mavlink.MAV_PARAM_TYPE_REAL32).pack(mav)
    lying = bytes([0xFD, 255, 0, 0, 0, 255, 190, 76, 0, 0])
    # what ground stations and MAVSDK ask (issue 15)
    cmd = mav.command_long_encode
    caps = cmd(1, 1, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    reqmsg = cmd(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 245, 0, 0, 0, 0, 0, 0).pack(mav)
    interval = cmd(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 31, 100000, 0, 0, 0, 0, 0).pack(mav)
    getint = cmd(1, 1, mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    arm_int = mav.command_int_encode(1, 1, 0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    takeoff = cmd(1, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 1.0).pack(mav)
    missions = [mav.mission_request_list_encode(1, 1, 0).pack(mav), mav.mission_count_encode(1, 1, 3, 0).pack(mav),
                mav.mission_clear_all_encode(1, 1, 0).pack(mav)]
    ftp = bytearray(251)
    ftp[3], ftp[4], ftp[12:28] = 4, 16, b"@PARAM/param.pck"
    ftp_open = mav.file_transfer_protocol_encode(0, 1, 1, list(ftp)).pack(mav)
    unknown = mav.param_request_read_encode(1, 1, b"NO_SUCH", -1).pack(mav)
    bad_set = mav.param_set_encode(1, 1, b"AF_MASS", 1.0, mavlink.MAV_PARAM_TYPE_REAL32).pack(mav)
    seeds = {
        "arm_fly_disarm": packets(hb, arm, sp, sp, mocap, sp, disarm),
        "terminate": packets(arm, sp, term, sp),
        "params": packets(plist, pread, pset, pread),
        "lying_header": packets(lying, arm, arm, arm),
        "split_frame": packets(arm[:20], arm[20:], sp),
        "stream": hb + arm + sp + mocap + bytes([1]),      # odd last byte: also fed as a UART stream
        "ground_station": packets(caps, reqmsg, interval, getint, arm_int, takeoff, *missions, ftp_open,
                                  unknown, bad_set),
    }
    for name, data in seeds.items():
        (out / name).write_bytes(data)
    print(f"{len(seeds)} seeds in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
