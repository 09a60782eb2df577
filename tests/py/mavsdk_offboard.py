#!/usr/bin/env python3
"""MAVSDK offboard attitude-rate flight check against a running PX4 (e.g. SITL with SIH).

What it checks, in order; each step is printed with the time since start, and the script
exits 0 only if every step happened (otherwise exit 1 with "FAIL [step] reason"):

  connect   add the MAVLink connection and wait until an autopilot is connected
  ready     wait until PX4 reports a local position estimate (so arming can pass)
  arm       arm (retried while PX4's pre-arm checks are still failing); a zero-thrust
            attitude-rate setpoint stream runs first, so arming also works if a previous
            client left PX4 in OFFBOARD mode
  offboard  send one attitude-rate setpoint (MAVSDK requires one before start), then
            offboard.start() with AttitudeRate(0, 0, 0, thrust); telemetry flight mode
            must become OFFBOARD
  climb     thrust above hover (--climb-thrust, default 0.25) for --climb-time s (1.5);
            telemetry position_velocity_ned must show a rise of >= --min-rise m (0.5)
  descend   thrust a bit under hover (--descend-thrust, default 0.15) until the vehicle is
            --min-drop m (0.3) below its highest point
  land      offboard.stop(), action.land(), then wait until telemetry in_air is False
            and armed is False
A total timeout (--timeout, default 90 s) ends the script in any step.

Works with the native MAVSDK Python binding (`pip install mavsdk`, version >= 4, module
mavsdk.asyncio) and with the older gRPC MAVSDK-Python (`pip install mavsdk-grpc`, module
mavsdk_grpc, or `mavsdk<4`), which runs its bundled mavsdk_server.

Usage: mavsdk_offboard.py [--url udpin://0.0.0.0:14540]
  PX4 SITL's offboard/API MAVLink link sends to UDP 14540 (+instance). MAVSDK >= 2 wants
  "udpin://0.0.0.0:14540"; the old form "udp://:14540" (the default here) is rewritten to it.
"""
import argparse
import asyncio
import math
import os
import sys
import threading
import time

T0 = time.monotonic()


_LOG_LOCK = threading.Lock()  # MAVSDK's log callback prints from its own thread


def log(msg):
    line = f"[{time.monotonic() - T0:6.2f}s] {msg}\n"
    with _LOG_LOCK:
        sys.stdout.write(line)
        sys.stdout.flush()


class StepFailed(Exception):
    def __init__(self, step, reason):
        super().__init__(f"{step}: {reason}")
        self.step, self.reason = step, reason


def normalize_url(url):
    """udp://HOST:PORT (MAVSDK 1.x style) -> udpin://HOST:PORT, empty HOST -> 0.0.0.0."""
    if url.startswith("udp://"):
        rest = url[len("udp://"):]
        host, _, port = rest.rpartition(":")
        return f"udpin://{host or '0.0.0.0'}:{port}"
    return url


# --------------------------------------------------------------------------------------
# Backends: the same small interface over the native (>= 4) and the gRPC (< 4) packages.
# --------------------------------------------------------------------------------------
class NativeBackend:
    name = "mavsdk (native, >= 4)"

    def __init__(self):
        import mavsdk
        from mavsdk.asyncio import Mavsdk, Configuration, ComponentType
        from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
        from mavsdk.asyncio.plugins.offboard import OffboardAsync, AttitudeRate, OffboardError
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync, FlightMode
        self.FlightMode = FlightMode
        self.version = mavsdk.__version__
        from mavsdk.logging import log_subscribe, LogLevel

        def on_log(level, msg, _file, _line):
            # MAVSDK's own info/warnings and PX4's STATUSTEXT ("MAVLink: ..."); no debug chatter.
            if level >= LogLevel.INFO or msg.startswith("MAVLink:"):
                log(f"    mavsdk {level.name.lower()}: {msg.strip()}")
            return True  # handled: suppress MAVSDK's default printing

        log_subscribe(on_log)
        self._Mavsdk, self._Configuration, self._ComponentType = Mavsdk, Configuration, ComponentType
        self._ActionAsync, self._OffboardAsync, self._TelemetryAsync = ActionAsync, OffboardAsync, TelemetryAsync
        self.AttitudeRate = AttitudeRate
        self.errors = (ActionError, OffboardError)
        self._mavsdk = None

    async def connect(self, url, timeout):
        cfg = self._Configuration.create_with_component_type(self._ComponentType.GROUND_STATION)
        self._mavsdk = self._Mavsdk(cfg)
        await self._mavsdk.add_any_connection(url)
        system = await self._mavsdk.first_autopilot(timeout_s=timeout)
        if system is None:
            return False
        end = time.monotonic() + timeout
        while not await system.is_connected():
            if time.monotonic() > end:
                return False
            await asyncio.sleep(0.1)
        self.action = self._ActionAsync(system)
        self.offboard = self._OffboardAsync(system)
        self.telemetry = self._TelemetryAsync(system)
        return True

    def streams(self):
        t = self.telemetry
        return {"pv": t.subscribe_position_velocity_ned(), "in_air": t.subscribe_in_air(),
                "armed": t.subscribe_armed(), "mode": t.subscribe_flight_mode(),
                "health": t.subscribe_health()}

    def close(self):
        if self._mavsdk is not None:
            self._mavsdk.destroy()


