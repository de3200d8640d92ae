#!/usr/bin/env python3
"""Self-test of sitl/pymavlink_sim.py and sitl/py_companion.py.

Run it with the venv's Python (``.venv/bin/python sitl/test_pymavlink_sim.py``,
or ``python sitl/pymavlink_sim.py --self-test``); pytest also collects it.
The unit tests drive the sans-IO ``Vehicle`` with real MAVLink bytes and a
fake clock; the end-to-end tests start both programs over UDP on 127.0.0.1
(lockstep, real time, a garbage sender, a companion that dies mid-flight).
The last line is "N passed, M failed".  It takes about 30 s.
"""

from __future__ import annotations

import json
import math
import os
import random
import socket
import subprocess
import sys
import threading
import time
import traceback

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import pymavlink_sim as S  # noqa: E402
from pymavlink_sim import mavlink  # noqa: E402

SIM = os.path.join(HERE, "pymavlink_sim.py")
COMPANION = os.path.join(HERE, "py_companion.py")


# --- helpers -------------------------------------------------------------------------


class Peer:
    """Encodes messages as a companion (sysid 1, compid 191) and round-trips them through bytes."""

    def __init__(self, sysid=1, compid=191, mavlink1=False):
        self.tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink.MAVLink(None)
        self.mavlink1 = mavlink1

    def wire(self, msg):
        buf = msg.pack(self.tx, force_mavlink1=self.mavlink1)
        self.tx.seq = (self.tx.seq + 1) % 256
        out = self.rx.parse_buffer(buf)
        assert out and len(out) == 1 and out[0].get_type() == msg.get_type(), out
        return out[0]

    def controls(self, tb_ms, u1, u2):
        return self.wire(mavlink.MAVLink_hil_actuator_controls_message(
            1000 * tb_ms, [u1, u2] + [0.0] * 14, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 1))

    def command(self, cmd, p1, p2=0.0, target=1):
        return self.wire(mavlink.MAVLink_command_long_message(target, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0))

    def arm(self, on=True, target=1):
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if on else 0.0, target=target)

    def set_mode(self, mode):
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1.0, float(mode))

    def target(self, x, z, frame=mavlink.MAV_FRAME_LOCAL_NED, mask=S.POSITION_ONLY_MASK):
        return self.wire(mavlink.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, frame, mask, x, 0.0, z, 0, 0, 0, 0, 0, 0, 0, 0))


def of(msgs, kind):
    return [m for m in msgs if m.get_type() == kind]


def text(m) -> str:
    t = m.text
    return t.decode() if isinstance(t, (bytes, bytearray)) else t


def states(msgs):
    """The states in a batch of outgoing messages, as (ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW)."""
    out = []
    for i, m in enumerate(msgs):
        if m.get_type() == "ATTITUDE":
            trio = msgs[i:i + 3]
            assert [t.get_type() for t in trio] == ["ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW"], trio
            out.append(tuple(trio))
    return out


def wire_all(msgs):
    """Sends the vehicle's messages through real MAVLink 2 bytes and decodes them again."""
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = mavlink.MAVLink(None)
    out = []
    for m in msgs:
        got = rx.parse_buffer(m.pack(tx))
        tx.seq = (tx.seq + 1) % 256
        assert got and len(got) == 1, got
        out.append(got[0])
    return out


def vehicle(**kw):
    kw.setdefault("seed", 7)
    return S.Vehicle(S.Config(**kw), 0.0)


def offboard_armed(v, peer, now=0.0):
    out = v.handle(peer.set_mode(S.MODE_OFFBOARD), now)
    out += v.handle(peer.arm(), now)
    return out


