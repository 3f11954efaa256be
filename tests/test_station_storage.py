"""The station's storage: WAL journal, migrations by schema version (an older database is
brought up step by step and keeps its rows), refusal of a newer one, recovery marks after
a crash, names and paths that cannot leave the data folder."""

import sqlite3

import numpy as np
import pytest

from pbd_robot.demonstration import DemoRecorder

from pbd_robot.errors import InputError
from pbd_robot.station.storage import MIGRATIONS, SCHEMA_VERSION, Store, safe_name


def test_fresh_database_is_wal_at_the_newest_schema(tmp_path):
    s = Store(tmp_path)
    assert s.schema_version() == SCHEMA_VERSION == MIGRATIONS[-1][0]
    assert s.migrated_from == 0
    assert s.one("PRAGMA journal_mode")["journal_mode"] == "wal"
    tables = {r["name"] for r in s.query("SELECT name FROM sqlite_master WHERE type = 'table'")}
    assert {"cell_files", "programs", "demonstrations", "trajectories", "dry_runs", "runs"} <= tables
    s.close()


def test_older_database_is_migrated_step_by_step(tmp_path):
    s = Store(tmp_path, migrations=MIGRATIONS[:1])          # a station of schema version 1
    assert s.schema_version() == 1
    pid = s.execute("INSERT INTO programs (name, cell, created_s) VALUES ('p', 'default', 0)")
    tid = s.execute("INSERT INTO trajectories (program_id, path, trajectory_hash, settings, duration_s, created_s) "
                    "VALUES (?, 'x.json', 'abc', '{}', 1.0, 0)", (pid,))
    s.execute("INSERT INTO runs (trajectory_id, trajectory_hash, robot, speed, started_s, state) "
              "VALUES (?, 'abc', 'sim', 1.0, 0, 'completed')", (tid,))
    cols = {r["name"] for r in s.query("PRAGMA table_info(runs)")}
    assert "dry_run_id" not in cols
    s.close()
    s = Store(tmp_path)                                         # this version opens it
    assert s.migrated_from == 1 and s.schema_version() == SCHEMA_VERSION
    assert "dry_run_id" in {r["name"] for r in s.query("PRAGMA table_info(runs)")}
    assert s.one("SELECT state FROM runs")["state"] == "completed"          # rows kept
    s.close()


def test_failed_migration_leaves_the_old_version(tmp_path):
    Store(tmp_path, migrations=MIGRATIONS[:1]).close()
    broken = MIGRATIONS[:1] + ((2, "ALTER TABLE runs ADD COLUMN a INTEGER; ALTER TABLE nope ADD COLUMN b INTEGER"),)
    with pytest.raises(sqlite3.OperationalError):
        Store(tmp_path, migrations=broken)
    s = Store(tmp_path, migrations=MIGRATIONS[:1])
    assert s.schema_version() == 1
    assert "a" not in {r["name"] for r in s.query("PRAGMA table_info(runs)")}        # rolled back whole
    s.close()


def test_newer_database_is_refused(tmp_path):
    s = Store(tmp_path)
    s.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    s.close()
    with pytest.raises(InputError, match="newer"):
        Store(tmp_path)


def test_unfinished_recording_and_run_are_marked_on_open(tmp_path):
    s = Store(tmp_path)
    pid = s.execute("INSERT INTO programs (name, cell, created_s) VALUES ('p', 'default', 0)")
    (tmp_path / "programs" / "1").mkdir(parents=True)
    demo = tmp_path / "programs" / "1" / "demo-1.jsonl"
    with DemoRecorder(demo) as rec:
        for k in range(3):
            rec.add(k / 30, np.eye(4), markers=5, residual_m=1e-4, reproj_px=0.1)
    text = demo.read_text()
    demo.write_text(text[:-20])                 # the process died writing the last sample
    s.execute("INSERT INTO demonstrations (program_id, path, state, created_s) VALUES (?, ?, 'recording', 0)",
              (pid, "programs/1/demo-1.jsonl"))
    tid = s.execute("INSERT INTO trajectories (program_id, path, trajectory_hash, settings, duration_s, created_s) "
                    "VALUES (?, 'x.json', 'abc', '{}', 1.0, 0)", (pid,))
    s.execute("INSERT INTO runs (trajectory_id, trajectory_hash, robot, speed, started_s, state) "
              "VALUES (?, 'abc', 'sim', 1.0, 0, 'running')", (tid,))
    s.close()
    s = Store(tmp_path)
    assert s.recovered["recordings"] == [{"id": 1, "samples": 2}]
    d = s.one("SELECT * FROM demonstrations")
    assert d["state"] == "interrupted" and d["samples"] == 2 and len(d["sha256"]) == 64
    r = s.one("SELECT * FROM runs")
    assert r["state"] == "interrupted" and "ended" in r["cause"]
    s.close()


@pytest.mark.parametrize("name", ["..", "../x", "a/b", "/etc/passwd", ".hidden", "a..b", "", "x" * 65, "a\x00b",
                                  "C:\\x", "a b"])
def test_unsafe_names_are_refused(name):
    with pytest.raises(InputError):
        safe_name(name)


def test_paths_never_leave_the_data_folder(tmp_path):
    s = Store(tmp_path / "data")
    assert s.path("programs", "1") == (tmp_path / "data" / "programs" / "1").resolve()
    for parts in (("..",), ("programs", "..", ".."), ("/etc",), ("programs", "/tmp/x")):
        with pytest.raises(InputError):
            s.path(*parts)
    (tmp_path / "outside").mkdir()
    (tmp_path / "data" / "link").symlink_to(tmp_path / "outside")
    with pytest.raises(InputError):
        s.path("link", "x")
    s.close()
