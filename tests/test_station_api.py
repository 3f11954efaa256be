"""The station's JSON API end to end, as a script would use it: teach on the synthetic rig
(with a waypoint mark and process on/off), plan with the CLI's settings, dry-run, replay
on the simulated arm, Stop mid-replay, the speed override; what each step stored."""

import json
import time

import numpy as np
import pytest

from station_fixtures import BEARER, ORIGIN, client, make_station, ws

from pbd_robot.demonstration import DemoRecorder, read_demo
from pbd_robot.export import load_trajectory
from pbd_robot.sim.operator import hole_task


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    st, app = make_station(tmp_path_factory.mktemp("station"), sim_workers=1)
    yield st, app
    st.close()


def _wait(c, job, timeout_s=600):
    j = c.get(f"/api/jobs/{job['id']}", params={"wait_s": timeout_s}).json()
    assert j["state"] in ("done", "stopped"), j
    return j


def _truth_demo(path, holes=2, seed=4):
    """A demonstration of the scripted operator's true tool poses at 30 Hz (no rendering)."""
    script = hole_task(holes=holes, seed=seed)
    t = np.arange(int(script.duration_s * 30)) / 30.0
    T = script.T_cam_tool(t)
    with DemoRecorder(path, {"source": "scripted operator, true poses"}) as rec:
        for tk, Tk in zip(t, T):
            rec.add(tk, Tk, markers=5, residual_m=1e-4, reproj_px=0.1)
    return path


def test_teach_plan_dry_run_replay(station):
    st, app = station
    c = client(app, headers=BEARER)
    job = c.post("/api/teach/start", json={"holes": 1, "max_duration_s": 1.2, "seed": 2, "every_pair": True}).json()
    assert job["kind"] == "teach"
    # a second job is refused while one runs
    assert c.post("/api/plan", json={"demonstration_id": 1}).status_code in (400, 409)
    # the live view: the newest pair as JPEG after its meta; the next one when asked for
    import cv2
    with c.websocket_connect(ws("/api/live"), headers={"origin": ORIGIN}) as live:
        numbers = []
        for _ in range(3):
            meta = live.receive_json()
            image = cv2.imdecode(np.frombuffer(live.receive_bytes(), np.uint8), cv2.IMREAD_COLOR)
            assert meta["type"] == "frame" and image is not None and image.shape[1] == 480 * 2      # a quarter
            assert meta["read_unix_s"] <= meta["encoded_unix_s"] <= meta["sent_unix_s"]
            numbers.append(meta["frame"])
            live.send_text("next")
        assert numbers == sorted(set(numbers))
    c.post("/api/teach/mark")
    assert c.post("/api/teach/process", json={"on": True}).json()["event"] == "process_on"
    n0 = len(c.get("/api/teach/path").json()["points_m"])
    t0 = time.monotonic()
    while len(c.get("/api/teach/path").json()["points_m"]) < n0 + 3:      # a few samples later
        assert time.monotonic() - t0 < 300
        time.sleep(0.1)
    assert c.post("/api/teach/process", json={"on": False}).json()["event"] == "process_off"
    taught = _wait(c, job)["result"]
    # every_pair: every pair of the rig is tracked and recorded (37 in 1.2 s at 30 fps)
    assert taught["samples"] >= 30 and taught["skipped_frames"] == 0 and taught["stopped_by"] == "time limit"
    demo_file = st.store.root / "programs" / str(taught["program_id"]) / taught["file"]
    read = read_demo(demo_file)
    names = [name for _, name in read.demo.events]
    assert names.count("mark") == 1 and names.index("process_on") < names.index("process_off")
    row = st.store.one("SELECT * FROM demonstrations WHERE id = ?", (taught["demonstration_id"],))
    assert row["state"] == "complete" and row["samples"] == taught["samples"] == len(read.demo)
    # the path the page draws as it grows: base frame, one point per tracked sample
    assert len(c.get("/api/teach/path").json()["points_m"]) == taught["samples"]

    planned = _wait(c, c.post("/api/plan", json={"demonstration_id": taught["demonstration_id"],
                                                 "options": {"speed": 0.5}}).json())["result"]
    traj = load_trajectory(st.store.root / "programs" / str(taught["program_id"]) / planned["file"])
    assert traj.trajectory_hash == planned["trajectory_hash"]
    assert c.post("/api/plan", json={"demonstration_id": 1, "options": {"spede": 1}}).status_code == 400
    assert c.post("/api/plan", json={"demonstration_id": 1, "options": {"speed": 2}}).status_code == 400

    rehearsed = _wait(c, c.post("/api/dry-run", json={"trajectory_id": planned["trajectory_id"]}).json())["result"]
    assert rehearsed["passed"]
    view = c.get(f"/api/dry-runs/{rehearsed['dry_run_id']}").json()
    assert view["passed"] and view["worst"] is not None
    tv = c.get(f"/api/trajectories/{planned['trajectory_id']}").json()
    assert len(tv["q_rad"][0]) == 6 and len(tv["taught_m"]) > 10 and len(tv["planned_m"]) > 10
    anim = c.get(f"/api/trajectories/{planned['trajectory_id']}/animation").json()
    assert len(anim["links_m"][0]) == 8 and anim["sample"][-1] == len(traj) - 1

    with c.websocket_connect(ws("/api/events"), headers={"origin": ORIGIN}) as events:
        assert events.receive_json()["type"] == "status"
        job = c.post("/api/replay", json={"trajectory_id": planned["trajectory_id"], "robot": "sim"}).json()
        seen = []
        while True:
            m = events.receive_json()
            if m["type"] == "replay" and m.get("phase") == "streaming":
                seen.append(m["sample"])
            if m["type"] == "job" and m["job"]["id"] == job["id"] and m["job"]["state"] != "running":
                break
    done = _wait(c, job)["result"]
    assert done["state"] == "completed" and done["completed"]
    assert seen and seen[-1] == len(traj) - 1 and seen == sorted(seen)        # live progress, in order
    run = c.get(f"/api/runs/{done['run_id']}").json()
    assert run["state"] == "completed" and len(run["q_rad"]) > 5
    assert np.abs(np.array(run["q_rad"]) - np.array(run["q_plan_rad"])).max() < 0.01
    program = c.get(f"/api/programs/{taught['program_id']}").json()
    assert [len(program[k]) for k in ("demonstrations", "trajectories", "runs")] == [1, 1, 1]
    assert len(program["dry_runs"]) == 2        # the dry run asked for, and the replay's own of the same hash
    # the files are downloadable by name
    r = c.get(f"/api/programs/{taught['program_id']}/files/{planned['file']}")
    assert r.status_code == 200 and json.loads(r.content)["trajectory_hash"] == traj.trajectory_hash