def free_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def start(script, *args):
    return subprocess.Popen([sys.executable, script] + [str(a) for a in args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def finish(proc, timeout):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError("%s timed out; stderr tail:\n%s" % (proc.args[1], err[-2000:]))
    return proc.returncode, out, err


def episode_lines(out):
    lines = [json.loads(line) for line in out.splitlines() if line.strip()]
    for r in lines:
        for key in ("episode", "reason", "steps", "final_distance_m", "return"):
            assert key in r, (key, r)
        assert r["reason"] in ("time_limit", "crash", "out_of_box"), r
    return lines


# --- physics and reward ----------------------------------------------------------------


def test_hover_and_fall():
    p = S.Params()
    b = S.Body(x=4.0, z=-4.0)
    for _ in range(120):
        b = S.physics_step(b, (0.5, 0.5), p)
    assert abs(b.z + 4.0) < 1e-9 and abs(b.x - 4.0) < 1e-9 and abs(b.pitch) < 1e-12, b
    b = S.Body(x=4.0, z=-4.0)
    for _ in range(60):
        b = S.physics_step(b, (0.0, 0.0), p)
    # one second of free fall: 5 m down at 10 m/s^2 (RK4 is exact here)
    assert abs(b.z - 1.0) < 1e-9 and abs(b.vz - 10.0) < 1e-9, b


def test_signs_follow_the_contract():
    p = S.Params()
    b = S.physics_step(S.Body(), (0.4, 0.6), p)  # front motor stronger
    assert b.q > 0 and b.pitch > 0, "more front thrust must pitch nose-up"
    # torque = 0.4 m * 2 N = 0.8 N m over J = 0.15 for 1/60 s
    assert abs(b.q - 0.8 / 0.15 / 60) < 1e-9, b.q
    b = S.Body(pitch=0.2)
    for _ in range(30):
        b = S.physics_step(b, (0.5, 0.5), p)
    assert b.vx < 0 and b.x < 4.0, "nose-up tilts the thrust south (-x)"
    wind = S.Params(wind=(1.0, 0.0))
    b = S.physics_step(S.Body(), (0.5, 0.5), wind)
    assert abs(b.vx - 1.0 / 60) < 1e-12, b.vx
    gain = S.Params(motor_gain=(1.2, 1.2))
    b = S.physics_step(S.Body(), (0.5, 0.5), gain)
    assert b.vz < 0, "more gain climbs"


def test_motor_lag():
    p = S.Params(motor_lag=0.05)
    b = S.physics_step(S.Body(), (0.5, 0.5), p)
    assert 0.0 < b.f_rear < 5.0 and b.vz > 0, "motors spin up from zero with lag"
    for _ in range(120):
        b = S.physics_step(b, (0.5, 0.5), p)
    assert abs(b.f_rear - 5.0) < 1e-3 and abs(b.f_front - 5.0) < 1e-3


def test_reward_matches_drone2d():
    # drone2d seed 0, steps[0] (shared/reference/drone2d/README.md §5): frame at
    # (488.2624603846216, 518.5228196755278) px, target (231.24172520507435, 407.892304958026) px.
    b = S.Body(x=4.882624603846216, z=-5.185228196755278, pitch=0.06729006856221045)
    r, fail = S.env_reward(b, (2.3124172520507435, -4.07892304958026))
    assert fail is None and abs(r - 4.4287491391451175) < 1e-9, r
    r, fail = S.env_reward(S.Body(x=3.0, z=-5.0), (3.0, -5.0))
    assert r == 20.0 and fail is None
    assert S.env_reward(S.Body(z=0.01), (4, -4)) == (-10.0, "crash")
    assert S.env_reward(S.Body(pitch=-math.pi / 2), (4, -4)) == (-10.0, "crash")
    assert S.env_reward(S.Body(x=8.0), (4, -4)) == (-10.0, "out_of_box")
    assert S.env_reward(S.Body(x=-0.1), (4, -4)) == (-10.0, "out_of_box")
    assert S.env_reward(S.Body(z=-8.0), (4, -4)) == (-10.0, "out_of_box")
    assert S.env_reward(S.Body(vx=float("nan")), (4, -4)) == (-10.0, "crash")


def test_reward_against_reference_file():
    """Every recorded reward of the reference file, from its frame states (when shared/ is there)."""
    candidates = [os.path.join(HERE, "..", "..", "shared", "reference", "drone2d", "trajectories.jsonl"),
                  "/work/shared/reference/drone2d/trajectories.jsonl"]
    path = next((c for c in candidates if os.path.exists(c)), None)
    if path is None:
        print("    (reference file not found; the embedded seed-0 values above still ran)")
        return
    n = 0
    with open(path) as f:
        for line in f:
            ep = json.loads(line)
            d = ep["draws"]
            target = (d["target_x"] / 100.0, -d["target_y"] / 100.0)
            for st in ep["steps"]:
                x, y, th, vx, vy, w = st["s"][0]
                r, fail = S.env_reward(S.Body(x=x / 100.0, z=-y / 100.0, pitch=th, vx=vx / 100, vz=-vy / 100,
                                              q=w), target)
                assert abs(r - st["r"]) <= 1e-7, (ep["seed"], st["t"], r, st["r"])
                assert (fail is not None) == (st["r"] == -10.0)
                n += 1
    assert n > 5000, n


def test_seeded_draws_follow_drone2d():
    """--seed k gives drone2d's random.seed(k) episode: start, angle, target, then the throw."""
    v = vehicle(seed=0)
    assert abs(v.body.x - 5.377687406100192) < 1e-12 and abs(v.body.z + 5.03181761176121) < 1e-12
    assert v.body.pitch == -0.12476586907403397
    assert abs(v.target[0] - 2.3124172520507435) < 1e-12 and abs(v.target[1] + 4.07892304958026) < 1e-12
    v.handle(Peer().arm(), 0.0)
    fx, fz, tau = v.throw_ext
    phi, force, rho = 2.544276222803882, 19594.964725869315, -1180.1236435264352
    assert abs(fx - math.cos(phi) * force / 100) < 1e-9 and abs(fz + math.sin(phi) * force / 100) < 1e-9
    assert abs(tau + 80 * rho * 1e-4) < 1e-9
    v.poll(0.0)  # the throw step, impulse and one step of gravity
    assert abs(v.body.vx - math.cos(phi) * force / 6000) < 1e-9, v.body
    assert abs(v.body.vz + math.sin(phi) * force / 6000 - 10 / 60) < 1e-9, v.body
    # drone2d's frame shows (-270.4, 163.4) px/s here; the rest is its three-body flex
    assert abs(v.body.vx + 2.704) < 0.01 and abs(-v.body.vz - 1.634) < 0.04, v.body


# --- the vehicle's own controller ------------------------------------------------------


def run_auto(episodes, **kw):
    v = vehicle(episodes=episodes, auto_arm=S.MODE_AUTO, lockstep=True, **kw)
    now = 0.0
    while not v.finished:
        v.poll(now)
        now = max(now, v.next_deadline())
    return v.results


def test_auto_reaches_targets():
    res = run_auto(6, throw=False)
    assert [r["reason"] for r in res] == ["time_limit"] * 6, res
    assert max(r["final_distance_m"] for r in res) < 0.05, res
    assert min(r["return"] for r in res) > 7000, [r["return"] for r in res]
    off = run_auto(3, throw=False, params=S.Params(mass=1.2, motor_gain=(0.9, 1.05), wind=(0.8, 0.3)))
    assert all(r["reason"] == "time_limit" and r["final_distance_m"] < 0.1 for r in off), off


def test_auto_recovers_from_most_throws():
    res = run_auto(25, seed=11)
    ok = [r for r in res if r["reason"] == "time_limit"]
    assert len(ok) >= 21, [(r["reason"], r["steps"]) for r in res]
    assert all(r["final_distance_m"] < 0.1 for r in ok)


def test_auto_is_smooth():
    """Hovering on target, AUTO commands a steady 0.5/0.5 (no chatter)."""
    v = vehicle(target=(4.0, -4.0), throw=False)
    v.body = S.Body(x=4.0, z=-4.0)
    us = [v.auto.control(v.body, v.target)]
    for _ in range(60):
        v.body = S.physics_step(v.body, us[-1], v.p)
        us.append(v.auto.control(v.body, v.target))
    assert all(abs(u1 - 0.5) < 1e-6 and abs(u2 - 0.5) < 1e-6 for u1, u2 in us), us[:3]


# --- the contract's state machine (sans IO) --------------------------------------------


def test_boot_announces_idle_standby_and_target():
    v = vehicle()
    out = wire_all(v.poll(0.0))
    hb = of(out, "HEARTBEAT")[0]
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
    assert hb.base_mode == mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.custom_mode == S.MODE_IDLE
    assert hb.system_status == mavlink.MAV_STATE_STANDBY
    pt = of(out, "POSITION_TARGET_LOCAL_NED")[0]
    assert pt.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED and pt.type_mask == S.POSITION_ONLY_MASK
    assert 0.5 <= pt.x <= 7.5 and -7.5 <= pt.z <= -0.5 and pt.y == 0
    (att, lpn, servo), = states(out)
    assert att.time_boot_ms == lpn.time_boot_ms and servo.time_usec == 1000 * att.time_boot_ms
    assert (servo.servo1_raw, servo.servo2_raw) == (1000, 1000)
    assert att.roll == 0 and att.yaw == 0 and lpn.y == 0 and lpn.vy == 0


def test_idle_is_frozen_and_time_advances():
    v = vehicle()
    seen = []
    for i in range(30):
        seen += states(v.poll(i * S.DT + 1e-9))
    tbs = [s[0].time_boot_ms for s in seen]
    assert len(seen) == 30 and tbs == sorted(set(tbs)), tbs
    assert len({(s[1].x, s[1].z, s[0].pitch) for s in seen}) == 1, "IDLE must not move"
    # 1 Hz heartbeat and target
    out = []
    for i in range(1, 4 * 60):
        out += v.poll(i * S.DT + 1e-9)
    assert 3 <= len(of(out, "HEARTBEAT")) <= 4 and 3 <= len(of(out, "POSITION_TARGET_LOCAL_NED")) <= 4


def test_commands_are_acked():
    v = vehicle()
    peer = Peer()
    v.poll(0.0)
    acks = of(v.handle(peer.set_mode(7), 0.0), "COMMAND_ACK")
    assert acks[0].result == mavlink.MAV_RESULT_DENIED and acks[0].command == mavlink.MAV_CMD_DO_SET_MODE
    bad_flag = peer.command(mavlink.MAV_CMD_DO_SET_MODE, 0.0, 1.0)
    assert of(v.handle(bad_flag, 0.0), "COMMAND_ACK")[0].result == mavlink.MAV_RESULT_DENIED
    nan = peer.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, float("nan"))
    assert of(v.handle(nan, 0.0), "COMMAND_ACK")[0].result == mavlink.MAV_RESULT_DENIED
    unknown = peer.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0.0)
    ack = of(v.handle(unknown, 0.0), "COMMAND_ACK")[0]
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED and ack.target_system == 1 and ack.target_component == 191
    assert v.handle(peer.arm(target=42), 0.0) == [] and not v.armed, "commands to other systems are ignored"
    broadcast = peer.command(mavlink.MAV_CMD_DO_SET_MODE, 1.0, 2.0, target=0)
    assert of(v.handle(broadcast, 0.0), "COMMAND_ACK")[0].result == mavlink.MAV_RESULT_ACCEPTED
    out = v.handle(peer.arm(), 0.0)
    assert of(out, "COMMAND_ACK")[0].result == mavlink.MAV_RESULT_ACCEPTED
    hb = of(out, "HEARTBEAT")[-1]
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mavlink.MAV_STATE_ACTIVE
    assert hb.custom_mode == S.MODE_AUTO
    assert any("episode 0 start" in text(m) for m in of(out, "STATUSTEXT"))


