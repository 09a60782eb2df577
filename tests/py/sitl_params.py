#!/usr/bin/env python3
"""The parameter protocol of `quadpilot sitl`, read with pymavlink, against what the real stacks
answered the same reads (PX4 SIH main 2026-08, ArduCopter SITL master 2025-09; recorded in
docs/HARDWARE.md, "The preflight check").

Run by tests/sitl_pymavlink.rs with an emulator's address and its profile:

- px4: INT32 parameters bytewise (MAV_1_MODE 2, MAV_0_RATE 1200, COM_RC_IN_MODE 3 as the
  float with those bits), REAL32 as floats, no answer for MAV_1_CONFIG (PX4 SITL has none);
- ardupilot: the number as a float with the parameter's own type (FS_GCS_ENABLE INT8 0.0,
  SERIAL1_BAUD INT32 57.0, MAV_GCS_SYSID INT16 255.0, GUID_TIMEOUT REAL32 3.0), param_index
  65535 for a read by name, nothing for an unknown name, and a PARAM_SET of an INT8 stored and
  read back; AUTOPILOT_VERSION does not claim PARAM_ENCODE_BYTEWISE.

Exit 0 = pass, 1 = a check failed, 77 = skipped (pymavlink missing).
"""

import argparse
import os
import struct
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from checks import check, pymavlink_or_skip  # noqa: E402

mavutil = pymavlink_or_skip()
M = mavutil.mavlink


def read(m, name, timeout=1.0):
    m.mav.param_request_read_send(1, 1, name.encode(), -1)
    end = time.time() + timeout
    while time.time() < end:
        pv = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if pv is not None and pv.param_id == name:
            return pv
    return None


def bits(x):
    return struct.unpack("<i", struct.pack("<f", x))[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sitl", required=True)
    ap.add_argument("--profile", choices=["px4", "ardupilot"], required=True)
    a = ap.parse_args()
    m = mavutil.mavlink_connection("udpout:" + a.sitl, source_system=1, source_component=191,
                                   dialect="common")
    m.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    check(m.wait_heartbeat(timeout=5) is not None, "heartbeat")
    if a.profile == "px4":
        for name, want in [("MAV_1_MODE", 2), ("MAV_0_RATE", 1200), ("COM_RC_IN_MODE", 3),
                           ("EKF2_EV_CTRL", 0)]:
            pv = read(m, name)
            check(pv is not None and pv.param_type == M.MAV_PARAM_TYPE_INT32
                  and bits(pv.param_value) == want,
                  "%s INT32 bytewise %d (got %r)" % (name, want, pv and pv.param_value))
        pv = read(m, "COM_OF_LOSS_T")
        check(pv is not None and pv.param_type == M.MAV_PARAM_TYPE_REAL32
              and pv.param_value == 1.0, "COM_OF_LOSS_T REAL32 1.0")
        check(read(m, "MAV_1_CONFIG", 0.5) is None, "no MAV_1_CONFIG, as PX4 SITL")
        return
    for name, ty, want in [("FS_GCS_ENABLE", M.MAV_PARAM_TYPE_INT8, 0.0),
                           ("SERIAL1_PROTOCOL", M.MAV_PARAM_TYPE_INT8, 2.0),
                           ("SERIAL5_PROTOCOL", M.MAV_PARAM_TYPE_INT8, -1.0),
                           ("SERIAL1_BAUD", M.MAV_PARAM_TYPE_INT32, 57.0),
                           ("GUID_OPTIONS", M.MAV_PARAM_TYPE_INT32, 8.0),
                           ("MAV_GCS_SYSID", M.MAV_PARAM_TYPE_INT16, 255.0),
                           ("GUID_TIMEOUT", M.MAV_PARAM_TYPE_REAL32, 3.0),
                           ("EK3_SRC1_POSXY", M.MAV_PARAM_TYPE_INT8, 3.0)]:
        pv = read(m, name)
        check(pv is not None and pv.param_type == ty and pv.param_value == want
              and pv.param_index == 65535,
              "%s type %d value %r index 65535 (got %r)" % (name, ty, want, pv))
    check(read(m, "COM_OF_LOSS_T", 0.5) is None, "PX4's names get no answer")
    m.mav.param_set_send(1, 1, b"FS_GCS_ENABLE", 5.0, M.MAV_PARAM_TYPE_INT8)
    pv = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
    check(pv is not None and pv.param_id == "FS_GCS_ENABLE" and pv.param_value == 5.0,
          "PARAM_SET FS_GCS_ENABLE 5 answered with 5.0")
    pv = read(m, "FS_GCS_ENABLE")
    check(pv is not None and pv.param_value == 5.0, "FS_GCS_ENABLE reads back 5")
    m.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    av = m.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=2.0)
    check(av is not None
          and not av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
          "AUTOPILOT_VERSION does not claim PARAM_ENCODE_BYTEWISE")


if __name__ == "__main__":
    main()
    print("PASS: all parameter checks")
