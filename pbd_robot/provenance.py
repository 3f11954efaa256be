"""Where a demonstration or a trajectory comes from: the calibration files it rests on
and the robot TCP it was planned for.

A :class:`CalibrationRecord` names one calibration file: its kind (``stereo`` or
``handeye``), the file name, the SHA-256 of its bytes and its method (the hand-eye file's
``method``; the stereo file's ``method`` node, ``unrecorded`` when a file has none).
A demonstration keeps the records of the calibrations in force while it was taught in
its header (``metadata.calibrations``, with ``metadata.source_kind``); a trajectory keeps
a :class:`Provenance`: those of the demonstration's stereo calibration and of the
hand-eye calibration it was planned with, and its ``T_flange_tcp`` with where that came
from.

The shipped calibration files describe the synthetic cell (method ``synthetic-truth``):
they serve the synthetic source and the simulated arm only. :func:`refuse_synthetic_for_plan`
and :func:`refuse_synthetic_for_robot` are the two places that rule is kept.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .errors import InputError

SYNTHETIC = "synthetic-truth"       # the method of the shipped files (the synthetic cell's truth)
UNRECORDED = "unrecorded"           # a stereo file written before files recorded their method
KINDS = ("stereo", "handeye")
SYNTHETIC_SOURCE = "synthetic"      # metadata.source_kind of a demonstration from the synthetic rig
REAL_SOURCES = ("cameras", "video", "images")


@dataclass(frozen=True)
class CalibrationRecord:
    """kind : "stereo" | "handeye"; file : the file name as it was opened; sha256 : hex
    digest of its bytes; method : how it was made (``synthetic-truth`` for the shipped
    files); source_kind : where the samples it was computed from came from (the hand-eye
    file's ``samples.source_kind``: ``synthetic`` for the synthetic rig), "" if not recorded.
    A record is synthetic when its method is synthetic-truth or its samples are synthetic."""
    kind: str
    file: str
    sha256: str
    method: str
    source_kind: str = ""

    @property
    def synthetic(self) -> bool:
        return self.method == SYNTHETIC or self.source_kind == SYNTHETIC_SOURCE

    def to_dict(self) -> dict:
        doc = {"kind": self.kind, "file": self.file, "sha256": self.sha256, "method": self.method}
        if self.source_kind:
            doc["source_kind"] = self.source_kind
        return doc

    @staticmethod
    def from_dict(doc: Any, where: str) -> "CalibrationRecord":
        if not isinstance(doc, dict) or not all(isinstance(doc.get(k), str) for k in ("kind", "file", "sha256",
                                                                                      "method")):
            raise InputError(f"{where}: a calibration record is a mapping of kind, file, sha256 and method (strings)")
        if doc["kind"] not in KINDS:
            raise InputError(f"{where}: calibration kind must be one of {', '.join(KINDS)}, got {doc['kind']!r}")
        source = doc.get("source_kind", "")
        if not isinstance(source, str):
            raise InputError(f"{where}: a calibration record's source_kind must be a string, got {source!r}")
        return CalibrationRecord(doc["kind"], doc["file"], doc["sha256"], doc["method"], source)

    def __str__(self) -> str:
        samples = f", samples from the {self.source_kind} source" if self.source_kind else ""
        return f"{self.kind} calibration {self.file} (method {self.method}{samples}, sha256 {self.sha256[:12]})"


def file_sha256(path: str | os.PathLike) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from None


def handeye_record(path: str | os.PathLike, method: str, source_kind: str = "") -> CalibrationRecord:
    """The record of a hand-eye file already read (``method`` and ``source_kind`` from
    :func:`load_handeye`)."""
    return CalibrationRecord("handeye", str(path), file_sha256(path), str(method), str(source_kind))


def samples_source_kind(path: str | os.PathLike) -> str:
    """Where the tool poses of a samples or points file came from, by its header line (see
    :mod:`pbd_robot.handeye_record`): its ``source_kind``; for a header written before that
    field, ``synthetic`` when its ``source`` is the synthetic rig; "" without a header."""
    import json
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.strip() and not line.lstrip().startswith("#"):
                    break
            else:
                return ""
    except (OSError, UnicodeDecodeError):
        return ""       # the samples reader names what is wrong with the file
    try:
        head = json.loads(line)
    except json.JSONDecodeError:
        return ""
    if not isinstance(head, dict) or "format" not in head:
        return ""
    kind = head.get("source_kind")
    if isinstance(kind, str) and kind:
        return kind
    return SYNTHETIC_SOURCE if str(head.get("source", "")).startswith("synthetic rig") else ""


def stereo_record(path: str | os.PathLike) -> CalibrationRecord:
    """The record of a stereo calibration file (its ``method`` node, or ``unrecorded``)."""
    import cv2
    method = UNRECORDED
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        try:
            node = fs.getNode("method")
            if not node.empty() and node.isString() and node.string():
                method = node.string()
        finally:
            fs.release()
    except (cv2.error, SystemError):
        pass     # load_stereo names what is wrong with the file
    return CalibrationRecord("stereo", str(path), file_sha256(path), method)


def demo_records(metadata: Mapping[str, Any], where: str = "demonstration") -> tuple[CalibrationRecord, ...]:
    """The calibration records in a demonstration header's metadata (empty: none recorded)."""
    raw = metadata.get("calibrations") or []
    if not isinstance(raw, list):
        raise InputError(f"{where}: metadata.calibrations must be a list of calibration records")
    return tuple(CalibrationRecord.from_dict(r, f"{where}: metadata.calibrations[{i}]") for i, r in enumerate(raw))


def demo_metadata(source_kind: str, records) -> dict:
    """The header values a demonstration records about where it comes from."""
    return {"source_kind": source_kind, "calibrations": [r.to_dict() for r in records]}


@dataclass(frozen=True, eq=False)
class Provenance:
    """What a trajectory rests on. T_flange_tcp : (4, 4) the robot's TCP it was planned for
    [m]; tcp_source : where that came from (``--tcp``, a TCP file, the hand-eye file's
    T_flange_tool, the robot description); calibrations : the calibration records."""
    T_flange_tcp: np.ndarray
    tcp_source: str
    calibrations: tuple[CalibrationRecord, ...] = ()

    def hash_bytes(self) -> bytes:
        text = "\0".join([self.tcp_source] + [f"{r.kind},{r.file},{r.sha256},{r.method}"
                                              + (f",{r.source_kind}" if r.source_kind else "") for r in self.calibrations])
        return np.ascontiguousarray(self.T_flange_tcp, dtype="<f8").tobytes() + text.encode()

    def to_dict(self) -> dict:
        return {"T_flange_tcp": np.asarray(self.T_flange_tcp, dtype=float).tolist(), "tcp_source": self.tcp_source,
                "calibrations": [r.to_dict() for r in self.calibrations]}

    @property
    def synthetic(self) -> tuple[CalibrationRecord, ...]:
        return tuple(r for r in self.calibrations if r.synthetic)


def _synthetic_message(records, what: str) -> str:
    def name(r: CalibrationRecord) -> str:
        if r.method == SYNTHETIC:
            return f"the shipped synthetic calibration {r.file} ({r.kind}, method {SYNTHETIC})"
        return (f"{r.file} ({r.kind}, method {r.method}), calibrated from samples of the synthetic rig "
                f"(recorded with --source sim)")
    return (f"{what} rests on {' and '.join(name(r) for r in records)}: it describes the "
            f"synthetic cell and serves only the synthetic source (teach --source sim) and the simulated arm "
            f"(--robot sim); calibrate this cell (pbd-robot calibrate stereo, calibrate handeye or calibrate touch, "
            f"into ./calib/) and teach and plan again")


def refuse_synthetic_for_plan(metadata: Mapping[str, Any], handeye: CalibrationRecord, where: str) -> None:
    """InputError when a demonstration taught from real images (``metadata.source_kind``
    cameras, video or images) would be planned on a synthetic calibration (its own
    recorded stereo calibration or the hand-eye file ``handeye``)."""
    if metadata.get("source_kind") not in REAL_SOURCES:
        return
    rests_on = [r for r in demo_records(metadata, where) if r.kind == "stereo"] + [handeye]
    synthetic = [r for r in rests_on if r.synthetic]
    if synthetic:
        raise InputError(_synthetic_message(synthetic, f"{where} (taught from {metadata['source_kind']})"))


def refuse_synthetic_for_robot(traj, address: str, where: str) -> None:
    """InputError when a trajectory planned on a synthetic calibration is to move a UR arm
    (``address`` ur://HOST)."""
    if not address.startswith("ur://"):
        return
    prov = getattr(traj, "provenance", None)
    if prov is not None and prov.synthetic:
        raise InputError(_synthetic_message(prov.synthetic, f"{where}: a replay on {address}"))


@dataclass(frozen=True, eq=False)
class PlanInputs:
    """What a demonstration file is planned with, read from the calibration files: T_base_cam
    (4, 4) and T_flange_tcp (4, 4) [m], tcp_source, and the calibration records the plan
    rests on (the demonstration's stereo calibration, the hand-eye file); notes : lines for
    the user."""
    T_base_cam: np.ndarray
    T_flange_tcp: np.ndarray
    tcp_source: str
    calibrations: tuple[CalibrationRecord, ...]
    notes: tuple[str, ...] = ()


def plan_inputs(metadata: Mapping[str, Any], where: str, handeye_path: str | os.PathLike | None = None,
                tcp: str | None = None, tcp_file: str | os.PathLike | None = None) -> PlanInputs:
    """The calibrations and TCP for planning a demonstration (``metadata``: its header's,
    ``where``: its file name, for messages), by the rule ``plan`` and ``replay DEMO`` share:
    the hand-eye file ``handeye_path`` (default ./calib/handeye.yaml, else the shipped one);
    the TCP from ``tcp`` / ``tcp_file`` (see :func:`pbd_robot.tcp.choose_tcp`). Refuses a
    demonstration from real images on a synthetic calibration."""
    from .handeye_files import load_handeye
    from .resources import default_file
    from .tcp import choose_tcp
    path = handeye_path or default_file("calib", "handeye.yaml")
    he = load_handeye(path)
    he_rec = handeye_record(path, he.method, he.source_kind)
    refuse_synthetic_for_plan(metadata, he_rec, where)
    T_flange_tcp, source = choose_tcp(tcp, tcp_file, he, path)
    demo_recs = demo_records(metadata, where)
    notes = []
    taught = [r for r in demo_recs if r.kind == "handeye"]
    if taught and taught[0].sha256 != he_rec.sha256:
        notes.append(f"note: {where} was taught with {taught[0]}; it is planned with {he_rec}: if the cameras "
                     f"moved in between, the taught path is off by as much")
    if not demo_recs:
        notes.append(f"note: {where} records no calibrations (taught by an older version, or not by teach)")
    records = tuple(r for r in demo_recs if r.kind == "stereo") + (he_rec,)
    return PlanInputs(he.T_base_cam, T_flange_tcp, source, records, tuple(notes))