def test_arming_in_idle_selects_auto():
    v = vehicle()
    out = v.handle(Peer().arm(), 0.0)
    assert v.mode == S.MODE_AUTO and of(out, "HEARTBEAT")[-1].custom_mode == S.MODE_AUTO


def test_lockstep_steps_only_on_matching_controls():
    v = vehicle(lockstep=True, throw=False, fall_steps=2)
    peer = Peer()
    v.poll(0.0)
    offboard_armed(v, peer)
    assert states(v.poll(0.001)) == [], "clocked: no tick of its own"
    k0 = v.k
    # fall step 1: clocked by an answer, motors off even though 0.9/0.9 was asked
    out = v.handle(peer.controls(S.time_boot_ms(k0), 0.9, 0.9), 0.01)
    (st,) = states(out)
    assert v.k == k0 + 1 and (st[2].servo1_raw, st[2].servo2_raw) == (1000, 1000)
    # stale (the old state's time), refused (out of range, NaN): no step
    assert v.handle(peer.controls(S.time_boot_ms(k0), 0.5, 0.5), 0.02) == [] and v.c.stale_controls == 1
    assert v.handle(peer.controls(S.time_boot_ms(v.k), 1.2, 0.5), 0.02) == [] and v.c.refused_controls == 1
    assert v.handle(peer.controls(S.time_boot_ms(v.k), float("nan"), 0.5), 0.02) == []
    assert v.c.refused_controls == 2 and v.k == k0 + 1
    # nothing due for 100 ms, then the same state again
    assert states(v.poll(0.05)) == []
    (again,) = states(v.poll(0.111))
    assert again[0].time_boot_ms == st[0].time_boot_ms and v.c.resends == 1
    # within half a step matches
    v.handle(peer.controls(S.time_boot_ms(v.k), 0.1, 0.1), 0.12)
    assert v.phase == "flight" and v.k == k0 + 2
    # first flight step applies the answer; SERVO_OUTPUT_RAW shows it on the next state
    out = v.handle(wire_usec(peer, 1000 * S.time_boot_ms(v.k) + 8000, 0.25, 0.75), 0.13)
    (st,) = states(out)
    assert (st[2].servo1_raw, st[2].servo2_raw) == (1250, 1750) and v.steps == 1
    assert st[1].vz > 0, "0.25+0.75 = hover thrust, but the fall speed remains"


