"""``pbd-robot bench station``: the operator's station, measured through a real
``pbd-robot serve`` process.

1. **Live view**, in a headless Chromium showing the page while teaching on the synthetic
   rig: frames shown per second in the page, and the latency from the moment a frame pair
   arrived from the source to the moment the page has drawn it (the page's clock and the
   station's are this computer's). Yardsticks in the same run: the source's own rate (the
   pairs the synthetic rig delivered per second: the page cannot show more) and the
   tracker's; and where the CPU went, per frame shown: the station process, the rig's
   render processes, Chromium.
2. **Stop** mid-replay on the simulated arm (and with ``--standin`` through the UR
   controller stand-in and ur_rtde): control periods between the request reaching the
   service and the arm's stop call (1 at most by construction), and the same in wall time.
3. With ``--standin``: the keep-alive dead-man, time from the last keep-alive to the stop
   call (200 ms by design), and the page killed mid-replay: time from the kill to the stop.
"""

from __future__ import annotations

import json
import os
import signal
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

from . import format_table, write_results


def _api(served, method, path, body=None, timeout=300):
    data = None if body is None else (body if isinstance(body, bytes) else json.dumps(body).encode())
    req = urllib.request.Request(served.base + path, method=method, data=data,
                                 headers={"Authorization": f"Bearer {served.token}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return json.load(r)


def _job(served, job, timeout=600):
    return _api(served, "GET", f"/api/jobs/{job['id']}?wait_s={timeout}", timeout=timeout + 10)


class KeepAlive:
    """Keep-alives every 20 ms over the events WebSocket (as the page sends them) from a
    thread of their own, until stopped; the connection stays open until closed."""

    def __init__(self, served):
        import threading
        from websockets.sync.client import connect
        self.ws = connect(served.base.replace("http://", "ws://") + "/api/events",
                          additional_headers={"Authorization": f"Bearer {served.token}"}, proxy=None)
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop_event.wait(0.02):
            self.ws.send('{"type": "keepalive"}')
            try:
                while True:
                    self.ws.recv(timeout=0)          # drain the station's messages
            except TimeoutError:
                pass

    def stop(self):
        self.stop_event.set()
        self.thread.join(10)

    def close(self):
        self.stop()
        self.ws.close()


def _wait_streaming(served, job, min_sample=100, timeout_s=120):
    deadline = time.monotonic() + timeout_s
    while True:
        st = _api(served, "GET", "/api/status")
        p = st["progress"]
        if p and p.get("sample", 0) >= min_sample:
            return
        if st["job"]["id"] != job["id"] or st["job"]["state"] != "running":
            raise RuntimeError(f"the replay ended before streaming: {st['job']['result'].get('cause') or st['job']['error']}")
        if time.monotonic() > deadline:
            raise RuntimeError("the replay did not stream")
        time.sleep(0.05)


def _truth_demo(path: Path, holes: int = 3, seed: int = 4) -> Path:
    from ..demonstration import DemoRecorder
    from ..sim.operator import hole_task
    script = hole_task(holes=holes, seed=seed)
    t = np.arange(int(script.duration_s * 30)) / 30.0
    with DemoRecorder(path, {"source": "scripted operator, true poses"}) as rec:
        for tk, Tk in zip(t, script.T_cam_tool(t)):
            rec.add(tk, Tk, markers=5, residual_m=1e-4, reproj_px=0.1)
    return path


def standin_cell(served) -> str:
    """Make the station's cell one a UR arm may replay on: its hand-eye file becomes the
    synthetic cell's true calibration recorded as measured with the tool on the flange (method ``robot-held-tool``; the
    controller stand-in IS the synthetic cell, so it is the right calibration for it), and
    the TCP the stand-in must report active (its T_flange_tool) is returned as
    ``X,Y,Z,RX,RY,RZ`` [m, rad] for ``ControllerProcess(tcp=...)``."""
    from ..geometry import rotvec_from_matrix
    from ..handeye_files import load_handeye
    from ..resources import packaged_file
    shipped = packaged_file("calib", "handeye.yaml")
    text = shipped.read_text().replace("method: synthetic-truth", "method: robot-held-tool", 1)
    _api(served, "PUT", "/api/cell/files/handeye", text.encode())
    T = load_handeye(shipped).T_flange_tool
    return ",".join(f"{x:.12g}" for x in list(T[:3, 3]) + list(rotvec_from_matrix(T[:3, :3])))


def planned_program(served, folder: Path) -> int:
    """Upload a demonstration of true poses (3 holes) and plan it with the cell's files; the
    trajectory id."""
    pid = _api(served, "POST", "/api/programs")["program_id"]
    demo = _truth_demo(folder / "truth.jsonl")
    did = _api(served, "POST", f"/api/programs/{pid}/demonstrations", demo.read_bytes())["id"]
    return _job(served, _api(served, "POST", "/api/plan", {"demonstration_id": did}))["result"]["trajectory_id"]


def jog_standin(served, host: str, tid: int, offset_rad: float = 0.05) -> None:
    """Move the stand-in's arm (as an operator jogs it at the pendant) to ``offset_rad``
    from the first sample of trajectory ``tid`` on the base joint: the replay then begins
    with a short approach (from the stand-in's home the approach to the planned
    configuration passes close to a shoulder singularity, which its dry run refuses)."""
    from ..kinematics import load_robot
    from ..robot import connect_robot
    tv = _api(served, "GET", f"/api/trajectories/{tid}")
    q = np.array(tv["q_rad"][0])
    q[0] += offset_rad
    with connect_robot(f"ur://{host}", load_robot(tv["robot"]), 0.002) as arm:
        for _ in range(3):       # a loaded machine: the stand-in may not take the first move
            arm.move_joint(q, 1.0, 2.0)
            off = float(np.abs(arm.joint_positions() - q).max())
            if off < 1e-3:
                return
            time.sleep(0.5)
        raise RuntimeError(f"jogging the stand-in at {host} failed: its arm is {off:.4f} rad from the target "
                           f"(state {arm.state().value}, fault {arm.fault()!r})")


def _cpu_s(pid: int) -> float:
    """CPU time [s] (user + system) a process has used so far (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _tree(pid: int) -> list[int]:
    """``pid`` and all its descendants."""
    from ..station.browser import children
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children(p)
    return out


def _cpu_parts(served, driver) -> dict:
    """CPU time so far [s] of the station process (tracking, drawing, encoding, the
    WebSockets), its children (the rig's render processes) and Chromium (all processes)."""
    from ..station.browser import browser_pid
    station = served.proc.pid
    return {"station": _cpu_s(station), "rig": sum(_cpu_s(p) for p in _tree(station) if p != station),
            "chromium": sum(_cpu_s(p) for p in _tree(browser_pid(driver)))}


def _live(served, seconds: float, supersample: int = 2, every_pair: bool = True) -> dict:
    from ..station.browser import chromium, wait_for
    driver = chromium()
    try:
        driver.get(served.url)
        wait_for(lambda: driver.find_element("id", "message").text == "ready", 120, "the page")
        job = _api(served, "POST", "/api/teach/start", {"supersample": supersample, "every_pair": every_pair})
        wait_for(lambda: (driver.execute_script("return window.station.stats.lastMeta") or {}).get("fps", 0) > 0,
                 300, "the first tracked frames")
        st0 = driver.execute_script("return window.station.stats")
        cpu0 = _cpu_parts(served, driver)
        t0 = time.monotonic()
        time.sleep(seconds)
        st = driver.execute_script("return window.station.stats")
        wall = time.monotonic() - t0
        cpu = {k: v - cpu0[k] for k, v in _cpu_parts(served, driver).items()}
        meta, meta0 = st["lastMeta"], st0["lastMeta"]
        _api(served, "POST", "/api/teach/stop")
        done = _job(served, job)
        shown = st["frames"] - st0["frames"]
        lat = np.array(st["latencyMs"][-shown:]) if shown > 0 else np.array([np.nan])
        return {"page_fps": shown / wall, "source_fps": (meta["frame"] - meta0["frame"]) / wall,
                "tracker_fps": float(meta["fps"]), "supersample": supersample, "every_pair": every_pair,
                "latency_ms_p50": float(np.nanpercentile(lat, 50)), "latency_ms_p95": float(np.nanpercentile(lat, 95)),
                "latency_ms_max": float(np.nanmax(lat)), "frames_shown": int(shown), "seconds": wall,
                "overlay_age_frames": meta.get("overlay_age_frames"),
                "tracked_fps": (meta["samples"] - meta0["samples"]) / wall,
                "cpu_ms_per_frame_shown": {k: 1e3 * v / max(shown, 1) for k, v in cpu.items()},
                "rig_cpu_ms_per_pair": 1e3 * cpu["rig"] / max(meta["frame"] - meta0["frame"], 1),
                "cpu_cores_used": sum(cpu.values()) / wall,
                "skipped_pairs": meta.get("skipped_pairs", 0) - meta0.get("skipped_pairs", 0),
                "recorded_samples": done["result"].get("samples"), "tracked_frames": done["result"].get("frames"),
                "skipped_frames": done["result"].get("skipped_frames")}
    finally:
        driver.quit()


def _stops(served, tid: int, robot: str, n: int, rng, extra=None) -> list[dict]:
    out = []
    for _ in range(n):
        body = {"trajectory_id": tid, "robot": robot, **(extra or {})}
        alive = None
        if robot != "sim":
            c = _api(served, "GET", f"/api/replay/confirmation?trajectory_id={tid}&robot={robot}")
            body["confirm"] = {"robot": robot, "trajectory_hash": c["trajectory_hash"], "approach": True}
            alive = KeepAlive(served)
        try:
            job = _api(served, "POST", "/api/replay", body)
            _wait_streaming(served, job, 1)
            time.sleep(float(rng.uniform(0.3, 1.0)))
            _api(served, "POST", "/api/stop")
            r = _job(served, job)["result"]
        finally:
            if alive is not None:
                alive.close()
        out.append({"periods": r["stop_periods"], "latency_ms": r["stop_latency_ms"], "cause": r["cause"]})
    return out


def _deadman(served, tid: int, host: str, n: int) -> list[float]:
    out = []
    robot = f"ur://{host}"
    for _ in range(n):
        c = _api(served, "GET", f"/api/replay/confirmation?trajectory_id={tid}&robot={robot}")
        alive = KeepAlive(served)
        try:
            job = _api(served, "POST", "/api/replay", {"trajectory_id": tid, "robot": robot, "stall_limit_ms": 250,
                                                       "watchdog_ms": 500,
                                                       "confirm": {"robot": robot, "trajectory_hash": c["trajectory_hash"],
                                                                   "approach": True}})
            _wait_streaming(served, job, 200)
            alive.stop()                          # silence, the connection open
            r = _job(served, job)["result"]
        finally:
            alive.close()
        if "keep-alive" not in r["cause"]:
            raise RuntimeError(f"stopped for another reason: {r['cause']}")
        out.append((r["stop_called_monotonic_s"] - r["last_keepalive_monotonic_s"]) * 1e3)
    return out


def _page_killed(served, tid: int, host: str) -> float:
    from ..station.browser import browser_pid, chromium, wait_for
    robot = f"ur://{host}"
    driver = chromium()
    try:
        driver.get(served.url)
        wait_for(lambda: driver.find_element("id", "message").text == "ready", 120, "the page")
        c = _api(served, "GET", f"/api/replay/confirmation?trajectory_id={tid}&robot={robot}")
        job = _api(served, "POST", "/api/replay", {"trajectory_id": tid, "robot": robot, "stall_limit_ms": 250, "watchdog_ms": 500,
                                                   "confirm": {"robot": robot, "trajectory_hash": c["trajectory_hash"],
                                                               "approach": True}})
        _wait_streaming(served, job, 200)
        browser = browser_pid(driver)
        t_kill = time.monotonic()
        os.kill(browser, signal.SIGKILL)
        r = _job(served, job)["result"]
        return (r["stop_called_monotonic_s"] - t_kill) * 1e3, r["cause"]
    finally:
        try:
            driver.quit()
        except Exception:
            pass


def run(live_s: float = 20.0, stops: int = 10, standin: bool = False, output=None, seed: int = 0,
        supersample: int = 2, every_pair: bool = True) -> dict:
    from ..station.browser import Served, browser_missing
    rng = np.random.default_rng(seed)
    load = os.getloadavg()
    results: dict = {"load_average_1min": load[0], "cpus": os.cpu_count()}
    rows = []
    def section(name, fn):
        """Run one measurement; a failure is reported as such, and the others still run."""
        try:
            return fn()
        except Exception as e:
            results[name] = {"failed": f"{type(e).__name__}: {e}"}
            rows.append((name, "FAILED", f"{type(e).__name__}: {str(e)[:120]}"))
            return None

    with tempfile.TemporaryDirectory(prefix="pbd-bench-station-") as tmp:
        tmp = Path(tmp)
        served = Served(tmp / "data")
        try:
            why = browser_missing()
            if why:
                results["live"] = {"skipped": why}
            else:
                live = section("live", lambda: _live(served, live_s, supersample, every_pair))
                if live:
                    results["live"] = live
                    rows.append(("live view: frames shown in the page", f"{live['page_fps']:.1f} /s",
                                 f"{live['page_fps'] / max(live['source_fps'], 1e-9):.2f} x the source's "
                                 f"{live['source_fps']:.1f} /s (supersample {supersample}"
                                 f"{', every pair tracked' if every_pair else ', the tracker takes the newest pair'}); "
                                 f"tracker {live['tracked_fps']:.1f} /s, {live['skipped_pairs']} pairs skipped"))
                    rows.append(("live view: frame read -> drawn in the page", f"p50 {live['latency_ms_p50']:.0f} ms",
                                 f"p95 {live['latency_ms_p95']:.0f}, max {live['latency_ms_max']:.0f} ms"))
                    c = live["cpu_ms_per_frame_shown"]
                    rows.append(("live view: CPU per frame shown", f"{sum(c.values()):.0f} ms",
                                 f"station (tracking, drawing, encoding, WebSockets) {c['station']:.0f}, rig's render "
                                 f"processes {c['rig']:.0f} ({live['rig_cpu_ms_per_pair']:.0f} per pair), Chromium "
                                 f"{c['chromium']:.0f} ms; {live['cpu_cores_used']:.2f} of {os.cpu_count()} cores"))
            tcp = standin_cell(served)
            tid = planned_program(served, tmp)
            sim = section("stop_sim", lambda: _stops(served, tid, "sim", stops, rng))
            if sim:
                results["stop_sim"] = sim
                rows.append(_stop_row("Stop on SimRobot", sim))
            if standin:
                from ..sim.ur_controller import ControllerProcess, free_loopback_host
                host = free_loopback_host()
                with ControllerProcess(robot="ur5e", host=host, unlock_delay_s=0.5, tcp=tcp):
                    jog_standin(served, host, tid)
                    ur = section("stop_standin", lambda: _stops(served, tid, f"ur://{host}", stops, rng,
                                                                 {"stall_limit_ms": 250, "watchdog_ms": 500}))
                    if ur:
                        results["stop_standin"] = ur
                        rows.append(_stop_row("Stop through the stand-in", ur))
                    dm = section("deadman_ms", lambda: _deadman(served, tid, host, max(3, stops // 3)))
                    if dm:
                        results["deadman_ms"] = dm
                        rows.append(("keep-alives stop -> stop call", f"median {np.median(dm):.0f} ms",
                                     f"max {max(dm):.0f} ms (200 ms by design) over {len(dm)}"))
                    if not why:
                        killed = section("page_killed", lambda: _page_killed(served, tid, host))
                        if killed:
                            ms, cause = killed
                            results["page_killed"] = {"ms": ms, "cause": cause}
                            rows.append(("page killed -> stop call", f"{ms:.1f} ms", cause))
        finally:
            served.stop()
    print(format_table(f"station (pbd-robot serve), load average {load[0]:.1f} on {os.cpu_count()} cores",
                       ("what", "figure", "detail"), rows))
    path = write_results("station", results, output)
    print(f"wrote {path}")
    return results


def _stop_row(name, trials):
    periods = [t["periods"] for t in trials]
    lat = np.array([t["latency_ms"] for t in trials])
    return (f"{name}: periods from request to stop", f"max {max(periods)} of {len(trials)} trials",
            f"wall time p50 {np.median(lat):.1f} ms, max {lat.max():.1f} ms (period 2 ms)")
