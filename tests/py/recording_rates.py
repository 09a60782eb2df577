#!/usr/bin/env python3
"""Rate of every message type real PX4 sent in the onboard-link recording, per phase.

The recording (../shared/data/px4_sih_offboard_link.jsonl.gz from the repository root, or the
path given) is one JSON object a line: t, dir ("in" = sent by PX4, "out" = the client's
command), type, src, msg. The phases are cut at the client's own commands:

- default:   from the first frame to the first MAV_CMD_SET_MESSAGE_INTERVAL (PX4's onboard
             defaults, nothing requested yet);
- requested: from the last SET_MESSAGE_INTERVAL's answer to the first DO_SET_MODE (ODOMETRY,
             ATTITUDE_QUATERNION, LOCAL_POSITION_NED and HIGHRES_IMU asked for at 100 Hz);
- flight:    from the arming command to AUTO.LAND (offboard, armed, flying).

A rate is (frames - 1) / (last - first) inside the phase, so the phase's edges do not bias
it; types with one frame or none in a phase print "-". Only the standard library is used.
Usage: recording_rates.py [RECORDING] [--json]
"""

import gzip
import json
import os
import sys

MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511


def default_path():
    here = os.path.dirname(os.path.abspath(__file__))
    root = os.path.dirname(os.path.dirname(here))
    return os.path.join(root, "..", "shared", "data", "px4_sih_offboard_link.jsonl.gz")


def load(path):
    with gzip.open(path, "rt") as f:
        return [json.loads(line) for line in f if line.strip()]


def phases(rows):
    """(name, start, end) of each phase, from the client's commands."""
    out = [r for r in rows if r["dir"] == "out" and r["type"] == "COMMAND_LONG"]
    acks = [r for r in rows if r["dir"] == "in" and r["type"] == "COMMAND_ACK"]

    def cmd_times(cmd):
        return [r["t"] for r in out if r["msg"]["command"] == cmd]

    intervals = cmd_times(MAV_CMD_SET_MESSAGE_INTERVAL)
    modes = cmd_times(MAV_CMD_DO_SET_MODE)
    arm = cmd_times(MAV_CMD_COMPONENT_ARM_DISARM)
    last_interval_ack = max(
        r["t"] for r in acks if r["msg"]["command"] == MAV_CMD_SET_MESSAGE_INTERVAL
    )
    t0 = rows[0]["t"]
    return [
        ("default", t0, intervals[0]),
        ("requested", last_interval_ack, modes[0]),
        ("flight", arm[0], modes[-1]),
    ]


def rates(rows, start, end):
    times = {}
    for r in rows:
        if r["dir"] == "in" and start <= r["t"] < end:
            times.setdefault(r["type"], []).append(r["t"])
    res = {}
    for k, ts in times.items():
        res[k] = (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else None
    return res


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    path = args[0] if args else default_path()
    if not os.path.exists(path):
        print(f"recording not found: {path}", file=sys.stderr)
        sys.exit(2)
    rows = load(path)
    ph = phases(rows)
    table = {name: rates(rows, a, b) for name, a, b in ph}
    if "--json" in sys.argv:
        print(json.dumps({"phases": {n: [a, b] for n, a, b in ph}, "rates": table}, indent=1))
        return
    types = sorted({k for r in table.values() for k in r})
    print("phases: " + ", ".join(f"{n} {a:.2f}-{b:.2f} s" for n, a, b in ph))
    print(f"{'type':28}" + "".join(f"{n:>11}" for n, _, _ in ph) + "   (Hz)")
    for k in types:
        cells = []
        for n, _, _ in ph:
            v = table[n].get(k)
            cells.append(f"{v:11.1f}" if v is not None else f"{'-':>11}")
        print(f"{k:28}" + "".join(cells))


if __name__ == "__main__":
    main()