class GrpcBackend:
    name = "MAVSDK-Python gRPC (< 4)"

    def __init__(self):
        try:
            import mavsdk_grpc as pkg
        except ImportError:
            import mavsdk as pkg  # mavsdk < 4
        from importlib import import_module
        self._System = pkg.System
        offb = import_module(pkg.__name__ + ".offboard")
        act = import_module(pkg.__name__ + ".action")
        self.AttitudeRate = offb.AttitudeRate
        self.FlightMode = import_module(pkg.__name__ + ".telemetry").FlightMode
        self.errors = (act.ActionError, offb.OffboardError)
        try:
            from importlib.metadata import version
            self.version = version("mavsdk-grpc" if pkg.__name__ == "mavsdk_grpc" else "mavsdk")
        except Exception:
            self.version = getattr(pkg, "__version__", "?")
        self.name += f" [{pkg.__name__}]"
        self._drone = None

    async def connect(self, url, timeout):
        self._drone = self._System()
        await self._drone.connect(system_address=url)

        async def wait():
            async for state in self._drone.core.connection_state():
                if state.is_connected:
                    return True
        try:
            await asyncio.wait_for(wait(), timeout)
        except asyncio.TimeoutError:
            return False
        self.action, self.offboard, self.telemetry = self._drone.action, self._drone.offboard, self._drone.telemetry
        return True

    def streams(self):
        t = self.telemetry
        return {"pv": t.position_velocity_ned(), "in_air": t.in_air(), "armed": t.armed(),
                "mode": t.flight_mode(), "health": t.health()}

    def close(self):
        # mavsdk_server is a child process; os._exit skips the package's atexit cleanup.
        proc = getattr(self._drone, "_server_process", None)
        if proc is not None and hasattr(proc, "kill"):
            proc.kill()


def make_backend():
    try:
        import mavsdk.asyncio  # noqa: F401  (exists only in the native binding, >= 4)
        return NativeBackend()
    except ImportError:
        return GrpcBackend()


