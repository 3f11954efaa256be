"""The page's dead-man on the UR controller stand-in, in a real headless Chromium: while a
replay runs on ``ur://``, the page's main thread blocked for 0.6 s misses no keep-alive
(they come from a Web Worker) and the replay goes on; the browser killed mid-replay
stops the arm (within 200 ms plus one control period on an idle machine: the bench's
figure; here within a bound that leaves room for a loaded CI machine)."""

import os
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from station_browser import Served, chromium, need_browser, wait_for  # noqa: E402

from pbd_robot.bench.station import (_api, _job, _wait_streaming, jog_standin, planned_program,  # noqa: E402
                                     standin_cell)
from pbd_robot.station.browser import browser_pid  # noqa: E402


def test_busy_page_keeps_the_replay_and_a_killed_browser_stops_it(tmp_path):
    need_browser()
    from pbd_robot.sim.ur_controller import ControllerProcess, free_loopback_host
    served = Served(tmp_path / "data")
    try:
        tcp = standin_cell(served)
        tid = planned_program(served, tmp_path)
        host = free_loopback_host()
        robot = f"ur://{host}"
        with ControllerProcess(robot="ur5e", host=host, unlock_delay_s=0.5, tcp=tcp):
            jog_standin(served, host, tid)
            driver = chromium()
            try:
                driver.get(served.url)
                wait_for(lambda: driver.find_element("id", "message").text == "ready", 120, "the page")
                wait_for(lambda: driver.execute_script("return window.station.deadman.beats") >= 20, 60,
                         "the dead-man worker's keep-alives")
                c = _api(served, "GET", f"/api/replay/confirmation?trajectory_id={tid}&robot={robot}")
                job = _api(served, "POST", "/api/replay",
                           {"trajectory_id": tid, "robot": robot, "stall_limit_ms": 250, "watchdog_ms": 500,
                            "confirm": {"robot": robot, "trajectory_hash": c["trajectory_hash"], "approach": True}})
                _wait_streaming(served, job, 100)
                # the page busy for 0.6 s: three dead-man periods without its main thread
                driver.execute_script("const t = Date.now(); while (Date.now() - t < 600) {}")
                st = _api(served, "GET", "/api/status")
                assert st["job"]["id"] == job["id"] and st["job"]["state"] == "running", st["job"]
                before = st["progress"]["sample"]
                _wait_streaming(served, job, before + 50)           # still streaming
                browser = browser_pid(driver)
                t_kill = time.monotonic()
                os.kill(browser, signal.SIGKILL)
                r = _job(served, job)["result"]
            finally:
                try:
                    driver.quit()
                except Exception:
                    pass
        assert r["state"] == "stopped", r
        assert "page" in r["cause"], r["cause"]
        stopped_ms = (r["stop_called_monotonic_s"] - t_kill) * 1e3
        # the figure (200 ms plus a period) is pbd-robot bench station --standin's, measured with
        # the machine's load beside it; here the bound leaves room for a loaded CI machine, where
        # the service's threads wait for a core
        assert 0 < stopped_ms <= 200 + r["period_ms"] + 800, (stopped_ms, r["cause"])
    finally:
        rc = served.stop()
    assert rc == 0, served.lines