def wire_usec(peer, usec, u1, u2):
    return peer.wire(mavlink.MAVLink_hil_actuator_controls_message(usec, [u1, u2] + [0.0] * 14, 128, 1))


def test_offboard_falls_back_to_auto():
    for lockstep in (False, True):
        v = vehicle(lockstep=lockstep, throw=False, fall_steps=0)
        peer = Peer()
        v.poll(0.0)
        offboard_armed(v, peer, 0.0)
        t = 0.0
        # valid controls for 0.3 s keep OFFBOARD
        while t < 0.3:
            t += S.DT
            v.poll(t)
            v.handle(peer.controls(S.time_boot_ms(v.k), 0.5, 0.5), t)
        assert v.mode == S.MODE_OFFBOARD
        # refused controls do not reset the timer
        out = []
        while t < 0.9:
            t += S.DT
            out += v.poll(t)
            out += v.handle(peer.controls(S.time_boot_ms(v.k), 2.0, 0.5), t)
        assert v.mode == S.MODE_AUTO and v.c.fallbacks == 1, (lockstep, v.mode)
        assert any(m.custom_mode == S.MODE_AUTO for m in of(out, "HEARTBEAT"))
        assert any("fallback" in text(m) for m in of(out, "STATUSTEXT"))
        # AUTO runs on its own at 60 Hz, even in lockstep
        k, end = v.k, t + 0.5
        while t < end:
            t = max(t, v.next_deadline())
            v.poll(t)
        assert 29 <= v.k - k <= 31, v.k - k


