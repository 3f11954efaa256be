"""The camera-to-robot calibration's files: ``calib/handeye.yaml`` (:func:`save_handeye`,
:func:`load_handeye`; format ``pbd-robot.handeye``, version 1) and the recorded inputs of
:mod:`pbd_robot.handeye`'s two estimators, robot-held samples (:func:`load_pose_pairs`) and
touch points (:func:`load_touch_points`), JSON Lines written by
:mod:`pbd_robot.handeye_record`. Every field is in docs/formats.md."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import yaml

from .errors import InputError
from .files import as_array, as_float, as_int, atomic_write_text, check_format, field, load_document, read_text
from .geometry import is_rigid
from .handeye import METHOD_ROBOT_HELD, METHOD_SYNTHETIC, METHODS, RIGID_TOL, HandEyeResult, SampleResidual

FORMAT = "pbd-robot.handeye"
VERSION = 1
SAMPLES_FORMAT = "pbd-robot.handeye-samples"   # header line of a recorded samples.jsonl (optional)
POINTS_FORMAT = "pbd-robot.touch-points"        # header line of a recorded points.jsonl (optional)


def _read_jsonl(path: str | os.PathLike, what: str, header_format: str | None = None) -> list[tuple[int, dict]]:
    """(line number, mapping) for each non-blank, non-``#`` line of a JSON Lines file. A
    first record with a ``format`` field is the file's header (written by the recorders of
    :mod:`pbd_robot.handeye_record`): it must name ``header_format``, version 1, and is not
    returned."""
    text = read_text(path, what)
    lines = text.split("\n")
    out = []
    for k, line in enumerate(lines, start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            last = k == len(lines) and not text.endswith("\n")
            if last:
                raise InputError(f"{path} line {k}: truncated last line (the file ends inside a record; "
                                 f"delete the line or finish it)") from None
            raise InputError(f"{path} line {k}: not valid JSON ({e.msg} at column {e.colno})") from None
        if not isinstance(obj, dict):
            raise InputError(f"{path} line {k}: expected a JSON object, got {type(obj).__name__}")
        if not out and "format" in obj and header_format is not None:
            if obj["format"] != header_format or obj.get("version") != 1:
                raise InputError(f"{path} line {k}: the header names format {obj['format']!r} version "
                                 f"{obj.get('version')!r}; a {what} has format {header_format!r} version 1")
            header_format = None
            continue
        out.append((k, obj))
    if not out:
        raise InputError(f"{path}: no samples in the {what}")
    return out


def load_pose_pairs(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Read a samples file: JSON Lines, each ``{"T_base_flange": [[4x4]], "T_cam_tool": [[4x4]]}`` [m]
    (other fields are ignored), optionally after a header line (format SAMPLES_FORMAT).

    Returns (T_base_flange (N, 4, 4), T_cam_tool (N, 4, 4), labels ``PATH line K``).
    Rigidity is checked by :func:`~pbd_robot.handeye.calibrate_robot_held`, which names the same labels.
    """
    return _read_pairs(path, "samples file", SAMPLES_FORMAT, ("T_base_flange", "T_cam_tool"), (4, 4),
                       "a 4x4 list of lists")


def load_touch_points(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Read a points file: JSON Lines, each ``{"p_base": [x, y, z], "p_cam": [x, y, z]}`` [m]
    (other fields are ignored), optionally after a header line (format POINTS_FORMAT).

    Returns (P_base (N, 3), P_cam (N, 3), labels ``PATH line K``)."""
    return _read_pairs(path, "points file", POINTS_FORMAT, ("p_base", "p_cam"), (3,), "[x, y, z] in metres")


def _read_pairs(path, what: str, header_format: str, names: tuple[str, str], shape: tuple[int, ...],
                expected: str) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The two arrays ``names`` (each of ``shape``) of every line of a JSON Lines file, and
    the labels ``PATH line K``; a line without one of them is refused, saying ``expected``."""
    first, second, labels = [], [], []
    for k, obj in _read_jsonl(path, what, header_format):
        where = f"{path} line {k}"
        for name in names:
            if name not in obj:
                raise InputError(f"{where}: missing {name!r} (expected {expected}) in the {what}")
        first.append(as_array(obj[names[0]], shape, where, names[0]))
        second.append(as_array(obj[names[1]], shape, where, names[1]))
        labels.append(where)
    return np.array(first), np.array(second), labels


def handeye_to_dict(result: HandEyeResult) -> dict:
    """The YAML document of a calibration (lengths in mm, angles in deg where named so)."""
    def mat(T):
        return [[float(x) for x in row] for row in T]

    def opt(x, k=1.0):
        return None if x is None else float(x) * k

    deg = 180.0 / math.pi
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "method": result.method,
        "date": result.date,
        "T_base_cam": mat(result.T_base_cam),
    }
    if result.T_flange_tool is not None:
        doc["T_flange_tool"] = mat(result.T_flange_tool)
    doc["samples"] = {
        "used": len(result.used),
        "dropped": len(result.dropped),
        "dropped_samples": [{"index": r.index, "label": r.label, "reason": r.reason} for r in result.dropped],
    }
    if result.source_kind:
        doc["samples"]["source_kind"] = result.source_kind
    doc["rms"] = {"position_mm": result.rms_position_m * 1e3, "rotation_deg": opt(result.rms_rotation_rad, deg)}
    doc["leave_one_out_spread"] = {"position_mm": result.loo_spread_m * 1e3,
                                   "rotation_deg": result.loo_spread_rad * deg, "worst": result.loo_worst}
    doc["residuals"] = [{"index": r.index, "label": r.label, "position_mm": r.position_m * 1e3,
                         "rotation_deg": opt(r.rotation_rad, deg), "used": r.used} for r in result.residuals]
    doc["warnings"] = list(result.warnings)
    return doc


