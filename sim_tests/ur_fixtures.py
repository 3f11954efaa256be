"""Fixtures for the UR controller stand-in: it runs as a subprocess (the ur_rtde
constructors hold the GIL, so a thread of the test process would hang them), on fixed
ports, so tests using it run serially."""

from __future__ import annotations

import pytest

from pbd_robot.sim.ur_controller import PORTS, ControllerProcess, free_loopback_host, ports_free


@pytest.fixture
def ur_standin(tmp_path):
    """A running stand-in (ur5e, protective-stop unlock delay 0.5 s) on a loopback address
    127.0.0.100..199 whose ports are free (``ur_standin.host``: test runs going on at the
    same time, e.g. of other engineers, then do not collide on the fixed ports). Always
    stopped afterwards, also when the test fails; the teardown asserts that the process
    is gone and every port is free."""
    host = free_loopback_host()
    ctl = ControllerProcess(robot="ur5e", host=host, unlock_delay_s=0.5, log_path=tmp_path / "standin.log")
    ctl.start()
    try:
        yield ctl
    finally:
        ctl.stop()
        assert not ctl.running, "controller stand-in still running after stop"
        busy = ports_free(host, PORTS)
        assert not busy, f"ports {busy} still in use after the stand-in stopped"


def rehearse(model):
    """The approach's dry run (stream refuses to approach a real arm without one)."""
    from pbd_robot.dryrun import DryRunSettings, dry_run
    return lambda approach: dry_run(approach, DryRunSettings(tracking=False), model)


def approved(traj, model):
    """The passing dry run of ``traj`` that streaming to a real arm requires."""
    from pbd_robot.dryrun import DryRunSettings, dry_run
    rep = dry_run(traj, DryRunSettings(tracking=False), model)
    assert rep.passed
    return rep
