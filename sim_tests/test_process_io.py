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


def _applied(out, output):
    """(applied, scheduled tick, package arrival, value) of every change of one output."""
    res, prev = [], 0
    for (t, bits, _, _), s, a in zip(out["changes"], out["scheduled"], out["arrived"]):
        b = (bits >> BIT[output]) & 1
        if b != prev:
            res.append((t, s, a, bool(b)))
        prev = b
    return res


def test_outputs_switch_at_planned_time_minus_lead_on_the_controller(ur_standin, model, bead_traj):
    from pbd_robot.robot import connect_robot, stream
    from pbd_robot.robot.ur import URSettings
    with connect_robot(f"ur://{ur_standin.host}", model, bead_traj.period_s, settings=URSettings(watchdog_s=0.25)) as r:
        rep = stream(r, bead_traj, approval=approved(bead_traj, model), stall_timeout_s=STALL_S,
                     rehearse=rehearse(model))
    assert rep.completed, rep.summary()
    out = json.loads(ur_standin.control("outputs"))
    dt = bead_traj.period_s
    rows = []
    sent = {o.why: rep.stream_start_s + o.sent_s for o in rep.outputs}
    sent_late = {o.why: o.sent_s - o.due_s for o in rep.outputs if o.due_s is not None}
    for e in bead_traj.events:
        # the arm reaches the place servoJ's lookahead after the stream sent it (output_lag_s)
        planned = rep.stream_start_s + e.t + rep.output_lag_s - e.lead_s
        t_app, t_tick, t_arr, _ = min((c for c in _applied(out, e.output) if c[3] == e.value),
                                      key=lambda c: abs(c[0] - planned))
        # the tick nearest the planned time, on the stand-in's schedule (which it shifts when
        # it falls far behind: the grid of the tick that applied it)
        aimed = t_tick + round((planned - t_tick) / dt) * dt
        rows.append((e, t_app - planned, t_tick - planned, t_arr - aimed, t_tick - aimed, t_app - aimed,
                     t_arr - sent[e.name], sent_late[e.name]))
    assert out["bits"] == 0                          # the end of the stream put both outputs off
    lat = rep.lateness()
    print("controller-side switching error vs planned time - lead [ms]: "
          f"{[round(r[1] * 1e3, 3) for r in rows]} (the stand-in's tick on its schedule: "
          f"{[round(r[2] * 1e3, 3) for r in rows]}; package arrival from the aimed tick: "
          f"{[round(r[3] * 1e3, 3) for r in rows]}; transit {[round(r[6] * 1e3, 3) for r in rows]}; sent late by {[round(r[7] * 1e3, 3) for r in rows]}); stream lateness p99 {lat['p99_s'] * 1e3:.2f} ms, "
          f"max {lat['max_s'] * 1e3:.1f} ms")
    assert rep.output_lag_s == pytest.approx(0.05)
    # The controller applies an output at the first control tick after its package arrives
    # (the stand-in's model of it: checked), and the client aims at the last tick that
    # starts at most its guard after the planned time: from a period before it until the
    # guard after, plus the error of its tick estimate (the package transit it assumes
    # against the stand-in's, a tenth or two), so within 2 ms. A package this loaded machine
    # sent late (over 0.5 ms after its time: a pause) or carried for more than a millisecond
    # (sent -> arrived) may land later: measured, excused.
    guard = URSettings().output_guard_s
    for e, err, tick_err, arrived, landed, ran, transit, send_late in rows:
        assert landed - dt < arrived + 1e-4 and arrived <= ran + 1e-4, (e, arrived, landed, ran)
        if transit <= 1e-3 and send_late <= 0.5e-3:
            assert -2e-3 <= tick_err <= guard + 3e-4, (e, tick_err)
            assert abs(err) <= 2e-3 + max(err - tick_err, 0.0), (e, err)    # + a late tick of the stand-in's


def test_protective_stop_mid_bead_turns_the_dispenser_off(ur_standin, model, bead_traj):
    """A protective stop injected on the stand-in between process_on and process_off: the
    client commands the safe state in the period it sees the stop, the stand-in's own
    output bit goes off at its first tick after that command arrived, and the report says
    so with where the TCP was."""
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
    t_off, t_tick, t_arr, _ = [c for c in _applied(out, "digital_out[0]") if not c[3]][-1]
    dt = bead_traj.period_s
    # the client puts it off in the period it sees the stop (before stopping the arm), the
    # controller at its first tick after the command arrived
    assert rep.safe_state_s - rep.fault_seen_s <= dt
    assert t_arr <= t_tick + 1e-4 and t_tick - dt < t_arr + 1e-4, (t_arr, t_tick)
    print(f"protective stop injected; seen by the client {(rep.fault_seen_s - injected['t']) * 1e3:.1f} ms later; "
          f"safe state commanded {(rep.safe_state_s - rep.fault_seen_s) * 1e3:.3f} ms after that, applied on the "
          f"controller {(t_off - rep.safe_state_s) * 1e3:.2f} ms later")
    assert t_off - rep.fault_seen_s <= 0.05                      # (a loaded machine may carry it late)
    text = rep.summary()
    assert "digital_out[0] off" in text and "TCP at (" in text


def test_bench_process_io_states_the_clock_only_loops_share_beside_the_switches(tmp_path, capsys):
    """``pbd-robot bench process-io``: every switch found on the stand-in's bits, and the
    yardstick measured beside the stream, in its span: a clock-only loop's periods (about
    one per period of the stream) and its share late by more than 2 ms, printed next to the
    switches' share more than 2 ms off."""
    from pbd_robot.cli import main
    from pbd_robot.sim.ur_controller import free_loopback_host
    out = tmp_path / "pio.json"
    assert main(["bench", "process-io", "--duration-s", "2", "--host", free_loopback_host(), "--out", str(out)]) == 0
    res = json.loads(out.read_text())["results"]
    assert res["missing"] == 0 and res["switches"] >= 10
    beside = res["clock_only_beside"]
    streamed = res["stream_lateness"]["periods"]
    assert 0.8 * streamed <= beside["periods"] <= streamed + 2
    assert 0.0 <= beside["late_over_2ms"] <= 1.0 and beside["p50_s"] >= 0.0
    assert res["off_over_2ms"] == pytest.approx(1.0 - res["within_2ms"])
    text = capsys.readouterr().out
    assert "clock-only loop beside the stream: periods late by more than 2 ms" in text and "more than 2 ms off" in text


def test_clock_only_loop_beside_measures_its_own_periods_in_a_span():
    """The yardstick's loop runs in a process of its own on its period; lateness(span) are
    the periods that started in that span, none late by more than a few ms on an idle
    wait (a loaded machine may delay some: the bound is loose)."""
    from pbd_robot.bench.controller import ClockOnlyBeside
    with ClockOnlyBeside(0.002) as beside:
        t0 = time.monotonic()
        time.sleep(0.5)
        t1 = time.monotonic()
    late = beside.lateness(t0, t1)
    periods = (t1 - t0) / 0.002                   # the sleep may last longer than asked
    assert 0.6 * periods <= len(late) <= periods + 1 and np.all(late >= 0.0)
    assert len(beside.lateness(t1 + 1.0, t1 + 2.0)) == 0