def save_handeye(result: HandEyeResult, path: str | os.PathLike) -> Path:
    """Write ``calib/handeye.yaml`` atomically."""
    text = ("# pbd-robot camera-to-robot calibration: T_base_cam = left camera optical frame in the robot base frame [m]\n"
            + yaml.safe_dump(handeye_to_dict(result), sort_keys=False, default_flow_style=None, width=200))
    return atomic_write_text(path, text)


def _rigid_field(doc: dict, name: str, path) -> np.ndarray:
    T = as_array(field(doc, name, path), (4, 4), path, name)
    if not is_rigid(T, RIGID_TOL):
        raise InputError(f"{path}: {name} must be a 4x4 rigid transform (orthonormal rotation, det +1, "
                         "last row 0 0 0 1)")
    return T


def load_handeye(path: str | os.PathLike) -> HandEyeResult:
    """Read a hand-eye file written by :func:`save_handeye`, checking format, version,
    method, the poses (4x4 rigid) and the residual table; names the field at fault."""
    doc = load_document(path, "hand-eye file")
    check_format(doc, path, FORMAT, (VERSION,))
    method = field(doc, "method", path)
    if method not in METHODS:
        raise InputError(f"{path}: method must be one of {', '.join(METHODS)}, got {method!r}")
    T_base_cam = _rigid_field(doc, "T_base_cam", path)
    # robot-held: the teaching tool on the flange, part of the solution; synthetic-truth: the
    # synthetic cell's tool mount, optional; touch points: none
    T_flange_tool = None
    if method == METHOD_ROBOT_HELD or (method == METHOD_SYNTHETIC and "T_flange_tool" in doc):
        T_flange_tool = _rigid_field(doc, "T_flange_tool", path)
    rms = field(doc, "rms", path)
    loo = field(doc, "leave_one_out_spread", path)
    samples = field(doc, "samples", path)
    if not isinstance(rms, dict) or not isinstance(loo, dict) or not isinstance(samples, dict):
        raise InputError(f"{path}: rms, leave_one_out_spread and samples must be mappings")
    reasons = {}
    for k, d in enumerate(samples.get("dropped_samples") or []):
        if not isinstance(d, dict):
            raise InputError(f"{path}: samples.dropped_samples[{k}] must be a mapping with index, label, reason")
        reasons[d.get("index")] = str(d.get("reason", ""))
    raw = field(doc, "residuals", path)
    if not isinstance(raw, list):
        raise InputError(f"{path}: residuals must be a list, got {type(raw).__name__}")
    residuals = []
    for k, r in enumerate(raw):
        where = f"residuals[{k}]"
        if not isinstance(r, dict):
            raise InputError(f"{path}: {where} must be a mapping with index, label, position_mm, rotation_deg, used")
        index = as_int(field(r, "index", path, f"{where}: "), path, f"{where}.index")
        rot = r.get("rotation_deg")
        used = field(r, "used", path, f"{where}: ")
        if not isinstance(used, bool):
            raise InputError(f"{path}: {where}.used must be true or false, got {used!r}")
        residuals.append(SampleResidual(
            index, str(field(r, "label", path, f"{where}: ")),
            as_float(field(r, "position_mm", path, f"{where}: "), path, f"{where}.position_mm") * 1e-3,
            None if rot is None else math.radians(as_float(rot, path, f"{where}.rotation_deg")),
            used, reasons.get(index, "")))
    rms_rot = rms.get("rotation_deg")
    warnings = doc.get("warnings") or []
    if not isinstance(warnings, list):
        raise InputError(f"{path}: warnings must be a list of strings")
    return HandEyeResult(
        method, T_base_cam, T_flange_tool, tuple(residuals),
        as_float(field(rms, "position_mm", path, "rms: "), path, "rms.position_mm") * 1e-3,
        None if rms_rot is None else math.radians(as_float(rms_rot, path, "rms.rotation_deg")),
        as_float(field(loo, "position_mm", path, "leave_one_out_spread: "), path, "leave_one_out_spread.position_mm") * 1e-3,
        math.radians(as_float(field(loo, "rotation_deg", path, "leave_one_out_spread: "), path,
                              "leave_one_out_spread.rotation_deg")),
        str(loo.get("worst", "")), tuple(str(w) for w in warnings), str(doc.get("date", "")),
        str(samples.get("source_kind") or ""))
