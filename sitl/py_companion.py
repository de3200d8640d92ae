#!/usr/bin/env python3
"""Minimal pymavlink companion for the metafly MAVLink contract (version 1).

It is the reference Python peer for tests and for the latency benchmark: a
plain, straightforward pymavlink (mavutil) program, with no tricks to make it
faster or slower.  It waits for the vehicle's first state, requests OFFBOARD
and arms, answers every state (ATTITUDE + LOCAL_POSITION_NED with the same
time_boot_ms) with one HIL_ACTUATOR_CONTROLS from a simple PD hover/steer law
that assumes the nominal vehicle (1 kg, 10 N per motor at u = 1, g = 10 m/s^2),
re-arms between episodes, and re-requests OFFBOARD after a fallback.

stdout: exactly one JSON line at exit (see docs/mavlink.md); logs on stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")  # speak MAVLink 2 (frames of both versions are accepted)
from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("common")
mavlink = mavutil.mavlink

LOG = logging.getLogger("py_companion")

MODE_OFFBOARD = 1
COMPANION_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
POSITION_ONLY_MASK = 0b1101_1111_1000  # ignore velocity, acceleration, yaw, yaw rate
G = 10.0


def pd_law(x: float, z: float, vx: float, vz: float, pitch: float, q: float,
           target: tuple) -> tuple:
    """Normalised thrust (u_rear, u_front) in [0, 1] flying towards target (x, z) [m].

    Position PD via a clipped velocity setpoint, acceleration -> pitch
    setpoint and collective, pitch PD -> differential.  Nominal model only.
    """
    h, vh = -z, -vz
    vx_sp = max(-2.0, min(2.0, 1.0 * (target[0] - x)))
    vh_sp = max(-1.5, min(1.5, 1.0 * (-target[1] - h)))
    ax = max(-4.0, min(4.0, 2.5 * (vx_sp - vx)))
    ah = max(-4.0, min(4.0, 2.5 * (vh_sp - vh)))
    pitch_sp = max(-0.5, min(0.5, math.atan2(-ax, G + ah)))
    collective = (G + ah) / max(math.cos(pitch), 0.5) / 20.0  # per motor, u = 1 is 10 N
    diff = 0.15 * (120.0 * (pitch_sp - pitch) - 18.0 * q) / (0.4 * 20.0)
    u1 = max(0.0, min(1.0, collective - diff))
    u2 = max(0.0, min(1.0, collective + diff))
    return u1, u2


def percentile(sorted_vals, p: float):
    """Nearest-rank percentile of an already sorted list."""
    if not sorted_vals:
        return None
    i = min(len(sorted_vals) - 1, max(0, int(math.ceil(p / 100.0 * len(sorted_vals))) - 1))
    return sorted_vals[i]


def parse_args(argv=None):
    ap = argparse.ArgumentParser(
        prog="py_companion.py",
        description="Minimal pymavlink companion (metafly MAVLink contract v1). "
                    "stdout: one JSON line at exit; logs on stderr.")
    ap.add_argument("--connect", default="udpin:0.0.0.0:14540",
                    help="pymavlink connection string (default %(default)s)")
    ap.add_argument("--sysid", type=int, default=1,
                    help="our system id (default 1 = the vehicle's, as the contract says)")
    ap.add_argument("--vehicle-sysid", type=int, default=1, help="vehicle system id (default 1)")
    ap.add_argument("--episodes", type=int, default=1,
                    help="arm for N episodes, then exit 0 (0 = forever; default 1)")
    ap.add_argument("--target", default=None, metavar="X,Z",
                    help="send this target (x north, z down [m]) instead of following the vehicle's")
    ap.add_argument("--lockstep", action="store_true", help="set the LOCKSTEP flag in HIL_ACTUATOR_CONTROLS")
    ap.add_argument("--latency-samples", type=int, default=0, metavar="N",
                    help="measure N state->setpoint latencies, print p50/p99 [us] and exit")
    ap.add_argument("--timeout", type=float, default=10.0,
                    help="exit 1 when no state came for this long [s] (default 10)")
    ap.add_argument("--duration", type=float, default=0.0, help="exit 0 after this long [s] (0 = no limit)")
    ap.add_argument("-v", "--verbose", action="store_true")
    a = ap.parse_args(argv)
    if a.target is not None:
        try:
            x, z = (float(v) for v in a.target.split(","))
        except ValueError:
            ap.error("--target wants X,Z, got %r" % a.target)
        if not (0 < x < 8 and 0 < -z < 8):
            ap.error("--target %s is outside the flight box (0 < x < 8, -8 < z < 0)" % a.target)
        a.target = (x, z)
    return a


class Companion:
    def __init__(self, a):
        self.a = a
        self.conn = mavutil.mavlink_connection(a.connect, source_system=a.sysid,
                                               source_component=COMPANION_COMPID)
        self.t_rx_ns = 0
        orig_recv = self.conn.recv

        def stamped_recv(n=None):
            # Latency starts when the datagram leaves the socket, before pymavlink parses it.
            data = orig_recv(n)
            if data:
                self.t_rx_ns = time.perf_counter_ns()
            return data

        self.conn.recv = stamped_recv
        self.armed = False
        self.mode = None
        self.heard_heartbeat = False
        self.att = None  # (time_boot_ms, pitch, q)
        self.target = a.target
        self.vehicle_target = None
        self.first_state = False
        self.last_state_t = None
        self.episodes_done = 0
        self.states = 0
        self.setpoints = 0
        self.commands = 0
        self.parse_errors = 0
        self.samples = []
        self.next_hb = 0.0
        self.next_cmd = 0.0
        self.next_target = 0.0

    # -- receiving --

    def handle(self, m, now: float) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            self.parse_errors += 1
            return
        if m.get_srcSystem() != self.a.vehicle_sysid or m.get_srcComponent() == COMPANION_COMPID:
            return
        if t == "HEARTBEAT":
            if m.type in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
                return
            armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.armed and not armed:  # an episode ended (or someone disarmed it)
                self.episodes_done += 1
                LOG.info("vehicle disarmed: %d episode(s) done", self.episodes_done)
            if armed != self.armed or m.custom_mode != self.mode:
                LOG.info("vehicle %s, mode %d", "armed" if armed else "disarmed", m.custom_mode)
            self.armed, self.mode = armed, m.custom_mode
            self.heard_heartbeat = True
        elif t == "ATTITUDE":
            self.att = (m.time_boot_ms, m.pitch, m.pitchspeed)
        elif t == "LOCAL_POSITION_NED":
            if self.att is not None and self.att[0] == m.time_boot_ms:
                self.answer(m)
                self.first_state = True
                self.last_state_t = now
        elif t == "POSITION_TARGET_LOCAL_NED":
            self.vehicle_target = (m.x, m.z)
        elif t == "STATUSTEXT":
            LOG.info("vehicle: %s", m.text)
        elif t == "COMMAND_ACK":
            LOG.debug("ack %d -> %d", m.command, m.result)

    def answer(self, lpn) -> None:
        tgt = self.target or self.vehicle_target or (lpn.x, lpn.z)
        u1, u2 = pd_law(lpn.x, lpn.z, lpn.vx, lpn.vz, self.att[1], self.att[2], tgt)
        self.conn.mav.hil_actuator_controls_send(
            1000 * lpn.time_boot_ms, [u1, u2] + [0.0] * 14,
            mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0, 1 if self.a.lockstep else 0)
        if self.a.latency_samples:
            self.samples.append((time.perf_counter_ns() - self.t_rx_ns) / 1000.0)
        self.states += 1
        self.setpoints += 1

    # -- sending on timers --

    def command(self, cmd: int, p1: float, p2: float = 0.0) -> None:
        self.conn.mav.command_long_send(self.a.vehicle_sysid, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
        self.commands += 1

    def timers(self, now: float) -> None:
        if now >= self.next_hb:
            self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                         0, 0, mavlink.MAV_STATE_ACTIVE)
            self.next_hb = now + 1.0
        if not self.first_state or not self.heard_heartbeat:
            return  # no command before the first state
        if self.last_state_t is not None and now - self.last_state_t > 0.1:
            return  # stale link: let the vehicle's failsafe act
        want = self.a.episodes == 0 or self.episodes_done < self.a.episodes
        if want and now >= self.next_cmd and (not self.armed or self.mode != MODE_OFFBOARD):
            if self.mode != MODE_OFFBOARD:
                self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                             MODE_OFFBOARD)
            if not self.armed:
                self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            self.next_cmd = now + 0.5
        if self.target is not None and now >= self.next_target and (
                self.vehicle_target is None
                or max(abs(a - b) for a, b in zip(self.vehicle_target, self.target)) > 1e-4):  # float32 on the wire
            self.conn.mav.set_position_target_local_ned_send(
                0, self.a.vehicle_sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK,
                self.target[0], 0, self.target[1], 0, 0, 0, 0, 0, 0, 0, 0)
            self.next_target = now + 1.0

    # -- the loop --

    def run(self) -> int:
        start = time.monotonic()
        while True:
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.01)
            except Exception as e:  # pymavlink may raise on hostile bytes
                self.parse_errors += 1
                LOG.debug("receive error: %s", e)
                m = None
            now = time.monotonic()
            if m is not None:
                self.handle(m, now)
            self.timers(now)
            if self.a.latency_samples and len(self.samples) >= self.a.latency_samples:
                return self.finish(0)
            if self.a.episodes and self.episodes_done >= self.a.episodes:
                return self.finish(0)
            if self.a.duration and now - start >= self.a.duration:
                return self.finish(0)
            last = self.last_state_t if self.last_state_t is not None else start
            if now - last > self.a.timeout:
                LOG.error("no state from vehicle %d for %.1f s", self.a.vehicle_sysid, now - last)
                return self.finish(1)

    def finish(self, code: int) -> int:
        out = {"episodes": self.episodes_done, "states": self.states, "setpoints": self.setpoints,
               "commands": self.commands, "parse_errors": self.parse_errors}
        if self.a.latency_samples:
            s = sorted(self.samples)
            out.update({"samples": len(s), "p50_us": percentile(s, 50), "p99_us": percentile(s, 99),
                        "mean_us": sum(s) / len(s) if s else None, "max_us": s[-1] if s else None})
        sys.stdout.write(json.dumps(out) + "\n")
        sys.stdout.flush()
        return code


def main(argv=None) -> int:
    a = parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s companion %(levelname)s %(message)s")
    c = Companion(a)
    try:
        return c.run()
    except KeyboardInterrupt:
        c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        return c.finish(130)


if __name__ == "__main__":
    sys.exit(main())
