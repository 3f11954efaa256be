"""Process outputs through the real ur_rtde client (RTDEIOInterface) and the controller
stand-in, read back from the stand-in's own output bits: each output switches at its
planned time minus its lead (the stand-in applies an output package at its next control
tick, as a UR controller does); a protective stop mid-bead puts it in its safe state."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest

from pbd_robot.trajectory.events import TrajectoryEvent, command_sample
from ur_fixtures import approved, rehearse, ur_standin  # noqa: F401

STALL_S = 0.25


@pytest.fixture(scope="module")
def bead_traj(model):
    """A ~2 s trajectory with a bead: digital_out[0] on at 0.5 s and off at 1.5 s (40 / 20 ms
    lead), tool_digital_out[1] pulsed in between (events placed on the planned TCP path)."""
    from pbd_robot.testing import waypoint_trajectory
    tr = waypoint_trajectory(model, 2.0, seed=3)
    P = tr.T_base_tcp[:, :3, 3]
    spec = [("process_on", 0.5013, "digital_out[0]", True, 0.04), ("blow", 0.9007, "tool_digital_out[1]", True, 0.0),
            ("blow_off", 1.1, "tool_digital_out[1]", False, 0.0), ("process_off", 1.5021, "digital_out[0]", False, 0.02)]
    events = tuple(TrajectoryEvent(n, t, command_sample(t, lead, tr.period_s, len(tr)), o, v, lead, 0.0,
                                   tuple(float(x) for x in P[int(round(t / tr.period_s))]))
                   for n, t, o, v, lead in spec)
    return replace(tr, events=events, trajectory_hash="")


BIT = {"digital_out[0]": 0, "tool_digital_out[1]": 17}


def _switch_times(changes, output):
    """[(t_s, value)] of every change of one output in the stand-in's change log."""
    out, prev = [], 0
    for t, bits, _, _ in changes:
        b = (bits >> BIT[output]) & 1
        if b != prev:
            out.append((t, bool(b)))
        prev = b
    return out


def _scheduled(out, output):
    """The scheduled tick time of every change of one output (as _switch_times lists them)."""
    times, prev = [], 0
    for (t, bits, _, _), s in zip(out["changes"], out["scheduled"]):
        b = (bits >> BIT[output]) & 1
        if b != prev:
            times.append(s)
        prev = b
    return times


def test_outputs_switch_at_planned_time_minus_lead_on_the_controller(ur_standin, model, bead_traj):
    from pbd_robot.robot import connect_robot, stream
    from pbd_robot.robot.ur import URSettings
    with connect_robot(f"ur://{ur_standin.host}", model, bead_traj.period_s, settings=URSettings(watchdog_s=0.25)) as r:
        rep = stream(r, bead_traj, approval=approved(bead_traj, model), stall_timeout_s=STALL_S,
                     rehearse=rehearse(model))
    assert rep.completed, rep.summary()
    out = json.loads(ur_standin.control("outputs"))
    errors, tick_errors = [], []
    for e in bead_traj.events:
        seen = [(t, s) for (t, v), s in zip(_switch_times(out["changes"], e.output), _scheduled(out, e.output))
                if v == e.value]
        # the arm reaches the place servoJ's lookahead after the stream sent it (output_lag_s)
        planned = rep.stream_start_s + e.t + rep.output_lag_s - e.lead_s
        t_ctrl, t_tick = min(seen, key=lambda ts: abs(ts[0] - planned))
        errors.append(t_ctrl - planned)
        tick_errors.append(t_tick - planned)
    # the end of the stream put both outputs off
    assert out["bits"] == 0
    lat = rep.lateness()
    print(f"controller-side switching error vs planned time - lead [ms]: {np.round(np.array(errors) * 1e3, 3).tolist()} "
          f"(the stand-in's tick on its schedule: {np.round(np.array(tick_errors) * 1e3, 3).tolist()}); "
          f"stream lateness p99 {lat['p99_s'] * 1e3:.2f} ms, max {lat['max_s'] * 1e3:.1f} ms")
    assert rep.output_lag_s == pytest.approx(0.05)
    # The controller applies an output at a control tick: the client aims at the one nearest
    # the planned time (within half a period, 1 ms, plus the tick estimate's error, a few
    # tenths). Judged on the tick's place on the stand-in's schedule, and on when the tick
    # really ran (the stand-in is no real-time process: a late tick is added as measured).
    for e, err, tick_err in zip(bead_traj.events, errors, tick_errors):
        assert abs(tick_err) <= 2e-3, (e, tick_err)
        assert abs(err) <= 2e-3 + max(err - tick_err, 0.0), (e, err)


def test_protective_stop_mid_bead_turns_the_dispenser_off(ur_standin, model, bead_traj):
    from pbd_robot.robot import connect_robot, stream
    from pbd_robot.robot.ur import URSettings
    on, off = bead_traj.events[0], bead_traj.events[-1]
    k_fault = int(0.5 * (on.t + off.t) / bead_traj.period_s)
    injected = {}

    def inject(k, t, dev):
        if k == k_fault and not injected:
            injected["t"] = time.monotonic()
            assert ur_standin.control("protective_stop") == "ok protective stop"

    with connect_robot(f"ur://{ur_standin.host}", model, bead_traj.period_s, settings=URSettings(watchdog_s=0.25)) as r:
        rep = stream(r, bead_traj, approval=approved(bead_traj, model), on_period=inject, stall_timeout_s=STALL_S,
                     rehearse=rehearse(model))
    assert not rep.completed and "protective stop" in rep.cause, rep.summary()
    out = json.loads(ur_standin.control("outputs"))
    assert out["bits"] & 1 == 0                                   # the dispenser is off
    t_off = [t for t, v in _switch_times(out["changes"], "digital_out[0]") if not v][-1]
    # the client puts it off in the period it sees the stop (before stopping the arm)
    assert rep.safe_state_s - rep.fault_seen_s <= bead_traj.period_s
    print(f"protective stop injected; seen by the client {(rep.fault_seen_s - injected['t']) * 1e3:.1f} ms later; "
          f"safe state commanded {(rep.safe_state_s - rep.fault_seen_s) * 1e3:.3f} ms after that, applied on the "
          f"controller {(t_off - rep.safe_state_s) * 1e3:.2f} ms later")
    assert t_off - rep.fault_seen_s <= 0.05
    text = rep.summary()
    assert "digital_out[0] off" in text and "TCP at (" in text
