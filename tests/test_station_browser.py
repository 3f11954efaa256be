"""The newcomer's path through the page alone, in a real headless Chromium against a real
``pbd-robot serve``: open the printed address (the token becomes an HttpOnly, SameSite=Strict
cookie and leaves the address bar), teach on the synthetic rig while the live view and
the path grow, plan, dry-run, replay on the simulated arm, then Stop mid-replay. Each step
asserts what the page shows and takes a screenshot (into docs/ with
PBD_STATION_SCREENSHOTS=docs, else into the test's folder)."""

import os
import time
from pathlib import Path

import pytest

from station_browser import Served, chromium, need_browser
from station_browser import wait_for as _wait

ROOT = Path(__file__).resolve().parent.parent


def _shots(tmp_path):
    return ROOT / "docs" if os.environ.get("PBD_STATION_SCREENSHOTS") == "docs" else tmp_path


def test_newcomer_path_in_a_browser(tmp_path):
    need_browser()
    shots = _shots(tmp_path)
    served = Served(tmp_path / "data")
    driver = chromium()
    try:
        by_id = lambda i: driver.find_element("id", i)           # noqa: E731
        js = driver.execute_script

        def wait_for(fn, timeout_s, what):
            return _wait(fn, timeout_s, what, diag=lambda: f"page: {by_id('state').text!r} {by_id('message').text!r}")

        driver.get(served.url)
        wait_for(lambda: by_id("message").text == "ready", 60, "the page to load")
        assert "token" not in driver.current_url and driver.current_url.rstrip("/") == served.base
        (cookie,) = driver.get_cookies()
        assert cookie["httpOnly"] and cookie["sameSite"] == "Strict"
        assert js("return document.cookie") == ""                     # not readable by scripts
        assert by_id("state").text == "idle"

        # 1 teach: the live view and the path grow; Mark and Process on/off, clicked while the
        # tracker records poses and after the server's keep-alive timeout (5 s) has closed the
        # page's idle connections, record events: the case in which the page's requests hung
        # until the recording ended (the rig's render processes, forked, held those connections
        # open). 8 s of the scripted operator: 241 pairs at 30 fps, every one tracked and recorded.
        by_id("teach-max").send_keys("8")
        by_id("teach-start").click()
        started = time.monotonic()
        wait_for(lambda: by_id("state").text == "teaching", 30, "teaching")
        wait_for(lambda: js("return window.station.stats.frames") >= 5, 300, "live frames in the page")
        wait_for(lambda: int(by_id("samples").text) >= 10, 300, "samples")
        time.sleep(max(0.0, started + 6.0 - time.monotonic()))
        samples_before = int(by_id("samples").text)
        by_id("teach-mark").click()
        wait_for(lambda: js("return window.station.marks") == 1, 20, "the mark's answer")
        by_id("teach-process").click()
        wait_for(lambda: by_id("teach-process").text == "Process off", 20, "process on")
        by_id("teach-process").click()
        wait_for(lambda: by_id("teach-process").text == "Process on", 20, "process off")
        assert by_id("state").text == "teaching"                  # answered during the recording
        assert int(by_id("samples").text) > samples_before        # while poses kept arriving
        assert by_id("reach").text in ("reachable", "edge of reach")
        tip = [float(x) for x in by_id("tip").text.split(",")]
        assert len(tip) == 3 and 100 < abs(tip[0]) + abs(tip[1]) < 1500          # mm, in the base frame
        assert "fps in the page" in by_id("live-stats").text
        wait_for(lambda: by_id("state").text != "teaching" or int(by_id("samples").text) >= 150, 600,
                 "150 samples (a path to see in the screenshot)")
        driver.save_screenshot(str(shots / "station-1-teach.png"))
        wait_for(lambda: by_id("state").text == "taught", 600, "the recording to end")
        result = by_id("teach-result").text
        assert "241 samples, 3 events, 8.0 s (stopped by time limit)" in result, result

        # 2 plan
        by_id("plan").click()
        wait_for(lambda: by_id("state").text == "planned", 300, "the plan")
        assert "trajectory for ur5e" in by_id("plan-result").text
        driver.save_screenshot(str(shots / "station-2-plan.png"))

        # 3 dry run: the verdict and the worst sample; the arm animated along the plan
        by_id("dryrun").click()
        wait_for(lambda: by_id("state").text == "rehearsed", 120, "the dry run")
        assert by_id("verdict").text == "PASSED"
        assert "worst sample" in by_id("dryrun-result").text
        by_id("animate").click()
        driver.save_screenshot(str(shots / "station-3-dry-run.png"))

        # 4 replay on the simulated arm, with live progress; executed against planned afterwards
        by_id("replay").click()
        wait_for(lambda: by_id("state").text in ("replaying", "done"), 60, "the replay to start")
        wait_for(lambda: by_id("state").text == "done", 180, "the replay to complete")
        assert "completed" in by_id("replay-result").text
        assert "sample" in by_id("progress-text").text
        assert js("return window.station.run.executed_m.length") > 5
        driver.save_screenshot(str(shots / "station-4-replay.png"))

        # 5 Stop mid-replay (slowed down so that there is a middle)
        speed = by_id("replay-speed")
        speed.clear()
        speed.send_keys("0.1")
        done_text = by_id("progress-text").text               # the completed replay's last progress
        by_id("replay").click()
        wait_for(lambda: by_id("state").text == "replaying" and "sample" in by_id("progress-text").text
                 and js("return window.station.phase") == "replaying", 60, "the slowed replay to stream")
        wait_for(lambda: by_id("progress-text").text != done_text
                 and 5 < float(by_id("progress-bar").get_attribute("style").split("width:")[1].split("%")[0]) < 95,
                 120, "some progress of this replay")
        by_id("stop").click()
        wait_for(lambda: by_id("state").text == "stopped", 60, "the stop")
        text = by_id("replay-result").text
        assert "STOPPED" in text and "Stop pressed" in text, text
        # the arm was told to stop in the first control period after the request reached the service
        periods = int(text.split(" ms after the request, after ")[1].split(" control")[0])
        assert periods <= 1, text
        driver.save_screenshot(str(shots / "station-5-stop.png"))
    finally:
        driver.quit()
        rc = served.stop()
    assert rc == 0, served.lines
