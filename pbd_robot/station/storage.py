"""The station's storage: plain files under ``--data`` (the formats the CLI reads) and a
SQLite database beside them that indexes and versions them.

Layout of ``DATA``::

    station.sqlite3            the index (WAL journal: station.sqlite3-wal, -shm)
    cells/<cell>/<kind>-<n>.yaml       calibration and cell files, every version kept
    programs/<id>/demo-<n>.jsonl       demonstrations (recorded or uploaded)
    programs/<id>/traj-<n>.json        trajectories; traj-<n>.dryrun.json their dry-run reports
    programs/<id>/run-<n>.executed.csv executed against planned, per replay

Tables (schema version in ``PRAGMA user_version``, migrated step by step by
:data:`MIGRATIONS` when the station opens an older database):

- ``cell_files``: cell, kind (stereo | tool | handeye | cell), version, path, sha256, created
- ``programs``: name, cell, created
- ``demonstrations``: program, path, sha256, parent (the version it was edited from),
  state (recording | complete | interrupted), samples, created
- ``trajectories``: program, demonstration, path, trajectory_hash, plan settings, duration
- ``dry_runs``: trajectory, trajectory_hash, passed, report path, summary
- ``runs``: trajectory, trajectory_hash, robot address, speed, started, ended, state
  (running | completed | stopped | fault | interrupted), cause, executed CSV path

Crash safety (``kill -9`` at any moment): SQLite in WAL mode commits atomically, so the
database opens clean; files are written to a temporary name and renamed, except a
recording, which is append-only and flushed per sample (at most the sample being written
is lost). When the station opens the database it marks what a crash left unfinished:
a recording becomes ``interrupted`` with the samples its file holds, a run ``interrupted``.

Paths stored are relative to ``DATA``; names that reach a path are checked by
:func:`safe_name` and every path by :meth:`Store.path` (never outside ``DATA``).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sqlite3
import threading
import time
from pathlib import Path

from ..errors import InputError

DB_NAME = "station.sqlite3"
#: the kinds of a cell's files and the shipped default each starts from
CELL_KINDS = {"stereo": "stereo.yaml", "tool": "tool.yaml", "handeye": "handeye.yaml", "cell": "cell.yaml"}

MIGRATIONS: tuple[tuple[int, str], ...] = (
    (1, """
    CREATE TABLE cell_files (
        id INTEGER PRIMARY KEY, cell TEXT NOT NULL, kind TEXT NOT NULL, version INTEGER NOT NULL,
        path TEXT NOT NULL, sha256 TEXT NOT NULL, created_s REAL NOT NULL, UNIQUE (cell, kind, version));
    CREATE TABLE programs (
        id INTEGER PRIMARY KEY, name TEXT NOT NULL, cell TEXT NOT NULL, created_s REAL NOT NULL);
    CREATE TABLE demonstrations (
        id INTEGER PRIMARY KEY, program_id INTEGER NOT NULL REFERENCES programs(id), path TEXT NOT NULL,
        sha256 TEXT, parent_id INTEGER REFERENCES demonstrations(id), state TEXT NOT NULL,
        samples INTEGER NOT NULL DEFAULT 0, created_s REAL NOT NULL);
    CREATE TABLE trajectories (
        id INTEGER PRIMARY KEY, program_id INTEGER NOT NULL REFERENCES programs(id),
        demonstration_id INTEGER REFERENCES demonstrations(id), path TEXT NOT NULL,
        trajectory_hash TEXT NOT NULL, settings TEXT NOT NULL, duration_s REAL NOT NULL, created_s REAL NOT NULL);
    CREATE TABLE dry_runs (
        id INTEGER PRIMARY KEY, trajectory_id INTEGER NOT NULL REFERENCES trajectories(id),
        trajectory_hash TEXT NOT NULL, passed INTEGER NOT NULL, report_path TEXT NOT NULL,
        summary TEXT NOT NULL, created_s REAL NOT NULL);
    CREATE TABLE runs (
        id INTEGER PRIMARY KEY, trajectory_id INTEGER NOT NULL REFERENCES trajectories(id),
        trajectory_hash TEXT NOT NULL, robot TEXT NOT NULL, speed REAL NOT NULL, started_s REAL NOT NULL,
        ended_s REAL, state TEXT NOT NULL, cause TEXT NOT NULL DEFAULT '', executed_path TEXT,
        summary TEXT NOT NULL DEFAULT '');
    """),
    (2, """
    ALTER TABLE runs ADD COLUMN dry_run_id INTEGER REFERENCES dry_runs(id);
    CREATE INDEX runs_by_trajectory ON runs (trajectory_id);
    CREATE INDEX demonstrations_by_program ON demonstrations (program_id);
    """),
)
SCHEMA_VERSION = MIGRATIONS[-1][0]

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def safe_name(name: str, what: str = "name") -> str:
    """``name`` if it is a plain file or folder name (letters, digits, '_', '-', '.', not
    starting with '.', no '..', at most 64 characters); InputError otherwise."""
    if not isinstance(name, str) or not _NAME.match(name) or ".." in name:
        raise InputError(f"{what} {name!r} is not allowed: use letters, digits, '_', '-' and '.', "
                         f"starting with a letter or digit, at most 64 characters")
    return name


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class Store:
    """The database and the files under ``data_dir`` (created if missing).

    One connection shared by the station's threads behind a lock; every write is one
    transaction. ``migrations`` (for tests): the schema steps to apply.
    """

    def __init__(self, data_dir: str | os.PathLike, migrations=MIGRATIONS):
        self.root = Path(data_dir).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self.db_path = self.root / DB_NAME
        self._lock = threading.RLock()
        self._db = sqlite3.connect(self.db_path, check_same_thread=False, isolation_level=None, timeout=10.0)
        self._db.row_factory = sqlite3.Row
        mode = self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise InputError(f"{self.db_path}: cannot use the WAL journal (got {mode!r})")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        ok = self._db.execute("PRAGMA integrity_check").fetchone()[0]
        if ok != "ok":
            raise InputError(f"{self.db_path}: the database is damaged ({ok})")
        self.migrated_from = self.schema_version()
        self._migrate(migrations)
        self.recovered = self._recover()

    # -- schema
    def schema_version(self) -> int:
        return int(self._db.execute("PRAGMA user_version").fetchone()[0])

    def _migrate(self, migrations) -> None:
        have = self.schema_version()
        newest = migrations[-1][0] if migrations else 0
        if have > newest:
            raise InputError(f"{self.db_path}: schema version {have} is newer than this pbd-robot's ({newest}); "
                             f"update pbd-robot")
        for version, sql in migrations:
            if version <= have:
                continue
            with self._lock:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    for stmt in (s.strip() for s in sql.split(";")):
                        if stmt:
                            self._db.execute(stmt)
                    self._db.execute(f"PRAGMA user_version = {int(version)}")
                    self._db.execute("COMMIT")
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise

    def _recover(self) -> dict:
        """Mark what a crash left unfinished (see the module docstring)."""
        from ..demonstration import read_demo
        fixed = {"recordings": [], "runs": []}
        for row in self.query("SELECT id, path FROM demonstrations WHERE state = 'recording'"):
            p = self.root / row["path"]
            samples, sha = 0, None
            if p.is_file():
                try:
                    samples = len(read_demo(p).demo)
                except InputError:
                    samples = 0
                sha = sha256_file(p)
            self.execute("UPDATE demonstrations SET state = 'interrupted', samples = ?, sha256 = ? WHERE id = ?",
                         (samples, sha, row["id"]))
            fixed["recordings"].append({"id": row["id"], "samples": samples})
        for row in self.query("SELECT id FROM runs WHERE state = 'running'"):
            self.execute("UPDATE runs SET state = 'interrupted', ended_s = ?, cause = ? WHERE id = ?",
                         (time.time(), "the station ended during the replay", row["id"]))
            fixed["runs"].append(row["id"])
        return fixed

    # -- queries
    def execute(self, sql: str, params=()) -> int:
        """Run one statement in its own transaction; the new row id."""
        with self._lock:
            cur = self._db.execute(sql, params)
            return int(cur.lastrowid or 0)

    def query(self, sql: str, params=()) -> list[dict]:
        with self._lock:
            return [dict(r) for r in self._db.execute(sql, params).fetchall()]

    def one(self, sql: str, params=()) -> dict | None:
        rows = self.query(sql, params)
        return rows[0] if rows else None

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # -- files
    def path(self, *parts: str) -> Path:
        """DATA/parts..., refused (InputError) if it would leave DATA."""
        p = self.root.joinpath(*parts).resolve()
        if p != self.root and not p.is_relative_to(self.root):
            raise InputError(f"path {'/'.join(parts)!r} leaves the station's data folder")
        return p

    def rel(self, p: Path) -> str:
        return str(Path(p).resolve().relative_to(self.root))

    def next_name(self, folder: Path, stem: str, suffix: str) -> Path:
        """folder/stem-<n>suffix with the next free n (1, 2, ...)."""
        folder.mkdir(parents=True, exist_ok=True)
        n = 1
        taken = {q.name for q in folder.iterdir()}
        while f"{stem}-{n}{suffix}" in taken:
            n += 1
        return folder / f"{stem}-{n}{suffix}"

    # -- cells
    def cell_file(self, cell: str, kind: str) -> dict | None:
        """The newest version of a cell's file of ``kind`` (row with an absolute ``file``)."""
        row = self.one("SELECT * FROM cell_files WHERE cell = ? AND kind = ? ORDER BY version DESC LIMIT 1",
                       (cell, kind))
        if row is not None:
            row["file"] = str(self.root / row["path"])
        return row

    def add_cell_file(self, cell: str, kind: str, path: Path) -> dict:
        with self._lock:
            v = self.one("SELECT COALESCE(MAX(version), 0) AS v FROM cell_files WHERE cell = ? AND kind = ?",
                         (cell, kind))["v"] + 1
            self.execute("INSERT INTO cell_files (cell, kind, version, path, sha256, created_s) VALUES (?, ?, ?, ?, ?, ?)",
                         (cell, kind, v, self.rel(path), sha256_file(path), time.time()))
        return self.cell_file(cell, kind)

    def cells(self) -> list[dict]:
        out = {}
        for row in self.query("SELECT cell, kind, MAX(version) AS version FROM cell_files GROUP BY cell, kind"):
            out.setdefault(row["cell"], {})[row["kind"]] = row["version"]
        return [{"name": k, "files": v} for k, v in sorted(out.items())]


def settings_json(settings: dict) -> str:
    return json.dumps(settings, sort_keys=True)
