"""The teaching tool: five spheres of distinct radii whose centres lie on an imaginary
sphere (radius 67 mm), and a pointer tip 37 mm from that sphere's centre (paper, 3.1);
optionally a switch sphere (:class:`Switch`) that the operator's thumb covers and uncovers
to mark process on / off (:mod:`pbd_robot.vision.switch`): it is never used for the pose.

Tool frame: origin at the pointer tip, z along the pointer towards the work.
"""

from __future__ import annotations

import itertools
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .errors import InputError
from .files import as_array, as_float, as_int, atomic_write_text, check_format, field, load_document
from .resources import default_file

FORMAT = "pbd-robot.tool"
VERSION = 1


@dataclass(frozen=True)
class Marker:
    id: int
    radius_m: float          # sphere radius [m]
    center_m: np.ndarray     # (3,) sphere centre in the tool frame [m]


@dataclass(frozen=True)
class Switch:
    """The switch sphere: a small sphere the thumb covers (process on) and uncovers (off).
    Not a marker: the pose never rests on it.

    radius_m : sphere radius [m]; center_m : (3,) its centre in the tool frame [m]
    """
    radius_m: float
    center_m: np.ndarray


@dataclass(frozen=True)
class Tool:
    markers: tuple[Marker, ...]
    name: str = "teaching tool"
    switch: Switch | None = None

    @property
    def P_tool(self) -> np.ndarray:
        """(N, 3) marker centres in the tool frame [m], in marker order."""
        return np.array([m.center_m for m in self.markers])

    @property
    def radii_m(self) -> np.ndarray:
        """(N,) marker radii [m], in marker order."""
        return np.array([m.radius_m for m in self.markers])

    @property
    def ids(self) -> tuple[int, ...]:
        return tuple(m.id for m in self.markers)

    def sphere(self) -> tuple[np.ndarray, float]:
        """Centre (3,) in the tool frame and radius [m] of the imaginary sphere through the marker centres."""
        from .pose import fit_sphere  # pose builds on tool, not the other way
        return fit_sphere(self.P_tool)

    def distances(self) -> np.ndarray:
        """(N, N) distances between marker centres [m]."""
        P = self.P_tool
        return np.linalg.norm(P[:, None, :] - P[None, :, :], axis=-1)

    def check_design(self, min_distance_gap_m: float = 3e-3) -> list[str]:
        """Problems that make markers hard to tell apart; empty when the design is sound:
        distinct radii, non-coplanar centres, no two inter-marker distances within
        ``min_distance_gap_m`` of each other, spheres that do not touch."""
        problems = []
        radii = self.radii_m
        if len(self.markers) < 4:
            problems.append(f"{len(self.markers)} markers: at least 4 are needed for a pose with one hidden")
        if len(np.unique(np.round(radii, 6))) != len(radii):
            problems.append("two markers have the same radius")
        P = self.P_tool
        if len(P) >= 4 and np.linalg.svd(P - P.mean(0), compute_uv=False)[-1] < 5e-3:
            problems.append("marker centres are (nearly) coplanar")
        pairs = list(itertools.combinations(range(len(P)), 2))
        d = np.array([np.linalg.norm(P[i] - P[j]) for i, j in pairs])
        order = np.argsort(d)
        for a, b in zip(order[:-1], order[1:]):
            if d[b] - d[a] < min_distance_gap_m:
                (i, j), (k, l) = pairs[a], pairs[b]
                problems.append(f"distances {self.markers[i].id}-{self.markers[j].id} ({d[a]*1e3:.1f} mm) and "
                                f"{self.markers[k].id}-{self.markers[l].id} ({d[b]*1e3:.1f} mm) differ by less than {min_distance_gap_m*1e3:.1f} mm")
        for (i, j), dij in zip(pairs, d):
            if dij <= radii[i] + radii[j]:
                problems.append(f"spheres {self.markers[i].id} and {self.markers[j].id} overlap")
        if self.switch is not None:
            gap = np.linalg.norm(P - self.switch.center_m, axis=1) - radii - self.switch.radius_m
            for m, g in zip(self.markers, gap):
                if g < 5e-3:
                    problems.append(f"the switch sphere is {g * 1e3:.1f} mm from marker {m.id} (keep >= 5 mm apart)")
            if self.switch.radius_m > 0.8 * radii.min():
                problems.append(f"the switch sphere (radius {self.switch.radius_m * 1e3:.1f} mm) must be smaller than "
                                f"0.8 x the smallest marker ({radii.min() * 1e3:.1f} mm): the marker search would take it "
                                "for one")
        return problems

    def to_dict(self) -> dict:
        doc = {
            "format": FORMAT,
            "version": VERSION,
            "markers": [{"id": m.id, "radius_m": float(m.radius_m), "center_m": [float(x) for x in m.center_m]}
                        for m in self.markers],
        }
        if self.switch is not None:
            doc["switch"] = {"radius_m": float(self.switch.radius_m),
                             "center_m": [float(x) for x in self.switch.center_m]}
        return doc


def tool_from_dict(doc: dict, path: str | os.PathLike = "<tool>") -> Tool:
    check_format(doc, path, FORMAT, (VERSION,))
    raw = field(doc, "markers", path)
    if not isinstance(raw, list) or len(raw) < 3:
        raise InputError(f"{path}: markers must be a list of at least 3 markers, got {raw!r:.60}")
    markers = []
    for k, m in enumerate(raw):
        where = f"markers[{k}]: "
        if not isinstance(m, dict):
            raise InputError(f"{path}: {where}expected a mapping with id, radius_m, center_m")
        mid = as_int(field(m, "id", path, where), path, f"markers[{k}].id")
        radius = as_float(field(m, "radius_m", path, where), path, f"markers[{k}].radius_m", positive=True)
        if radius > 0.1:
            raise InputError(f"{path}: markers[{k}].radius_m is {radius} m; radii are in metres (expected < 0.1)")
        center = as_array(field(m, "center_m", path, where), (3,), path, f"markers[{k}].center_m")
        markers.append(Marker(mid, radius, center))
    if len({m.id for m in markers}) != len(markers):
        raise InputError(f"{path}: marker ids must be unique")
    name = doc.get("name", "teaching tool")
    switch = None
    if doc.get("switch") is not None:
        sw = doc["switch"]
        if not isinstance(sw, dict) or set(sw) != {"radius_m", "center_m"}:
            raise InputError(f"{path}: switch must be a mapping with radius_m and center_m, got {sw!r:.60}")
        radius = as_float(sw["radius_m"], path, "switch.radius_m", positive=True)
        if radius > 0.1:
            raise InputError(f"{path}: switch.radius_m is {radius} m; radii are in metres (expected < 0.1)")
        switch = Switch(radius, as_array(sw["center_m"], (3,), path, "switch.center_m"))
    return Tool(tuple(markers), str(name), switch)


def load_tool(path: str | os.PathLike | None = None) -> Tool:
    """Load a tool file (YAML or JSON); ``None`` = ``calib/tool.yaml`` (the user's, else the shipped default)."""
    path = Path(path) if path is not None else default_file("calib", "tool.yaml")
    return tool_from_dict(load_document(path, "tool file"), path)


def save_tool(tool: Tool, path: str | os.PathLike) -> Path:
    path = Path(path)
    doc = tool.to_dict()
    doc["name"] = tool.name
    text = json.dumps(doc, indent=2) + "\n" if path.suffix.lower() == ".json" else yaml.safe_dump(doc, sort_keys=False)
    return atomic_write_text(path, text)