def test_realtime_offboard_follows_last_controls():
    v = vehicle(throw=False, fall_steps=0)
    peer = Peer()
    v.poll(0.0)
    offboard_armed(v, peer, 0.0)
    v.handle(peer.controls(0, 0.3, 0.7), 0.001)  # any time_usec in real time
    (st,) = states(v.poll(1e-9 + S.DT))
    assert (st[2].servo1_raw, st[2].servo2_raw) == (1300, 1700)
    v.handle(peer.controls(0, 0.0625, 0.9375), 0.02)  # 1062.5 and 1937.5 us: halves round up
    (st,) = states(v.poll(1e-9 + 2 * S.DT))
    assert (st[2].servo1_raw, st[2].servo2_raw) == (1063, 1938), st[2]
    v.handle(peer.controls(0, 0.3, 0.7), 0.04)
    seen = []
    for i in range(3, 8):
        seen += states(v.poll(i * S.DT + 1e-9))
    assert len(seen) == 5 and all((s[2].servo1_raw, s[2].servo2_raw) == (1300, 1700) for s in seen), seen


def test_targets():
    v = vehicle()
    peer = Peer()
    v.poll(0.0)
    for bad in (peer.target(9.0, -4.0), peer.target(4.0, 1.0), peer.target(float("nan"), -4.0),
                peer.target(4.0, -4.0, frame=mavlink.MAV_FRAME_BODY_NED),
                peer.target(4.0, -4.0, mask=S.POSITION_ONLY_MASK | mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE)):
        out = v.handle(bad, 0.0)
        assert any(text(m).startswith("target refused") for m in of(out, "STATUSTEXT")), out
    assert v.c.refused_targets == 5
    out = v.handle(peer.target(1.5, -6.5), 0.0)
    pt = of(out, "POSITION_TARGET_LOCAL_NED")[0]
    assert (pt.x, pt.z) == (1.5, -6.5) and v.target == (1.5, -6.5)


