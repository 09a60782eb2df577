#!/usr/bin/env python3
"""MAVLink 2 signing of `quadpilot sitl`, checked with pymavlink's own signing implementation.

Run by tests/sitl_pymavlink.rs with the address of an emulator started without a key. As a
ground station sets up signing on PX4 (QGroundControl, MAVProxy's `signing setup`):

- before a key: the emulator's HEARTBEATs are unsigned, an unsigned command is answered;
- SETUP_SIGNING (unsigned, no key yet) sets the key: from then on every frame the emulator sends
  carries a signature pymavlink verifies, a signed command is answered, and an unsigned one, one
  signed with another key and a replay of the signed one's bytes are not;
- an unsigned HEARTBEAT is still taken (PX4 lets HEARTBEAT through unsigned);
- a signed SETUP_SIGNING with an all-zero key turns signing off again.

Exit 0 = pass, 1 = a check failed, 77 = skipped (pymavlink missing).
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from checks import check, fail, pymavlink_or_skip  # noqa: E402

mavutil = pymavlink_or_skip()
M = mavutil.mavlink
KEY = bytes(range(1, 33))
WRONG = bytes([0x5A] * 32)




def connect(addr, sysid):
    m = mavutil.mavlink_connection("udpout:" + addr, source_system=sysid,
                                   source_component=190, dialect="common")
    m.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
    return m


def heartbeat(m, timeout=3.0):
    """The emulator's next HEARTBEAT, and whether it came signed."""
    end = time.time() + timeout
    while time.time() < end:
        try:
            msg = m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
        except Exception:  # pymavlink raises on a frame its signing refuses
            continue
        if msg is not None and msg.get_srcSystem() == 1:
            # Signed on the wire: MAVLink 2 with the signed incompatibility flag (pymavlink's
            # own get_signed() is true only when it verified the signature itself).
            buf = bytes(msg.get_msgbuf())
            return msg, buf[0] == 0xFD and bool(buf[2] & 0x01)
    return None, None


def drain(m):
    while True:
        try:
            if m.recv_match(blocking=False) is None:
                return
        except Exception:
            pass


def request_version(m):
    """Send MAV_CMD_REQUEST_MESSAGE(AUTOPILOT_VERSION) and return the packed frame sent."""
    msg = m.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    buf = msg.pack(m.mav)
    m.write(buf)
    return buf


def acked(m, timeout=1.5):
    end = time.time() + timeout
    while time.time() < end:
        try:
            a = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        except Exception:
            continue
        if a is not None and a.command == M.MAV_CMD_REQUEST_MESSAGE:
            return a
    return None


def status_text(m, needle, timeout=2.0):
    end = time.time() + timeout
    while time.time() < end:
        try:
            t = m.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
        except Exception:
            continue
        if t is not None and needle in t.text:
            return True
    return False


def sign(m, key):
    m.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sitl", required=True)
    a = ap.parse_args()

    gcs = connect(a.sitl, 255)
    hb, signed = heartbeat(gcs)
    check(hb is not None and not signed, "without a key the emulator's HEARTBEATs are unsigned")
    drain(gcs)
    request_version(gcs)
    check(acked(gcs) is not None, "without a key an unsigned command is answered")

    # Provision the key, as `signing setup` does: SETUP_SIGNING (unsigned: no key yet).
    stamp = int((time.time() - 1420070400) * 100000)
    gcs.mav.setup_signing_send(1, 1, KEY, stamp)
    sign(gcs, KEY)
    check(status_text(gcs, "MAVLink signing key accepted"),
          "the key is acknowledged with PX4's STATUSTEXT")
    time.sleep(0.3)
    drain(gcs)
    good0 = gcs.mav.signing.goodsig_count
    hb, signed = heartbeat(gcs)
    check(hb is not None and signed, "after SETUP_SIGNING the emulator's HEARTBEATs are signed")
    check(gcs.mav.signing.goodsig_count > good0,
          "pymavlink verifies the emulator's signatures with the key")
    drain(gcs)
    sent = request_version(gcs)
    check(acked(gcs) is not None, "a command signed with the key is answered")

    # A replay of that frame, bytes unchanged, from the same connection.
    drain(gcs)
    gcs.write(sent)
    check(acked(gcs) is None, "a replayed signed command is not answered")

    other = connect(a.sitl, 254)  # unsigned; PX4 takes its HEARTBEAT, so it is a peer
    time.sleep(0.3)
    drain(other)
    request_version(other)
    check(acked(other) is None, "an unsigned command is not answered")
    drain(other)
    hb, signed = heartbeat(other)
    check(hb is not None and signed,
          "an unsigned ground station still hears the (signed) HEARTBEAT: PX4 takes unsigned ones")

    wrong = connect(a.sitl, 253)
    sign(wrong, WRONG)
    time.sleep(0.3)
    drain(wrong)
    request_version(wrong)
    check(acked(wrong) is None, "a command signed with another key is not answered")

    # Signing off: SETUP_SIGNING with an all-zero key and timestamp, signed with the key.
    gcs.mav.setup_signing_send(1, 1, bytes(32), 0)
    time.sleep(0.3)
    gcs.setup_signing(KEY, sign_outgoing=False, allow_unsigned_callback=lambda *_: True)
    drain(gcs)
    hb, signed = heartbeat(gcs)
    check(hb is not None and not signed, "a signed all-zero SETUP_SIGNING turns signing off")
    drain(other)
    request_version(other)
    check(acked(other) is not None, "with signing off an unsigned command is answered again")
    print("PASS: all signing checks")


if __name__ == "__main__":
    main()
