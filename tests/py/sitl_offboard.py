#!/usr/bin/env python3
"""Drive a running `quadpilot sitl` with pymavlink, an independent MAVLink implementation.

Run by tests/sitl_pymavlink.rs with the emulator's address. Checks, against the PX4 profile in
lockstep: heartbeat and PX4 custom-mode decoding; AUTOPILOT_VERSION on MAV_CMD_REQUEST_MESSAGE
and INT32 parameters encoded bytewise; OFFBOARD refused without a setpoint stream
(COMMAND_ACK + STATUSTEXT) and accepted after one setpoint; arming refused (mode not suitable) then
accepted; climb with thrust above hover and descent below; landing detected and auto-disarm;
offboard loss -> AUTO.LAND failsafe with a STATUSTEXT; and a second connection acting as a
ground station sees the mode and armed changes. Exit 0 = pass, 1 = a check failed, 77 = skipped
(pymavlink missing).
"""

import argparse
import os
import struct
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from checks import check, fail, pymavlink_or_skip  # noqa: E402

mavutil = pymavlink_or_skip()
M = mavutil.mavlink
HOVER = None
WAIT = 5.0




def px4_mode(custom_mode):
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


class Client:
    def __init__(self, addr, sysid, compid):
        self.m = mavutil.mavlink_connection("udpout:" + addr, source_system=sysid,
                                            source_component=compid, dialect="common")
        self.texts = []
        self.hb = None
        self.t_ms = 0
        self.watcher = None
        self.seen = set()

    def watch(self):
        """Drain the ground-station connection, recording every (mode, armed) it sees."""
        if self.watcher is None:
            return
        while True:
            msg = self.watcher.m.recv_match(blocking=False)
            if msg is None:
                return
            if msg.get_type() == "HEARTBEAT" and msg.autopilot == M.MAV_AUTOPILOT_PX4:
                self.seen.add((px4_mode(msg.custom_mode),
                               bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)))

    def note(self, msg):
        t = msg.get_type()
        if t == "STATUSTEXT":
            self.texts.append(msg.text)
        elif t == "HEARTBEAT" and msg.autopilot == M.MAV_AUTOPILOT_PX4:
            self.hb = msg
        elif t == "SYSTEM_TIME":
            self.t_ms = msg.time_boot_ms

    def recv(self, types, timeout=WAIT, cond=lambda m: True):
        end = time.time() + timeout
        while time.time() < end:
            msg = self.m.recv_match(blocking=True, timeout=0.1)
            self.watch()
            if msg is None:
                continue
            self.note(msg)
            if msg.get_type() in types and cond(msg):
                return msg
        return None

    def heartbeat(self):
        self.m.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                  M.MAV_STATE_ACTIVE)

    def command(self, cmd, params):
        p = list(params) + [0.0] * (7 - len(params))
        for _ in range(3):
            self.m.mav.command_long_send(1, 1, cmd, 0, *p)
            ack = self.recv(["COMMAND_ACK"], timeout=2.0, cond=lambda a: a.command == cmd)
            if ack is not None:
                return ack.result
        fail("no COMMAND_ACK for command %d" % cmd)

    def set_mode(self, main, sub=0):
        return self.command(M.MAV_CMD_DO_SET_MODE,
                            [M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub])

    def arm(self, arm):
        return self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, [1.0 if arm else 0.0])

    def step(self, thrust, rates=(0.0, 0.0, 0.0)):
        """One lockstep step: a rates + thrust setpoint, then wait for the burst's clock."""
        before = self.t_ms
        self.m.mav.set_attitude_target_send(0, 1, 1, M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE,
                                            [1, 0, 0, 0], rates[0], rates[1], rates[2], thrust)
        st = self.recv(["SYSTEM_TIME"], cond=lambda m: m.time_boot_ms > before)
        if st is None:
            fail("no lockstep burst after a setpoint (t=%d ms)" % before)

    def position(self):
        lp = self.recv(["LOCAL_POSITION_NED"])
        if lp is None:
            fail("no LOCAL_POSITION_NED")
        return lp

    def wait_text(self, needle, timeout=WAIT):
        end = time.time() + timeout
        while time.time() < end:
            if any(needle in t for t in self.texts):
                return True
            self.recv(["STATUSTEXT"], timeout=0.2)
        return False


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sitl", required=True, help="emulator MAVLink address IP:PORT")
    ap.add_argument("--hover", type=float, required=True, help="printed hover throttle")
    args = ap.parse_args()

    c = Client(args.sitl, 1, 191)
    gcs = Client(args.sitl, 255, 190)
    c.heartbeat()
    gcs.heartbeat()
    c.watcher = gcs

    hb = c.recv(["HEARTBEAT"], cond=lambda m: m.autopilot == M.MAV_AUTOPILOT_PX4)
    check(hb is not None, "heartbeat received")
    check(hb.type == M.MAV_TYPE_QUADROTOR, "MAV_TYPE_QUADROTOR")
    check(hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, "custom mode flag set")
    check(px4_mode(hb.custom_mode) == (4, 3), "boots in AUTO.LOITER (main 4, sub 3)")
    check(not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, "boots disarmed")
    check(c.m.flightmode == "LOITER", "pymavlink decodes the mode as %r" % c.m.flightmode)

    # AUTOPILOT_VERSION on request, and INT32 parameters bytewise (what its capabilities say).
    c.m.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                              M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    av = c.recv(["AUTOPILOT_VERSION"])
    check(av is not None, "AUTOPILOT_VERSION answers MAV_CMD_REQUEST_MESSAGE")
    check(av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
          "capabilities say PARAM_ENCODE_BYTEWISE")
    c.m.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
    pv = c.recv(["PARAM_VALUE"], cond=lambda m: m.param_id == "COM_OBL_RC_ACT")
    check(pv is not None and pv.param_type == M.MAV_PARAM_TYPE_INT32, "COM_OBL_RC_ACT INT32")
    as_int = struct.unpack("<i", struct.pack("<f", pv.param_value))[0]
    check(as_int == 4, "COM_OBL_RC_ACT bytewise = 4 (Land), got %d" % as_int)
    c.m.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    pv = c.recv(["PARAM_VALUE"], cond=lambda m: m.param_id == "COM_OF_LOSS_T")
    check(pv is not None and pv.param_type == M.MAV_PARAM_TYPE_REAL32 and pv.param_value == 1.0,
          "COM_OF_LOSS_T REAL32 1.0")

    # OFFBOARD without a setpoint stream is refused, with a reason.
    r = c.set_mode(6)
    check(r == M.MAV_RESULT_TEMPORARILY_REJECTED, "OFFBOARD refused without a stream")
    check(c.wait_text("No offboard signal"), "STATUSTEXT says why OFFBOARD was refused")

    # Arming in AUTO.LAND is refused (a failed precondition), with a reason.
    check(c.set_mode(4, 6) == M.MAV_RESULT_ACCEPTED, "AUTO.LAND accepted while disarmed")
    check(c.arm(True) == M.MAV_RESULT_TEMPORARILY_REJECTED, "arming refused in AUTO.LAND")
    check(c.wait_text("Arming denied"), "STATUSTEXT says why arming was refused")

    # One setpoint is enough for OFFBOARD, as on real PX4 (no minimum streaming time); then
    # stream on and arm.
    c.step(0.0)
    check(c.set_mode(6) == M.MAV_RESULT_ACCEPTED, "OFFBOARD accepted after one setpoint")
    for _ in range(30):
        c.step(0.0)
    c.step(0.0)
    check(c.arm(True) == M.MAV_RESULT_ACCEPTED, "arming accepted in OFFBOARD with a stream")
    hb = c.recv(["HEARTBEAT"], cond=lambda m: m.autopilot == M.MAV_AUTOPILOT_PX4
                and m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, timeout=WAIT)
    if hb is None:
        # Heartbeats are 1 Hz of simulated time: step until one arrives.
        for _ in range(60):
            c.step(0.0)
            if c.hb is not None and c.hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED:
                break
        hb = c.hb
    check(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, "HEARTBEAT shows armed")
    check(px4_mode(hb.custom_mode) == (6, 0), "HEARTBEAT shows OFFBOARD")

    # Thrust above hover climbs, below hover descends.
    z0 = c.position().z
    for _ in range(50):
        c.step(args.hover + 0.03)
    lp = c.position()
    check(lp.z < z0 - 0.4, "climbs with thrust above hover (z_ned %.2f -> %.2f)" % (z0, lp.z))
    check(lp.vz < -0.5, "climb rate %.2f m/s up" % -lp.vz)
    check(c.wait_text("Takeoff detected", timeout=1.0), "STATUSTEXT Takeoff detected")
    for _ in range(70):
        c.step(args.hover - 0.03)
    lp = c.position()
    check(lp.z < -0.1 and lp.vz > 0.3, "descends with thrust below hover (%.2f m/s down)" % lp.vz)

    # Landing is detected and the vehicle disarms itself.
    disarmed = False
    for _ in range(1500):
        c.step(args.hover - 0.005)
        if c.hb is not None and not c.hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED:
            disarmed = True
            break
    check(disarmed, "auto-disarm after landing")
    check(c.wait_text("Landing detected", timeout=1.0), "STATUSTEXT Landing detected")
    check(c.wait_text("Disarmed by landing", timeout=1.0), "STATUSTEXT Disarmed by landing")
    es = c.recv(["EXTENDED_SYS_STATE"], timeout=WAIT)
    check(es is not None and es.landed_state == M.MAV_LANDED_STATE_ON_GROUND,
          "EXTENDED_SYS_STATE on ground")

    # Offboard loss: climb, stop streaming, the failsafe lands with a STATUSTEXT.
    check(c.arm(True) == M.MAV_RESULT_ACCEPTED, "re-armed in OFFBOARD")
    for _ in range(50):
        c.step(args.hover + 0.03)
    for _ in range(25):
        c.step(args.hover)
    check(c.position().z < -0.5, "airborne before the stream stops")
    c.texts.clear()
    check(c.wait_text("No offboard signal, failsafe: Land", timeout=10.0),
          "offboard loss -> STATUSTEXT failsafe")
    hb = c.recv(["HEARTBEAT"], timeout=WAIT, cond=lambda m: m.autopilot == M.MAV_AUTOPILOT_PX4
                and px4_mode(m.custom_mode) == (4, 6))
    check(hb is not None, "HEARTBEAT shows AUTO.LAND after the failsafe")
    check(hb.system_status == M.MAV_STATE_CRITICAL, "system status CRITICAL in failsafe")
    hb = c.recv(["HEARTBEAT"], timeout=15.0, cond=lambda m: m.autopilot == M.MAV_AUTOPILOT_PX4
                and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
    check(hb is not None, "failsafe landing ends disarmed")

    # The ground station saw every change.
    c.recv(["HEARTBEAT"], timeout=1.5, cond=lambda m: False)
    seen = c.seen
    print("GCS saw (mode, armed):", sorted(seen))
    check(((6, 0), True) in seen, "GCS saw OFFBOARD armed")
    check(((4, 6), True) in seen or ((4, 6), False) in seen, "GCS saw AUTO.LAND")
    check(any(not armed for _, armed in seen), "GCS saw disarmed")
    print("PASS: all pymavlink checks")


if __name__ == "__main__":
    main()