def test_stop_mid_replay_within_one_period_and_override(station, tmp_path):
    st, app = station
    c = client(app, headers=BEARER)
    pid = c.post("/api/programs").json()["program_id"]
    demo = _truth_demo(tmp_path / "truth.jsonl")
    did = c.post(f"/api/programs/{pid}/demonstrations", content=demo.read_bytes()).json()["id"]
    planned = _wait(c, c.post("/api/plan", json={"demonstration_id": did}).json())["result"]
    assert planned["duration_s"] > 3.0
    job = c.post("/api/replay", json={"trajectory_id": planned["trajectory_id"], "robot": "sim"}).json()
    # wait until it streams, slow it down, then stop it
    t0 = time.monotonic()
    while not (st.progress or {}).get("sample"):
        assert time.monotonic() - t0 < 120
        time.sleep(0.05)
    time.sleep(1.0)
    assert c.put("/api/override", json={"value": 0.4}).json()["value"] == 0.4
    assert c.put("/api/override", json={"value": 1.5}).status_code == 400
    time.sleep(0.8)
    c.post("/api/stop")
    res = _wait(c, job)["result"]
    assert res["state"] == "stopped" and not res["completed"] and "Stop" in res["cause"]
    # the stop call reached the arm in the first control period after the request reached the
    # service (in wall time that is one period plus whatever this shared machine pauses us)
    assert res["stop_periods"] is not None and res["stop_periods"] <= 1, res
    assert res["stop_latency_ms"] is not None and res["stop_latency_ms"] < 1000, res
    traj = load_trajectory(st.store.root / "programs" / str(pid) / planned["file"])
    assert 0 < res["stopped_at"] < len(traj) - 1
    run = c.get(f"/api/runs/{res['run_id']}").json()
    assert run["state"] == "stopped"
    # the override slowed the arm: fewer samples than periods streamed after it
    steps = np.diff(np.array(run["t_s"]))
    assert steps.min() < 0.8 * steps.max()


def test_teach_with_the_tracker_taking_the_newest_pair(station):
    """every_pair false: the tracker takes the newest pair, as from cameras, the rig at most
    2 ahead of it; the pair it had no time for is counted (in the live view's meta too),
    none is recorded twice."""
    st, app = station
    c = client(app, headers=BEARER)
    job = c.post("/api/teach/start", json={"holes": 1, "max_duration_s": 0.6, "seed": 2, "every_pair": False}).json()
    with c.websocket_connect(ws("/api/live"), headers={"origin": ORIGIN}) as live:
        meta = {}
        while "skipped_pairs" not in meta:          # the frames before the tracker's first result have none
            meta = live.receive_json()
            live.receive_bytes()
            live.send_text("next")
    taught = _wait(c, job)["result"]
    assert 0 <= meta["skipped_pairs"] <= taught["skipped_frames"]
    assert taught["stopped_by"] == "time limit" and taught["samples"] >= 2
    assert taught["samples"] <= taught["frames"]
    # 0.6 s at 30 fps from the first pair read: 19 pairs, and at most one skipped before it
    assert taught["frames"] + taught["skipped_frames"] <= 20
    assert taught["skipped_frames"] <= taught["frames"]              # the rig renders at most 2 pairs ahead
    read = read_demo(st.store.root / "programs" / str(taught["program_id"]) / taught["file"])
    assert len(read.demo) == taught["samples"] and np.all(np.diff(read.demo.times) > 0)