def test_episode_end_disarms_and_reports():
    v = vehicle(throw=False, fall_steps=0, episode_steps=200, episodes=2, target=(4.0, -4.0))
    peer = Peer()
    v.poll(0.0)
    v.handle(peer.arm(), 0.0)  # AUTO
    t, out = 0.0, []
    while not v.results:
        t += S.DT
        out += v.poll(t)
    r = v.results[0]
    assert r["reason"] == "time_limit" and r["steps"] == 200 and r["episode"] == 0
    assert not v.armed and v.mode == S.MODE_IDLE and not v.finished
    hb = of(out, "HEARTBEAT")[-1]
    assert hb.system_status == mavlink.MAV_STATE_STANDBY and hb.custom_mode == S.MODE_IDLE
    texts = [text(m) for m in of(out, "STATUSTEXT")]
    assert any(t.startswith("episode 0 end: time_limit") for t in texts), texts
    assert any(t.startswith("next target") for t in texts), texts
    # a crash: disarm mid-flight, the vehicle falls
    v.handle(peer.arm(), t)
    v.handle(peer.arm(False), t)
    while len(v.results) < 2:
        t += S.DT
        v.poll(t)
    r = v.results[1]
    assert r["reason"] == "crash" and 0 < r["steps"] < 200 and r["final_m"][1] >= 0, r
    assert v.finished


def test_foreign_and_echo_messages_are_ignored():
    v = vehicle(lockstep=True, throw=False, fall_steps=0)
    peer, other = Peer(), Peer(sysid=42)
    v.poll(0.0)
    offboard_armed(v, peer)
    k = v.k
    assert v.handle(other.controls(S.time_boot_ms(k), 0.5, 0.5), 0.0) == [] and v.k == k
    assert v.c.foreign == 1
    echo = Peer(sysid=1, compid=1)
    assert v.handle(echo.controls(S.time_boot_ms(k), 0.5, 0.5), 0.0) == [] and v.k == k
    m1 = Peer(mavlink1=True)
    assert states(v.handle(m1.controls(S.time_boot_ms(k), 0.5, 0.5), 0.0)), "MAVLink 1 frames work"


# --- transport robustness ---------------------------------------------------------------


def test_link_survives_garbage_and_truncation():
    link = S.UdpLink("udpin:127.0.0.1:0", 1, 1)
    c = S.Counters()
    peer = Peer()
    good = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(peer.tx)
    rng = random.Random(3)
    for _ in range(2000):
        blob = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 300)))
        if rng.random() < 0.3:
            blob = bytes([0xFD]) + blob
        for m in link._parse(blob, c):
            assert m is not None
    assert c.parse_errors > 0
    assert [m.get_type() for m in link._parse(good[:7], c)] == []  # truncated frame...
    assert [m.get_type() for m in link._parse(good, c)] == ["HEARTBEAT"]  # ...does not eat the next
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    assert [m.get_type() for m in link._parse(bytes(bad_crc), c)] == ["BAD_DATA"]
    link.sock.close()


# --- end to end over UDP ------------------------------------------------------------------


