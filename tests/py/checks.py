"""What every test-side checker prints: `ok:` per passed check, `FAIL:` and exit 1 on the first
failed one (the Rust side reads both); and the pymavlink import they share (MAVLink 2, or exit
77 = skipped when pymavlink is missing, which the Rust side turns into SKIPPED or, under CI, a
failure)."""

import os
import sys


def pymavlink_or_skip():
    os.environ.setdefault("MAVLINK20", "1")
    try:
        from pymavlink import mavutil
    except ImportError:
        print("SKIP: pymavlink is not installed (pip install pymavlink)")
        sys.exit(77)
    return mavutil


def fail(msg):
    print("FAIL:", msg)
    sys.exit(1)


def check(cond, msg):
    if not cond:
        fail(msg)
    print("ok:", msg)