# --------------------------------------------------------------------------------------
class Flight:
    def __init__(self, be, args):
        self.be, self.args = be, args
        self.state = {"pv": None, "in_air": None, "armed": None, "mode": None, "health": None}
        self.tasks = []

    async def _follow(self, key, gen):
        async for v in gen:
            self.state[key] = v

    def start_telemetry(self):
        for key, gen in self.be.streams().items():
            self.tasks.append(asyncio.ensure_future(self._follow(key, gen)))

    def mode(self):
        m = self.state["mode"]
        if isinstance(m, int) and not hasattr(m, "name") and self.be.FlightMode is not None:
            try:
                m = self.be.FlightMode(m)
            except ValueError:
                pass
        return getattr(m, "name", m)

    def up(self):
        """Height above the start, from NED down (m), or nan if no position yet."""
        pv = self.state["pv"]
        return -pv.position.down_m if pv is not None else math.nan

    async def hold_thrust(self, thrust, seconds, until=None, period=0.05):
        """Send AttitudeRate(0,0,0,thrust) every period for seconds (or until until())."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            await self.be.offboard.set_attitude_rate(self.be.AttitudeRate(0.0, 0.0, 0.0, thrust))
            if until is not None and until():
                return True
            await asyncio.sleep(period)
        return False

    async def run(self):
        a, be = self.args, self.be

        step = "connect"
        log(f"[{step}] {be.name} {be.version}: connecting to {a.url}")
        if not await be.connect(a.url, a.connect_timeout):
            raise StepFailed(step, f"no autopilot connected on {a.url} within {a.connect_timeout:.0f}s")
        log(f"[{step}] OK autopilot connected")
        self.start_telemetry()

        step = "ready"
        end = time.monotonic() + a.ready_timeout
        while True:
            h, pv = self.state["health"], self.state["pv"]
            if h is not None and h.is_local_position_ok and pv is not None:
                break
            if time.monotonic() > end:
                raise StepFailed(step, f"no local position estimate after {a.ready_timeout:.0f}s (health={h})")
            await asyncio.sleep(0.1)
        log(f"[{step}] OK local position ok, up={self.up():.2f} m, mode={self.mode()}, "
            f"armed={self.state['armed']}, in_air={self.state['in_air']}")

        step = "arm"
        # Start MAVSDK's 20 Hz setpoint stream (zero rates, zero thrust) before arming: PX4
        # ignores it outside OFFBOARD, but if a previous client left PX4 in OFFBOARD mode,
        # arming is denied ("Resolve system health failures first") without a live stream.
        await be.offboard.set_attitude_rate(be.AttitudeRate(0.0, 0.0, 0.0, 0.0))
        end = time.monotonic() + a.arm_timeout
        tries = 0
        while True:
            tries += 1
            try:
                await be.action.arm()
                break
            except be.errors as e:
                if time.monotonic() > end:
                    raise StepFailed(step, f"arm refused for {a.arm_timeout:.0f}s ({tries} tries): {e}")
                await asyncio.sleep(1.0)
        log(f"[{step}] OK armed (after {tries} tr{'y' if tries == 1 else 'ies'})")

        step = "offboard"
        z0 = self.up()  # on the ground, before any climb thrust
        # MAVSDK refuses offboard.start() unless a setpoint was set first.
        await be.offboard.set_attitude_rate(be.AttitudeRate(0.0, 0.0, 0.0, a.climb_thrust))
        t = time.monotonic()  # climb time counts from here: PX4 may switch before the ack
        try:
            await be.offboard.start()
        except be.errors as e:
            raise StepFailed(step, f"offboard.start() failed: {e}")
        while self.mode() != "OFFBOARD":
            if time.monotonic() - t > 3.0:
                raise StepFailed(step, f"offboard.start() returned but flight mode is {self.mode()}")
            await self.hold_thrust(a.climb_thrust, 0.05)
        log(f"[{step}] OK offboard started with attitude-rate setpoints, mode={self.mode()}, "
            f"up={self.up():.2f} m (start {z0:.2f} m)")

        step = "climb"
        await self.hold_thrust(a.climb_thrust, a.climb_time - (time.monotonic() - t))
        rise = self.up() - z0
        log(f"[{step}] thrust {a.climb_thrust} for {time.monotonic() - t:.2f}s: up={self.up():.2f} m "
            f"(rise {rise:.2f} m, v_down={self.state['pv'].velocity.down_m_s:.2f} m/s)")
        if not rise >= a.min_rise:
            raise StepFailed(step, f"rose {rise:.2f} m < {a.min_rise} m after {a.climb_time}s at thrust {a.climb_thrust}")
        if not self.state["in_air"]:
            log(f"[{step}] note: PX4 in_air still {self.state['in_air']}")
        log(f"[{step}] OK rose {rise:.2f} m")

        step = "descend"
        peak = [self.up()]

        def lower():
            peak[0] = max(peak[0], self.up())
            return self.up() <= peak[0] - a.min_drop

        t = time.monotonic()
        if not await self.hold_thrust(a.descend_thrust, a.descend_timeout, until=lower):
            raise StepFailed(step, f"not {a.min_drop} m below peak {peak[0]:.2f} m after {a.descend_timeout}s "
                                   f"at thrust {a.descend_thrust} (up={self.up():.2f} m)")
        log(f"[{step}] OK thrust {a.descend_thrust}: peak {peak[0]:.2f} m -> {self.up():.2f} m "
            f"in {time.monotonic() - t:.2f}s")

        step = "land"
        try:
            await be.offboard.stop()
            t = time.monotonic()
            while self.mode() == "OFFBOARD" and time.monotonic() - t < 1.0:
                await asyncio.sleep(0.05)  # let the flight-mode telemetry catch up
            log(f"[{step}] offboard stopped, mode={self.mode()}")
            await be.action.land()
        except be.errors as e:
            raise StepFailed(step, f"offboard.stop()/action.land() failed: {e}")
        log(f"[{step}] action.land() accepted at up={self.up():.2f} m")
        t = time.monotonic()
        end = t + a.land_timeout
        seen_in_air = False
        while True:
            seen_in_air |= bool(self.state["in_air"])
            if self.state["in_air"] is False and self.state["armed"] is False:
                break
            if time.monotonic() > end:
                raise StepFailed(step, f"after {a.land_timeout:.0f}s: in_air={self.state['in_air']} "
                                       f"armed={self.state['armed']} up={self.up():.2f} m")
            await asyncio.sleep(0.1)
        log(f"[{step}] OK landed and disarmed {time.monotonic() - t:.1f}s after land() "
            f"(up={self.up():.2f} m, in_air seen during flight: {seen_in_air})")

    async def emergency_land(self):
        """Best effort after a failure: leave offboard and land, never blocking long."""
        for coro in (self.be.offboard.stop, self.be.action.land):
            try:
                await asyncio.wait_for(coro(), 3.0)
            except Exception:
                pass


async def main(args):
    be = make_backend()
    try:
        return await fly(be, args)
    finally:
        try:
            be.close()
        except Exception:
            pass


async def fly(be, args):
    flight = Flight(be, args)
    try:
        await asyncio.wait_for(flight.run(), args.timeout - (time.monotonic() - T0))
        log("PASS: connect, ready, arm, offboard, climb, descend, land all OK")
        return 0
    except StepFailed as e:
        log(f"FAIL [{e.step}] {e.reason}")
    except asyncio.TimeoutError:
        log(f"FAIL [timeout] total timeout of {args.timeout:.0f}s reached")
    except Exception as e:  # anything unexpected still names itself and fails
        log(f"FAIL [error] {type(e).__name__}: {e}")
    if flight.state["armed"]:
        log("vehicle still armed: trying offboard.stop() + action.land()")
        await flight.emergency_land()
    return 1


def parse_args():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("url_pos", nargs="?", metavar="URL", help="connection URL (same as --url)")
    p.add_argument("--url", default="udp://:14540",
                   help="MAVLink connection URL (default udp://:14540, used as udpin://0.0.0.0:14540)")
    p.add_argument("--timeout", type=float, default=90.0, help="total timeout, s (default 90)")
    p.add_argument("--connect-timeout", type=float, default=20.0)
    p.add_argument("--ready-timeout", type=float, default=40.0)
    p.add_argument("--arm-timeout", type=float, default=30.0)
    p.add_argument("--climb-thrust", type=float, default=0.25)
    p.add_argument("--climb-time", type=float, default=1.5)
    p.add_argument("--min-rise", type=float, default=0.5)
    p.add_argument("--descend-thrust", type=float, default=0.15)
    p.add_argument("--descend-timeout", type=float, default=8.0)
    p.add_argument("--min-drop", type=float, default=0.3)
    p.add_argument("--land-timeout", type=float, default=30.0)
    a = p.parse_args()
    a.url = normalize_url(a.url_pos or a.url)
    return a


if __name__ == "__main__":
    args = parse_args()
    # Not asyncio.run(): its shutdown waits for executor threads, which could block on a
    # MAVSDK call that never returns; the verdict is final once main() returns.
    loop = asyncio.new_event_loop()
    try:
        rc = loop.run_until_complete(main(args))
    except KeyboardInterrupt:
        rc = 130
    sys.stdout.flush()
    sys.stderr.flush()
    # MAVSDK keeps non-daemon threads (and, for gRPC, a mavsdk_server child): exit hard so
    # the script can never hang after its verdict.
    os._exit(rc)