def test_e2e_lockstep_reaches_targets():
    port = free_port()
    comp = start(COMPANION, "--connect", "udpin:127.0.0.1:%d" % port, "--lockstep", "--episodes", 4)
    sim = start(SIM, "--connect", "udpout:127.0.0.1:%d" % port, "--lockstep", "--episodes", 4,
                "--seed", 5, "--throw", "off")
    rc, out, err = finish(sim, 30)
    crc, cout, _ = finish(comp, 10)
    assert rc == 0, err[-2000:]
    res = episode_lines(out)
    assert len(res) == 4, out
    for r in res:
        assert r["reason"] == "time_limit" and r["steps"] == 500 and r["final_distance_m"] < 0.5, r
        # A stale control is legal (an answer to a state re-sent while the
        # first answer was in flight on a loaded machine): counted, ignored.
        assert r["refused_controls"] == 0 and r["fallbacks"] == 0, r
    summary = json.loads(cout.strip().splitlines()[-1])
    assert crc == 0 and summary["episodes"] == 4 and summary["setpoints"] >= 4 * 510, summary


def test_e2e_lockstep_with_throws():
    port = free_port()
    comp = start(COMPANION, "--connect", "udpout:127.0.0.1:%d" % port, "--lockstep", "--episodes", 4)
    sim = start(SIM, "--connect", "udpin:127.0.0.1:%d" % port, "--lockstep", "--episodes", 4, "--seed", 2)
    rc, out, err = finish(sim, 30)
    finish(comp, 10)
    assert rc == 0, err[-2000:]
    res = episode_lines(out)
    assert len(res) == 4, out
    for r in res:
        if r["reason"] == "time_limit":
            assert r["final_distance_m"] < 0.5, r
        else:
            assert r["return"] < 2000 and r["steps"] < 500, r
    assert sum(r["reason"] == "time_limit" for r in res) >= 2, res


def test_e2e_real_time():
    port = free_port()
    sim = start(SIM, "--connect", "udpin:127.0.0.1:%d" % port, "--episodes", 2, "--seed", 9,
                "--throw", "off", "--target", "4.5,-4.5", "--episode-seconds", 4)
    time.sleep(0.2)
    comp = start(COMPANION, "--connect", "udpout:127.0.0.1:%d" % port, "--episodes", 2,
                 "--latency-samples", 100000)
    t0 = time.monotonic()
    rc, out, err = finish(sim, 25)
    wall = time.monotonic() - t0
    crc, cout, _ = finish(comp, 10)
    assert rc == 0, err[-2000:]
    res = episode_lines(out)
    assert len(res) == 2, res
    # Real time on a shared machine: a Python companion descheduled for a few
    # hundred ms can lose an episode, so one of the two must be flown well.
    good = [r for r in res if r["reason"] == "time_limit"]
    assert good, res
    assert all(r["final_distance_m"] < 0.5 and r["steps"] == 240 for r in good), res
    # real time: 240 steps take about 240/60 s each
    assert all(3.5 < r["wall_s"] < 6.0 for r in good), [r["wall_s"] for r in res]
    assert wall > 3.5 * len(good), wall
    summary = json.loads(cout.strip().splitlines()[-1])
    assert summary["samples"] > 400 and summary["p50_us"] > 0, summary
    print("    py_companion latency (real time, %d samples): p50 %.0f us, p99 %.0f us" % (
        summary["samples"], summary["p50_us"], summary["p99_us"]))


def garbage_sender(port, stop, counts):
    """Sends hostile datagrams at the vehicle until told to stop."""
    rng = random.Random(99)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    me = Peer()  # the companion's own system id: values must be refused
    other = Peer(sysid=42, compid=1)
    v1 = Peer(mavlink1=True)
    while not stop.is_set():
        kind = rng.randrange(8)
        if kind == 0:
            buf = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 280)))
        elif kind == 1:  # a truncated valid frame
            buf = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(other.tx)[:9]
        elif kind == 2:  # bad CRC
            b = bytearray(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(other.tx))
            b[-2] ^= 0x55
            buf = bytes(b)
        elif kind == 3:  # NaN / out-of-range controls from the companion's system id, MAVLink 1 and 2
            bad = rng.choice([float("nan"), float("inf"), -0.5, 1.5])
            p = rng.choice([me, v1])
            buf = mavlink.MAVLink_hil_actuator_controls_message(0, [bad, 0.5] + [0.0] * 14, 0, 1).pack(
                p.tx, force_mavlink1=p.mavlink1)
        elif kind == 4:  # valid-looking controls from another system
            buf = mavlink.MAVLink_hil_actuator_controls_message(0, [1.0, 0.0] + [0.0] * 14, 0, 1).pack(other.tx)
        elif kind == 5:  # disarm addressed to another vehicle
            buf = mavlink.MAVLink_command_long_message(42, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0).pack(other.tx)
        elif kind == 6:  # a target that must be refused
            buf = mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, 1, S.POSITION_ONLY_MASK, float("nan"), 0, -3, 0, 0, 0, 0, 0, 0, 0, 0).pack(other.tx)
        else:  # unknown message id inside a well-formed MAVLink 2 header
            buf = bytes([0xFD, 4, 0, 0, 7, 42, 1, 0xAA, 0xBB, 0xCC, 1, 2, 3, 4, 0x12, 0x34])
        try:
            s.sendto(buf, ("127.0.0.1", port))
            counts[0] += 1
        except OSError:
            pass
        time.sleep(0.0005)
    s.close()


