#!/usr/bin/env python3
"""Independent planar vehicle simulator speaking the metafly MAVLink contract (version 1).

It is the *vehicle* side of docs/mavlink.md: a single rigid body in the
North-Down plane of a local NED frame with two motors, flown either by a
companion (OFFBOARD, HIL_ACTUATOR_CONTROLS) or by its own cascaded controller
(AUTO).  The physics is deliberately its own model (one rigid body, RK4), not
a port of drone2d's three-body solver, so that flying metafly against it is an
independent check of the contract and of the policy's robustness.

Layout (pure core, thin I/O edge):

* ``Params`` / ``Body`` / ``physics_step`` - the rigid-body model in SI units;
* ``env_reward`` - the drone2d shaped reward and failure test, computed from
  the state converted to env units (1 m = 100 px, y up);
* ``AutoController`` - the vehicle's own position -> attitude controller;
* ``Vehicle`` - the contract's state machine; fed decoded messages and the
  wall-clock time, it returns the messages to send (no sockets, no clock);
* ``UdpLink`` + ``main`` - the UDP transport and the event loop.

stdout carries exactly one JSON object per finished episode and nothing else;
all logging goes to stderr.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import random
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, List, Optional, Tuple

from pymavlink.dialects.v20 import common as mavlink

LOG = logging.getLogger("pymavlink_sim")

# --- contract constants -----------------------------------------------------

CONTRACT_VERSION = 1
RATE_HZ = 60
DT = 1.0 / RATE_HZ
G = 10.0  # [m/s^2]
ARM = 0.4  # motor distance from the centre of mass along body x [m]
MAX_THRUST_N = 10.0  # one motor at u = 1, before motor gain [N]
BOX_M = 8.0  # flight box side [m]: 0 < x < 8, 0 < h < 8
PX_PER_M = 100.0
BOX_PX = BOX_M * PX_PER_M

MODE_IDLE = 0
MODE_OFFBOARD = 1
MODE_AUTO = 2
MODE_NAMES = {MODE_IDLE: "IDLE", MODE_OFFBOARD: "OFFBOARD", MODE_AUTO: "AUTO"}

FALLBACK_S = 0.5  # OFFBOARD -> AUTO after this long without valid controls [s]
RESEND_S = 0.1  # lockstep: re-send an unanswered state after this long [s]
LOCKSTEP_TOL_US = 1e6 * DT / 2  # an answer matches within half a step [us]

# Position-only type mask: ignore velocity, acceleration, yaw and yaw rate.
POSITION_ONLY_MASK = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)

# drone2d's random draws (in env px and radians), kept so that --seed gives
# the env's own first episode: start square, start angle, target square,
# then the throw (angle, force, rotation).
START_PX = (200.0, 600.0)
START_ANGLE = (-math.pi / 4, math.pi / 4)
TARGET_PX = (50.0, 750.0)
THROW_FORCE_MAX = 25000.0  # env force units (1000 = 10 N), applied for one step
THROW_ROT_MAX = 3000.0  # env rho: a pure torque of -80*rho env units


def time_boot_ms(k: int) -> int:
    """time_boot_ms of state number k (one state per 1/60 s of vehicle time)."""
    return int(round(k * 1000.0 / RATE_HZ)) & 0xFFFFFFFF


# --- physics ------------------------------------------------------------------


@dataclass
class Params:
    """Vehicle and world parameters, SI units."""

    mass: float = 1.0  # [kg]
    inertia: float = 0.15  # about the centre of mass [kg m^2]
    motor_gain: Tuple[float, float] = (1.0, 1.0)  # rear, front thrust multipliers
    wind: Tuple[float, float] = (0.0, 0.0)  # constant force, north and down [N]
    motor_lag: float = 0.0  # first-order motor time constant [s]; 0 = none
    substeps: int = 4  # RK4 sub-steps per 1/60 s physics step


@dataclass
class Body:
    """Planar rigid-body state in local NED: x north, z down [m], pitch nose-up [rad]."""

    x: float = 4.0
    z: float = -4.0
    vx: float = 0.0
    vz: float = 0.0
    pitch: float = 0.0
    q: float = 0.0  # pitch rate [rad/s]
    f_rear: float = 0.0  # current motor thrusts [N] (differ from commands with motor lag)
    f_front: float = 0.0

    def copy(self) -> "Body":
        return Body(**self.__dict__)

    @property
    def h(self) -> float:
        return -self.z


def _deriv(s, p: Params, cmd: Tuple[float, float], ext: Tuple[float, float, float]):
    """Time derivative of (x, z, vx, vz, pitch, q, f_rear, f_front).

    Thrust acts along body "up"; pitching nose-up (pitch > 0) tilts it south,
    so it accelerates the body towards -x.  ext = extra north force, extra
    down force [N] and torque [N m] (the initial throw).
    """
    x, z, vx, vz, th, q, f1, f2 = s
    if p.motor_lag > 0.0:
        d1 = (cmd[0] - f1) / p.motor_lag
        d2 = (cmd[1] - f2) / p.motor_lag
    else:
        f1, f2 = cmd
        d1 = d2 = 0.0
    thrust = f1 + f2
    ax = (-thrust * math.sin(th) + p.wind[0] + ext[0]) / p.mass
    az = (-thrust * math.cos(th) + p.wind[1] + ext[1]) / p.mass + G
    dq = (ARM * (f2 - f1) + ext[2]) / p.inertia
    return (vx, vz, ax, az, q, dq, d1, d2)


def physics_step(
    b: Body, u: Tuple[float, float], p: Params, ext: Tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> Body:
    """Advances the body by one 1/60 s step with normalised thrust u = (rear, front) held."""
    cmd = (MAX_THRUST_N * p.motor_gain[0] * u[0], MAX_THRUST_N * p.motor_gain[1] * u[1])
    s = (b.x, b.z, b.vx, b.vz, b.pitch, b.q, b.f_rear, b.f_front)
    h = DT / p.substeps
    for _ in range(p.substeps):
        k1 = _deriv(s, p, cmd, ext)
        k2 = _deriv(tuple(a + 0.5 * h * d for a, d in zip(s, k1)), p, cmd, ext)
        k3 = _deriv(tuple(a + 0.5 * h * d for a, d in zip(s, k2)), p, cmd, ext)
        k4 = _deriv(tuple(a + h * d for a, d in zip(s, k3)), p, cmd, ext)
        s = tuple(a + h / 6.0 * (d1 + 2 * d2 + 2 * d3 + d4) for a, d1, d2, d3, d4 in zip(s, k1, k2, k3, k4))
    x, z, vx, vz, th, q, f1, f2 = s
    if p.motor_lag <= 0.0:
        f1, f2 = cmd
    return Body(x, z, vx, vz, th, q, f1, f2)


# --- drone2d reward, from the state in env units -----------------------------


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def _target_term(p: float, t: float, size: float) -> float:
    # The env's two-division form (kept so that values compare closely).
    if p < t:
        return _clip(p / t - 1.0, -1.0, 0.0)
    return _clip((-p) / (t - size) + t / (t - size), 0.0, 1.0)


def env_reward(b: Body, target: Tuple[float, float]) -> Tuple[float, Optional[str]]:
    """drone2d reward of a state (SI, NED) for target (x, z) [m], and the end reason if it failed.

    Converts to env units (env_x = 100 x, env_y = -100 z), builds o3, o4, o5,
    o6 and o7 as drone2d does and returns 1/(|o4|+0.1) + 1/(|o5|+0.1), or -10
    with reason "crash" (|pitch| >= pi/2 or the ground) or "out_of_box" (a
    side wall or the ceiling).
    """
    ex, ey = b.x * PX_PER_M, -b.z * PX_PER_M
    tx, ty = target[0] * PX_PER_M, -target[1] * PX_PER_M
    vals = (ex, ey, b.pitch, b.vx, b.vz, b.q)
    if not all(math.isfinite(v) for v in vals):
        return -10.0, "crash"
    o3 = _clip(b.pitch / (math.pi / 2), -1.0, 1.0)
    o6 = _clip(ex / (BOX_PX / 2) - 1.0, -1.0, 1.0)
    o7 = _clip(ey / (BOX_PX / 2) - 1.0, -1.0, 1.0)
    if abs(o3) == 1.0 or o7 == -1.0:
        return -10.0, "crash"
    if abs(o6) == 1.0 or o7 == 1.0:
        return -10.0, "out_of_box"
    o4 = _target_term(ex, tx, BOX_PX)
    o5 = _target_term(ey, ty, BOX_PX)
    return 1.0 / (abs(o4) + 0.1) + 1.0 / (abs(o5) + 0.1), None


def target_ok(x: float, z: float) -> Optional[str]:
    """None if (x, z) [m] is a valid target, else why not."""
    if not (math.isfinite(x) and math.isfinite(z)):
        return "not finite"
    if not (0.0 < x < BOX_M and 0.0 < -z < BOX_M):
        return "outside box"
    return None


# --- the vehicle's own controller (AUTO) ---------------------------------------


class AutoController:
    """Cascaded position -> velocity -> attitude controller that knows the vehicle's parameters.

    Outer loop: a saturated position error gives a velocity setpoint
    (vmax·tanh), the velocity error an acceleration setpoint.  When the
    vehicle moves towards a wall, the floor or the ceiling faster than it can
    brake comfortably, the braking acceleration that axis needs takes
    priority over the other axis within the thrust budget.  The force vector
    (with gravity and the known wind) gives the pitch setpoint and the
    collective thrust.  Attitude: a square-root rate profile (no overshoot
    when the motors saturate) and a rate loop give the torque; allocation
    keeps the torque when a motor saturates.  Smooth by design: it provides
    the demonstrations that on-site adaptation imitates.
    """

    KP_POS = 1.6  # position error -> velocity setpoint [1/s]
    VMAX_X = 3.0  # [m/s]
    VMAX_Z = 2.5  # [m/s]
    KV = 4.0  # velocity error -> acceleration setpoint [1/s]
    AMAX_X = 8.0  # [m/s^2]
    AMAX_UP = 7.0  # [m/s^2]
    AMAX_DOWN = 6.0  # [m/s^2]
    BRAKE_EASY = 3.0  # braking below this needs no priority [m/s^2]
    MARGIN = 0.4  # braking plans to stop this far from a boundary [m]
    PITCH_MAX = 0.9  # [rad]
    K_ANGLE = 7.5  # pitch error -> pitch-rate setpoint [1/s] (lowered for slow motors)
    K_RATE = 20.0  # pitch-rate error -> angular acceleration [1/s] (likewise)
    ALPHA_USE = 0.5  # fraction of the largest angular acceleration the rate profile plans with

    def __init__(self, p: Params):
        self.p = p
        # A motor lag adds phase lag to the attitude loop: slow it down to stay well damped.
        lag = max(p.motor_lag, 1e-9)
        self.k_angle = min(self.K_ANGLE, 0.25 / lag)
        self.k_rate = min(self.K_RATE, 0.6 / lag)

    @classmethod
    def _emergency(cls, need: float) -> float:
        if need > 0.0:
            return max(0.0, 2.0 * need - cls.BRAKE_EASY)
        if need < 0.0:
            return min(0.0, 2.0 * need + cls.BRAKE_EASY)
        return 0.0

    @classmethod
    def _braking(cls, pos: float, vel: float, lo: float, hi: float) -> float:
        """Acceleration [m/s^2] needed to stop before the boundary being approached (signed), or 0."""
        if vel < 0.0:
            return vel * vel / (2.0 * max(pos - lo - cls.MARGIN, 0.05))
        if vel > 0.0:
            return -vel * vel / (2.0 * max(hi - pos - cls.MARGIN, 0.05))
        return 0.0

    def control(self, b: Body, target: Tuple[float, float]) -> Tuple[float, float]:
        p = self.p
        h, vh = -b.z, -b.vz
        ex = target[0] - b.x
        eh = -target[1] - h
        vx_sp = self.VMAX_X * math.tanh(self.KP_POS * ex / self.VMAX_X)
        vh_sp = self.VMAX_Z * math.tanh(self.KP_POS * eh / self.VMAX_Z)
        ax = _clip(self.KV * (vx_sp - b.vx), -self.AMAX_X, self.AMAX_X)
        ah = _clip(self.KV * (vh_sp - vh), -self.AMAX_DOWN, self.AMAX_UP)
        # Emergency braking: none while braking is gentle, at least the need once it
        # exceeds BRAKE_EASY, continuous in between.
        ax_e = self._emergency(self._braking(b.x, b.vx, 0.0, BOX_M))
        ah_e = self._emergency(self._braking(h, vh, 0.0, BOX_M))
        ax = max(ax, ax_e) if ax_e > 0 else min(ax, ax_e) if ax_e < 0 else ax
        ah = max(ah, ah_e) if ah_e > 0 else min(ah, ah_e) if ah_e < 0 else ah
        # Force the thrust must provide, as (north, up) components [N], filled into the
        # thrust budget in priority order: gravity, wind and vertical emergency; horizontal
        # emergency; vertical tracking; horizontal tracking.
        fmax = 0.95 * MAX_THRUST_N * (p.motor_gain[0] + p.motor_gain[1])
        fmin = 0.1 * p.mass * G
        f_up = _clip(p.mass * (G + ah_e) + p.wind[1], fmin, fmax)
        room = math.sqrt(max(fmax * fmax - f_up * f_up, 0.0))
        f_n = _clip(p.mass * ax_e - p.wind[0], -room, room)
        f_up = _clip(p.mass * (G + ah) + p.wind[1], fmin, max(fmin, math.sqrt(max(fmax * fmax - f_n * f_n, 0.0))))
        room = math.sqrt(max(fmax * fmax - f_up * f_up, 0.0))
        f_n = _clip(p.mass * ax - p.wind[0], -room, room)
        pitch_sp = _clip(math.atan2(-f_n, f_up), -self.PITCH_MAX, self.PITCH_MAX)
        thrust = -f_n * math.sin(b.pitch) + f_up * math.cos(b.pitch)
        alpha_max = ARM * MAX_THRUST_N * min(p.motor_gain) / p.inertia
        e = pitch_sp - b.pitch
        q_sp = math.copysign(min(self.k_angle * abs(e), math.sqrt(2.0 * self.ALPHA_USE * alpha_max * abs(e))), e)
        torque = p.inertia * self.k_rate * (q_sp - b.q)
        return allocate(thrust, torque, p)


def allocate(thrust: float, torque: float, p: Params) -> Tuple[float, float]:
    """Collective thrust [N] and pitch torque [N m] -> normalised (u_rear, u_front).

    Torque has priority: the differential is clipped to what the motors can
    give, then the collective is moved into the feasible range.
    """
    fmax1 = MAX_THRUST_N * p.motor_gain[0]
    fmax2 = MAX_THRUST_N * p.motor_gain[1]
    diff = _clip(torque / ARM, -fmax1, fmax2)  # f_front - f_rear
    lo = abs(diff)
    hi = min(2 * fmax1 + diff, 2 * fmax2 - diff)
    thrust = _clip(thrust, lo, max(lo, hi))
    f1 = 0.5 * (thrust - diff)
    f2 = 0.5 * (thrust + diff)
    u1 = _clip(f1 / fmax1, 0.0, 1.0) if fmax1 > 0 else 0.0
    u2 = _clip(f2 / fmax2, 0.0, 1.0) if fmax2 > 0 else 0.0
    return u1, u2


# --- the contract's state machine ----------------------------------------------


@dataclass
class Config:
    """Everything the vehicle state machine needs to know, beside the time."""

    params: Params = field(default_factory=Params)
    sysid: int = 1
    compid: int = mavlink.MAV_COMP_ID_AUTOPILOT1
    companion_sysid: Optional[int] = None  # None = same as sysid (the contract's default)
    lockstep: bool = False
    episodes: int = 0  # 0 = run forever
    seed: int = 0
    target: Optional[Tuple[float, float]] = None  # fixed target (x, z) [m]; None = random
    episode_steps: int = 500
    throw: bool = True
    fall_steps: int = 10
    auto_arm: Optional[int] = None  # arm itself into this mode when idle
    auto_arm_delay: float = 0.5  # [s]


@dataclass
class Counters:
    """Link and command statistics (cumulative since start)."""

    received: int = 0
    parse_errors: int = 0
    foreign: int = 0  # messages from other systems that are not addressed to us
    refused_controls: int = 0
    stale_controls: int = 0
    refused_targets: int = 0
    fallbacks: int = 0
    resends: int = 0
    bad_signatures: int = 0  # with --sign-key: frames refused as unsigned or wrongly signed


class Vehicle:
    """The vehicle side of the contract, without I/O.

    ``handle(msg, now)`` feeds one decoded message, ``poll(now)`` runs the
    timers; both return the messages to send, in order.  ``next_deadline()``
    says when ``poll`` wants to run next.  Finished episodes are appended to
    ``results`` (dicts, the stdout JSON format).  ``now`` is a wall-clock
    time in seconds (any monotonic origin).
    """

    def __init__(self, cfg: Config, now: float):
        self.cfg = cfg
        self.p = cfg.params
        self.rng = random.Random(cfg.seed)
        self.auto = AutoController(cfg.params)
        self.c = Counters()
        self.results: List[dict] = []
        self.finished = False
        self.k = 0  # number of the current state; time_boot_ms = time_boot_ms(k)
        self.armed = False
        self.mode = MODE_IDLE
        self.episode = 0
        self.in_episode = False
        self.phase = "idle"  # idle | throw | fall | flight
        self.fall_left = 0
        self.steps = 0
        self.ret = 0.0
        self.episode_wall_start = now
        self.throw_ext = (0.0, 0.0, 0.0)
        self.applied = (0.0, 0.0)  # commanded thrust applied during the last step
        self.offboard_since = now  # start of the current OFFBOARD period
        self.last_valid: Optional[Tuple[float, float]] = None
        self.last_valid_t = -math.inf
        self.target_override: Optional[Tuple[float, float]] = None
        self.body = Body()
        self.target = (4.0, -4.0)
        self.next_tick = now
        self.last_step_wall = now
        self.last_state_sent = now
        self.pending_answer: Optional[Tuple[int, Tuple[float, float]]] = None
        self.next_hb = now
        self.next_tgt = now
        self.idle_since = now
        self.companion_seen = False
        self.out: List = []
        self._reset_episode()
        self._statustext(mavlink.MAV_SEVERITY_INFO, "pymavlink_sim up, contract v%d%s" % (
            CONTRACT_VERSION, ", lockstep" if cfg.lockstep else ""))
        self._statustext(mavlink.MAV_SEVERITY_INFO, "next target %.2f,%.2f" % self.target)

    # -- public API --

    def next_deadline(self) -> float:
        d = min(self.next_hb, self.next_tgt)
        if self._clocked():
            if self.pending_answer is not None and self.pending_answer[0] == self.k:
                return -math.inf  # an answer is waiting: poll at once
            d = min(d, self.last_state_sent + RESEND_S)
        else:
            d = min(d, self._tick_due())
        if self.in_episode and self.mode == MODE_OFFBOARD:
            d = min(d, max(self.offboard_since, self.last_valid_t) + FALLBACK_S)
        if self.cfg.auto_arm is not None and not self.armed:
            d = min(d, self.idle_since + self.cfg.auto_arm_delay)
        return d

    def poll(self, now: float) -> List:
        if self.finished:
            return self._take()
        if now >= self.next_hb:
            self._heartbeat()
            self.next_hb = max(self.next_hb + 1.0, now + 0.5)
        if now >= self.next_tgt:
            self._position_target()
            self.next_tgt = max(self.next_tgt + 1.0, now + 0.5)
        if self.in_episode and self.mode == MODE_OFFBOARD:
            if now - max(self.offboard_since, self.last_valid_t) >= FALLBACK_S:
                self.c.fallbacks += 1
                self._set_mode(MODE_AUTO, now)
                self._statustext(mavlink.MAV_SEVERITY_WARNING,
                                 "OFFBOARD fallback to AUTO: no controls 0.5s")
        if self.cfg.auto_arm is not None and not self.armed and now >= self.idle_since + self.cfg.auto_arm_delay:
            self._set_mode(self.cfg.auto_arm, now)
            self._arm(True, now)
        if self._clocked():
            pend = self.pending_answer
            if pend is not None and pend[0] == self.k:
                # Answered before this state became clocked (e.g. AUTO -> OFFBOARD).
                self._accept_controls(pend[1], now)
                self._step(now)
            elif now - self.last_state_sent >= RESEND_S:
                self.c.resends += 1
                self._send_state(now)
        elif now >= self._tick_due():
            self._step(now)
            if not self.cfg.lockstep:
                self.next_tick += DT
                if now - self.next_tick > 0.25:  # far behind: re-anchor, no burst
                    self.next_tick = now + DT
        return self._take()

    def handle(self, msg, now: float) -> List:
        """Processes one decoded MAVLink message received at wall time ``now``."""
        if self.finished:
            return []
        self.c.received += 1
        t = msg.get_type()
        src = msg.get_srcSystem()
        if src == self.cfg.sysid and msg.get_srcComponent() == self.cfg.compid:
            return self._take()  # our own echo
        companion = self.cfg.companion_sysid if self.cfg.companion_sysid is not None else self.cfg.sysid
        if t == "HIL_ACTUATOR_CONTROLS":
            if src != companion:
                self.c.foreign += 1
            else:
                self._on_controls(msg, now)
        elif t == "COMMAND_LONG":
            if msg.target_system in (0, self.cfg.sysid):
                self._on_command(msg, now)
            else:
                self.c.foreign += 1
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system in (0, self.cfg.sysid):
                self._on_target(msg)
            else:
                self.c.foreign += 1
        elif t == "HEARTBEAT":
            if src == companion and not self.companion_seen:
                self.companion_seen = True
                LOG.info("companion heartbeat from %d:%d", src, msg.get_srcComponent())
        elif t == "BAD_DATA":
            self.c.received -= 1
            if "signature" in str(getattr(msg, "reason", "")).lower():
                self.c.bad_signatures += 1
            else:
                self.c.parse_errors += 1
        return self._take()

    # -- message handlers --

    def _on_controls(self, msg, now: float) -> None:
        try:
            u = (float(msg.controls[0]), float(msg.controls[1]))
        except (TypeError, ValueError, IndexError):
            self.c.refused_controls += 1
            return
        if not all(math.isfinite(v) and 0.0 <= v <= 1.0 for v in u):
            self.c.refused_controls += 1
            return
        matches = abs(int(msg.time_usec) - 1000 * time_boot_ms(self.k)) <= LOCKSTEP_TOL_US
        if matches:
            self.pending_answer = (self.k, u)
        if self._clocked():
            if not matches:
                self.c.stale_controls += 1
                return
            self._accept_controls(u, now)
            self._step(now)
        else:
            self._accept_controls(u, now)

    def _accept_controls(self, u: Tuple[float, float], now: float) -> None:
        if self.in_episode and self.mode == MODE_OFFBOARD:
            self.last_valid = u
            self.last_valid_t = now

    def _on_command(self, msg, now: float) -> None:
        cmd = msg.command
        result = mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 == 1.0:
                self._arm(True, now)
            elif msg.param1 == 0.0:
                self._arm(False, now)
            else:
                result = mavlink.MAV_RESULT_DENIED
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            p1, p2 = msg.param1, msg.param2
            if (math.isfinite(p1) and math.isfinite(p2) and int(p1) == p1 and int(p1) & 1
                    and p2 in (MODE_IDLE, MODE_OFFBOARD, MODE_AUTO)):
                self._set_mode(int(p2), now)
            else:
                result = mavlink.MAV_RESULT_DENIED
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self.out.append(mavlink.MAVLink_command_ack_message(
            cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_target(self, msg) -> None:
        why = None
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            why = "frame not LOCAL_NED"
        elif msg.type_mask & (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE):
            why = "x or z ignored"
        else:
            why = target_ok(msg.x, msg.z)
        if why is not None:
            self.c.refused_targets += 1
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "target refused: %s" % why)
            return
        tgt = (float(msg.x), float(msg.z))
        self.target_override = tgt
        if tgt != self.target:
            self.target = tgt
            self._position_target()
            self._statustext(mavlink.MAV_SEVERITY_INFO, "target set %.2f,%.2f" % tgt)

    # -- state changes --

    def _arm(self, arm: bool, now: float) -> None:
        if arm == self.armed:
            return
        self.armed = arm
        if arm:
            if self.mode == MODE_IDLE:
                self.mode = MODE_AUTO
            if not self.in_episode:
                self._start_episode(now)
        else:
            self.idle_since = now
        self._heartbeat()

    def _set_mode(self, mode: int, now: float) -> None:
        if mode == self.mode:
            return
        self.mode = mode
        if mode == MODE_OFFBOARD:
            self.offboard_since = now
            self.last_valid = None
            self.last_valid_t = -math.inf
        self._heartbeat()

    def _start_episode(self, now: float) -> None:
        self.in_episode = True
        self.steps = 0
        self.ret = 0.0
        self.episode_wall_start = now
        self.offboard_since = max(self.offboard_since, now)
        self.last_valid = None
        self.last_valid_t = -math.inf
        if self.cfg.throw:
            phi = self.rng.random() * 2.0 * math.pi
            force = self.rng.uniform(0.0, THROW_FORCE_MAX)
            rho = self.rng.uniform(-THROW_ROT_MAX, THROW_ROT_MAX)
            # env force units -> N; env y is up, NED z is down; torque -80 rho px*force -> N m.
            self.throw_ext = (math.cos(phi) * force / 100.0, -math.sin(phi) * force / 100.0,
                              -80.0 * rho / 1e4)
            self.phase = "throw"
        else:
            self.phase = "fall" if self.cfg.fall_steps > 0 else "flight"
        self.fall_left = self.cfg.fall_steps
        self._statustext(mavlink.MAV_SEVERITY_INFO, "episode %d start" % self.episode)
        LOG.info("episode %d start, target %.2f,%.2f", self.episode, *self.target)

    def _reset_episode(self) -> None:
        r = self.rng
        x0, y0 = r.uniform(*START_PX), r.uniform(*START_PX)
        th0 = r.uniform(*START_ANGLE)
        tx, ty = r.uniform(*TARGET_PX), r.uniform(*TARGET_PX)
        self.body = Body(x=x0 / PX_PER_M, z=-y0 / PX_PER_M, pitch=th0)
        if self.target_override is not None:
            self.target = self.target_override
        elif self.cfg.target is not None:
            self.target = self.cfg.target
        else:
            self.target = (tx / PX_PER_M, -ty / PX_PER_M)
        self.phase = "idle"

    def _end_episode(self, reason: str, now: float) -> None:
        d = math.hypot(self.body.x - self.target[0], self.body.z - self.target[1])
        c = self.c
        res = {
            "episode": self.episode,
            "reason": reason,
            "steps": self.steps,
            "final_distance_m": d,
            "return": self.ret,
            "target_m": [self.target[0], self.target[1]],
            "final_m": [self.body.x, self.body.z],
            "wall_s": now - self.episode_wall_start,
            "refused_controls": c.refused_controls,
            "stale_controls": c.stale_controls,
            "parse_errors": c.parse_errors,
            "foreign": c.foreign,
            "fallbacks": c.fallbacks,
        }
        self.results.append(res)
        LOG.info("episode %d end: %s, %d steps, return %.1f, distance %.3f m",
                 self.episode, reason, self.steps, self.ret, d)
        self._statustext(mavlink.MAV_SEVERITY_NOTICE, "episode %d end: %s d=%.2fm" % (
            self.episode, reason, d))
        self.in_episode = False
        self.armed = False
        self.mode = MODE_IDLE
        self.idle_since = now
        self._heartbeat()
        self.episode += 1
        if self.cfg.episodes and self.episode >= self.cfg.episodes:
            self.finished = True
            return
        self._reset_episode()
        self._position_target()
        self._statustext(mavlink.MAV_SEVERITY_INFO, "next target %.2f,%.2f" % self.target)

    # -- stepping --

    def _clocked(self) -> bool:
        """Lockstep and waiting for an answer: during fall steps and flight in OFFBOARD."""
        return (self.cfg.lockstep and self.in_episode and self.mode == MODE_OFFBOARD
                and self.phase in ("fall", "flight"))

    def _tick_due(self) -> float:
        """When the next wall-clocked step is due: absolute 60 Hz schedule in real time,
        1/60 s after the previous step in lockstep (no burst after a clocked stretch)."""
        return self.last_step_wall + DT if self.cfg.lockstep else self.next_tick

    def _motor_command(self) -> Tuple[float, float]:
        if not self.armed or self.mode == MODE_IDLE:
            return (0.0, 0.0)
        if self.mode == MODE_AUTO:
            return self.auto.control(self.body, self.target)
        return self.last_valid if self.last_valid is not None else self.applied

    def _step(self, now: float) -> None:
        """One tick: a physics step (unless frozen) and the new state."""
        ext = (0.0, 0.0, 0.0)
        flight = False
        if not self.in_episode:
            u = (0.0, 0.0)  # IDLE between episodes: frozen, no physics
        elif self.phase == "throw":
            u, ext = (0.0, 0.0), self.throw_ext
            self.phase = "fall" if self.fall_left > 0 else "flight"
        elif self.phase == "fall":
            u = (0.0, 0.0)
            self.fall_left -= 1
            if self.fall_left <= 0:
                self.phase = "flight"
        else:
            u = self._motor_command()
            flight = True
        if self.in_episode:
            self.body = physics_step(self.body, u, self.p, ext)
        self.applied = u
        self.k += 1
        self.last_step_wall = now
        self._send_state(now)
        if not self.in_episode:
            return
        r, fail = env_reward(self.body, self.target)
        if flight:
            self.steps += 1
            self.ret += r
            if fail is None and self.steps >= self.cfg.episode_steps:
                self._end_episode("time_limit", now)
                return
        elif fail is not None:
            self.ret += r
        if fail is not None:
            self._end_episode(fail, now)

    # -- outgoing messages --

    def _take(self) -> List:
        out, self.out = self.out, []
        return out

    def _send_state(self, now: float) -> None:
        b, tb = self.body, time_boot_ms(self.k)
        # Half up (not Python's half-to-even), as Rust's f64::round does for these values.
        pwm = [int(math.floor(1000.0 + 1000.0 * u + 0.5)) for u in self.applied]
        self.out.append(mavlink.MAVLink_attitude_message(tb, 0.0, b.pitch, 0.0, 0.0, b.q, 0.0))
        self.out.append(mavlink.MAVLink_local_position_ned_message(tb, b.x, 0.0, b.z, b.vx, 0.0, b.vz))
        self.out.append(mavlink.MAVLink_servo_output_raw_message(
            (1000 * tb) & 0xFFFFFFFF, 0, pwm[0], pwm[1], 0, 0, 0, 0, 0, 0,
            0, 0, 0, 0, 0, 0, 0, 0))
        self.last_state_sent = now

    def _heartbeat(self) -> None:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        self.out.append(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, base, self.mode, status, 3))

    def _position_target(self) -> None:
        self.out.append(mavlink.MAVLink_position_target_local_ned_message(
            time_boot_ms(self.k), mavlink.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK,
            self.target[0], 0.0, self.target[1], 0, 0, 0, 0, 0, 0, 0, 0))

    def _statustext(self, severity: int, text: str) -> None:
        LOG.info("STATUSTEXT %s", text)
        self.out.append(mavlink.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0))


# --- UDP transport -----------------------------------------------------------------


class UdpLink:
    """pymavlink-encoded MAVLink 2 over one UDP socket.

    ``udpout:HOST:PORT`` sends to that address from an ephemeral port;
    ``udpin:HOST:PORT`` (or ``udp:``) binds there and sends to every peer that
    sent a valid MAVLink frame in the last ``PEER_TIMEOUT_S`` (always keeping
    the most recent one), so garbage datagrams never redirect the stream.
    Every datagram is parsed on its own: a truncated frame never swallows the
    next datagram.
    """

    PEER_TIMEOUT_S = 10.0

    def __init__(self, url: str, sysid: int, compid: int):
        kind, sep, rest = url.partition(":")
        host, sep2, port = rest.rpartition(":")
        if not sep or not sep2 or kind not in ("udpin", "udpout", "udp"):
            raise ValueError("unsupported connection %r (use udpin:HOST:PORT or udpout:HOST:PORT)" % url)
        addr = (socket.gethostbyname(host), int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.fixed: Optional[Tuple[str, int]] = None
        self.peers = {}  # addr -> last valid frame time
        if kind == "udpout":
            self.fixed = addr
        else:
            self.sock.bind(addr)
        self.tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        self.send_errors = 0

    def setup_signing(self, key: bytes, link_id: int = 0) -> None:
        """MAVLink 2 signing with pymavlink's own implementation: outgoing
        frames signed, incoming unsigned or wrongly signed ones rejected
        (they come back as BAD_DATA "Invalid signature")."""
        epoch_offset = 1420070400
        now = int((max(time.time(), epoch_offset) - epoch_offset) * 100 * 1000)
        for m in (self.tx, self.rx):
            m.signing.secret_key = key
            m.signing.link_id = link_id
            m.signing.timestamp = now
            m.signing.allow_unsigned_callback = None
        self.tx.signing.sign_outgoing = True

    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def send(self, msgs, now: float) -> None:
        if not msgs:
            return
        dests = self._destinations(now)
        for m in msgs:
            buf = m.pack(self.tx)
            self.tx.seq = (self.tx.seq + 1) % 256
            for d in dests:
                try:
                    self.sock.sendto(buf, d)
                except OSError:  # e.g. ECONNREFUSED from an earlier ICMP: nobody listens yet
                    self.send_errors += 1

    def _destinations(self, now: float):
        if self.fixed is not None:
            return [self.fixed]
        if not self.peers:
            return []
        newest = max(self.peers, key=self.peers.get)
        for a in [a for a, t in self.peers.items() if now - t > self.PEER_TIMEOUT_S and a != newest]:
            del self.peers[a]
        return list(self.peers)

    def receive(self, now: float, counters: Counters) -> List:
        """Drains the socket; returns the decoded messages (BAD_DATA included, for counting)."""
        msgs = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return msgs
            except OSError:  # ICMP errors surface here on Linux; nothing was received
                continue
            got = self._parse(data, counters)
            if any(m.get_type() != "BAD_DATA" for m in got) and self.fixed is None:
                self.peers[addr] = now
            msgs.extend(got)

    def _parse(self, data: bytes, counters: Counters) -> List:
        rx = self.rx
        try:
            got = rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises more than MAVError on hostile input
            counters.parse_errors += 1
            got = []
        if rx.buf_len() > 0:  # a truncated frame: drop it with this datagram
            counters.parse_errors += 1
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mavlink.HEADER_LEN_V1 + 2
        return got


# --- CLI -------------------------------------------------------------------------


def _pair(s: str) -> Tuple[float, float]:
    parts = s.split(",")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError("expected two comma-separated numbers, got %r" % s)
    try:
        a, b = float(parts[0]), float(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError("expected two comma-separated numbers, got %r" % s)
    if not (math.isfinite(a) and math.isfinite(b)):
        raise argparse.ArgumentTypeError("values must be finite: %r" % s)
    return a, b


def _positive(s: str) -> float:
    v = float(s)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError("must be a positive number: %r" % s)
    return v


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="pymavlink_sim.py",
        description="Planar rigid-body vehicle speaking the metafly MAVLink contract v1. "
                    "stdout: one JSON line per finished episode; logs on stderr. "
                    "Give negative values with '=', e.g. --wind=-1,0.")
    ap.add_argument("--connect", default="udpout:127.0.0.1:14540",
                    help="udpout:HOST:PORT (send to a companion listening there; default "
                         "%(default)s) or udpin:HOST:PORT (listen; learn the companion from its frames)")
    ap.add_argument("--lockstep", action="store_true",
                    help="one physics step per matching HIL_ACTUATOR_CONTROLS in OFFBOARD and fall steps")
    ap.add_argument("--episodes", type=int, default=0, help="exit 0 after N finished episodes (0 = never)")
    ap.add_argument("--seed", type=int, default=None, help="random seed (default: random, logged)")
    ap.add_argument("--mass", type=_positive, default=1.0, help="vehicle mass [kg] (default 1)")
    ap.add_argument("--inertia", type=_positive, default=0.15, help="pitch inertia [kg m^2] (default 0.15)")
    ap.add_argument("--motor-gain", type=_pair, default=(1.0, 1.0), metavar="R,F",
                    help="thrust multipliers of the rear and front motor (default 1,1)")
    ap.add_argument("--motor-lag", type=float, default=0.0, metavar="S",
                    help="first-order motor time constant [s] (default 0)")
    ap.add_argument("--wind", type=_pair, default=(0.0, 0.0), metavar="FX,FZ",
                    help="constant force north, down [N] (default 0,0)")
    ap.add_argument("--target", type=_pair, default=None, metavar="X,Z",
                    help="fixed target, x north and z down [m] (e.g. 4,-5); default: random in "
                         "0.5..7.5 m like drone2d")
    ap.add_argument("--episode-seconds", type=_positive, default=500 / RATE_HZ,
                    help="flight time per episode after the fall steps [s] (default 500 steps = 8.33)")
    ap.add_argument("--throw", choices=("on", "off"), default="on",
                    help="random initial throw at episode start (default on)")
    ap.add_argument("--fall-steps", type=int, default=10,
                    help="motor-off steps after the throw (default 10)")
    ap.add_argument("--sysid", type=int, default=1, help="vehicle system id (default 1)")
    ap.add_argument("--companion-sysid", type=int, default=None,
                    help="system id whose HIL_ACTUATOR_CONTROLS are obeyed (default: --sysid)")
    ap.add_argument("--auto-arm", choices=("off", "auto", "offboard"), default="off",
                    help="arm itself 0.5 s after each episode end (and at start) in this mode")
    ap.add_argument("--offline", action="store_true",
                    help="no network: fly --episodes N in AUTO on a simulated clock (as fast as the CPU "
                         "allows) and print their JSON lines; evaluates the AUTO controller")
    ap.add_argument("--self-test", action="store_true",
                    help="run sitl/test_pymavlink_sim.py (needs nothing else) and exit")
    ap.add_argument("--sign-key", metavar="FILE", default=None,
                    help="MAVLink 2 signing with the 32-byte raw key in FILE (unsigned frames refused)")
    ap.add_argument("--sign-passphrase", metavar="TEXT", default=None,
                    help="signing key = sha256(TEXT), as MAVProxy's `signing setup TEXT`")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging on stderr")
    return ap


def signing_key(a: argparse.Namespace) -> Optional[bytes]:
    if a.sign_key is not None and a.sign_passphrase is not None:
        raise SystemExit("--sign-key and --sign-passphrase exclude each other")
    if a.sign_key is not None:
        with open(a.sign_key, "rb") as f:
            key = f.read()
        if len(key) != 32:
            raise SystemExit("--sign-key %s: %d bytes, a key has 32" % (a.sign_key, len(key)))
        return key
    if a.sign_passphrase is not None:
        return hashlib.sha256(a.sign_passphrase.encode("ascii")).digest()
    return None


def config_from_args(a: argparse.Namespace) -> Config:
    if a.target is not None and target_ok(*a.target) is not None:
        raise SystemExit("--target %s,%s: %s (0 < x < 8, -8 < z < 0)" % (a.target[0], a.target[1],
                                                                        target_ok(*a.target)))
    if a.motor_gain[0] < 0 or a.motor_gain[1] < 0:
        raise SystemExit("--motor-gain must not be negative")
    if not (math.isfinite(a.motor_lag) and a.motor_lag >= 0):
        raise SystemExit("--motor-lag must be >= 0")
    if a.fall_steps < 0 or a.episodes < 0:
        raise SystemExit("--fall-steps and --episodes must be >= 0")
    if not (1 <= a.sysid <= 255):
        raise SystemExit("--sysid must be 1..255")
    seed = a.seed if a.seed is not None else int.from_bytes(os.urandom(4), "little")
    params = Params(mass=a.mass, inertia=a.inertia, motor_gain=tuple(a.motor_gain),
                    wind=tuple(a.wind), motor_lag=a.motor_lag)
    auto_arm = {"off": None, "auto": MODE_AUTO, "offboard": MODE_OFFBOARD}[a.auto_arm]
    return Config(params=params, sysid=a.sysid, companion_sysid=a.companion_sysid,
                  lockstep=a.lockstep, episodes=a.episodes, seed=seed, target=a.target,
                  episode_steps=max(1, int(round(a.episode_seconds * RATE_HZ))),
                  throw=a.throw == "on", fall_steps=a.fall_steps, auto_arm=auto_arm)


def run_offline(cfg: Config, emit: Callable[[dict], None]) -> int:
    """Runs the vehicle without sockets on a simulated clock that jumps from deadline to deadline."""
    veh = Vehicle(cfg, 0.0)
    now = 0.0
    while not veh.finished:
        veh.poll(now)
        for r in veh.results:
            emit(r)
        veh.results.clear()
        now = max(now, veh.next_deadline())
    return 0


def run(cfg: Config, link: UdpLink, emit: Callable[[dict], None],
        should_stop: Callable[[], bool] = lambda: False) -> int:
    """The event loop: sockets and the clock around the sans-IO ``Vehicle``."""
    clock = time.monotonic
    veh = Vehicle(cfg, clock())
    while not veh.finished and not should_stop():
        now = clock()
        link.send(veh.poll(now), now)
        for r in veh.results:
            emit(r)
        veh.results.clear()
        if veh.finished:
            break
        timeout = max(0.0, veh.next_deadline() - clock())
        try:
            ready, _, _ = select.select([link.sock], [], [], timeout)
        except InterruptedError:
            continue
        if ready:
            now = clock()
            for m in link.receive(now, veh.c):
                try:
                    out = veh.handle(m, clock())
                except Exception as e:  # a field pymavlink decoded but we cannot use
                    veh.c.parse_errors += 1
                    LOG.debug("message %s dropped: %s", m.get_type(), e)
                    continue
                link.send(out, clock())
                for r in veh.results:
                    emit(r)
                veh.results.clear()
                if veh.finished:
                    break
    link.send(veh.poll(clock()), clock())
    for r in veh.results:
        emit(r)
    c = veh.c
    LOG.info("done: %d received, %d parse errors, %d foreign, %d refused controls, %d stale, "
             "%d refused targets, %d fallbacks, %d re-sends, %d bad signatures", c.received,
             c.parse_errors, c.foreign, c.refused_controls, c.stale_controls, c.refused_targets,
             c.fallbacks, c.resends, c.bad_signatures)
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    a = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO, stream=sys.stderr,
                        format="%(asctime)s sim %(levelname)s %(message)s")
    if a.self_test:
        here = os.path.dirname(os.path.abspath(__file__))
        sys.path.insert(0, here)
        import test_pymavlink_sim  # noqa: E402  (the self-test lives beside this file)
        return test_pymavlink_sim.main([])
    cfg = config_from_args(a)

    def emit(r: dict) -> None:
        sys.stdout.write(json.dumps(r) + "\n")
        sys.stdout.flush()

    if a.offline:
        if cfg.episodes <= 0:
            raise SystemExit("--offline needs --episodes N")
        if cfg.auto_arm is None:
            cfg.auto_arm = MODE_AUTO
        LOG.info("offline, seed %d, params %s", cfg.seed, cfg.params)
        return run_offline(cfg, emit)
    try:
        link = UdpLink(a.connect, cfg.sysid, cfg.compid)
    except (ValueError, OSError) as e:
        print("pymavlink_sim: cannot open %s: %s" % (a.connect, e), file=sys.stderr)
        return 2
    key = signing_key(a)
    if key is not None:
        link.setup_signing(key)
        LOG.info("MAVLink 2 signing on")
    LOG.info("vehicle %d on %s (port %d), seed %d, %s, params %s", cfg.sysid, a.connect,
             link.local_port(), cfg.seed, "lockstep" if cfg.lockstep else "real time", cfg.params)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    try:
        return run(cfg, link, emit, lambda: bool(stop))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