def test_e2e_garbage_sender():
    port = free_port()
    sim = start(SIM, "--connect", "udpin:127.0.0.1:%d" % port, "--lockstep", "--episodes", 3,
                "--seed", 4, "--throw", "off")
    stop, counts = threading.Event(), [0]
    t = threading.Thread(target=garbage_sender, args=(port, stop, counts), daemon=True)
    time.sleep(0.2)
    t.start()
    comp = start(COMPANION, "--connect", "udpout:127.0.0.1:%d" % port, "--lockstep", "--episodes", 3,
                 "--target", "3.3,-5.7")
    try:
        rc, out, err = finish(sim, 40)
    finally:
        stop.set()
        t.join()
    finish(comp, 10)
    assert rc == 0, err[-2000:]
    res = episode_lines(out)
    assert len(res) == 3, (out, err[-2000:])
    assert all(r["reason"] == "time_limit" and r["final_distance_m"] < 0.5 for r in res), res
    assert all(abs(r["target_m"][0] - 3.3) < 1e-6 and abs(r["target_m"][1] + 5.7) < 1e-6 for r in res), res
    assert "target refused" in err and err.count("target set") == 1, "garbage targets refused, ours set once"
    last = res[-1]
    assert counts[0] > 500, counts
    assert last["parse_errors"] > 0 and last["refused_controls"] > 0 and last["foreign"] > 0, last


def test_e2e_companion_dies_mid_flight():
    port = free_port()
    sim = start(SIM, "--connect", "udpin:127.0.0.1:%d" % port, "--lockstep", "--episodes", 1,
                "--seed", 8, "--throw", "off", "--episode-seconds", 3)
    time.sleep(0.2)
    comp = start(COMPANION, "--connect", "udpout:127.0.0.1:%d" % port, "--lockstep", "--episodes", 1,
                 "--latency-samples", 150)
    finish(comp, 10)  # exits after 150 answered states, i.e. mid-episode
    rc, out, err = finish(sim, 15)
    assert rc == 0, err[-2000:]
    (r,) = episode_lines(out)
    assert r["fallbacks"] == 1 and r["reason"] == "time_limit" and r["final_distance_m"] < 0.5, r
    assert "fallback" in err


# --- runner -------------------------------------------------------------------------------


def main(argv=None) -> int:
    import logging
    logging.getLogger("pymavlink_sim").setLevel(logging.WARNING)  # in-process vehicles: quiet
    tests = [(n, f) for n, f in sorted(globals().items(), key=lambda kv: getattr(kv[1], "__code__", None)
                                       and kv[1].__code__.co_firstlineno or 0)
             if n.startswith("test_") and callable(f)]
    if argv:
        tests = [(n, f) for n, f in tests if any(a in n for a in argv)]
    passed = failed = 0
    t_all = time.monotonic()
    for name, fn in tests:
        t0 = time.monotonic()
        try:
            fn()
        except Exception:
            failed += 1
            print("FAIL %s (%.1f s)" % (name, time.monotonic() - t0))
            traceback.print_exc()
        else:
            passed += 1
            print("ok   %s (%.1f s)" % (name, time.monotonic() - t0))
        sys.stdout.flush()
    print("self-test took %.1f s" % (time.monotonic() - t_all))
    print("%d passed, %d failed" % (passed, failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
