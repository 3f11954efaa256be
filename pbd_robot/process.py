"""The cell's process outputs: which controller output each taught event switches, to what
value, how early (the valve's or dispenser's latency), and the safe state every process
output returns to when the arm stops or faults.

In the cell file (``calib/cell.yaml``), section ``process``::

    process:
      events:
        process_on:  {digital_out: 0, value: true, lead_ms: 40}
        process_off: {digital_out: 0, value: false, lead_ms: 20}
        flow_high:   {analog_out: 1, value: 0.6}         # fraction 0..1 of the output's range
        blow:        {tool_digital_out: 1, value: true}
      safe:                                              # state on a stop or fault (default off / 0)
        digital_out[0]: false

An event maps to exactly one output: ``digital_out`` (standard digital outputs 0-7),
``tool_digital_out`` (0-1) or ``analog_out`` (standard analog outputs 0-1, value a fraction
0..1 of the output's range, as URScript's ``set_standard_analog_out``). ``lead_ms`` >= 0
(default 0): the output is commanded this long before the tool reaches the event's place.
An output is named ``kind[index]`` everywhere (``digital_out[0]``), in files and reports.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError

OUTPUT_KINDS = {"digital_out": 8, "tool_digital_out": 2, "analog_out": 2}   # kind -> number of outputs
_NAME = re.compile(r"^(digital_out|tool_digital_out|analog_out)\[(\d+)\]$")


@dataclass(frozen=True, order=True)
class Output:
    """One controller output: ``kind`` (digital_out, tool_digital_out, analog_out), ``index``."""
    kind: str
    index: int

    def __post_init__(self):
        if self.kind not in OUTPUT_KINDS:
            raise InputError(f"output kind must be one of {', '.join(OUTPUT_KINDS)}, got {self.kind!r}")
        if not (0 <= self.index < OUTPUT_KINDS[self.kind]):
            raise InputError(f"{self.kind} index must be in 0..{OUTPUT_KINDS[self.kind] - 1}, got {self.index}")

    @property
    def name(self) -> str:
        return f"{self.kind}[{self.index}]"

    @property
    def digital(self) -> bool:
        return self.kind != "analog_out"

    def check_value(self, value, where: str) -> float | bool:
        """The value as this output takes it: bool for a digital one, a fraction 0..1 for analog."""
        if self.digital:
            if not isinstance(value, bool):
                raise InputError(f"{where}: {self.name} is digital: value must be true or false, got {value!r}")
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
            raise InputError(f"{where}: {self.name} is analog: value must be a fraction 0..1, got {value!r}")
        return float(value)

    @property
    def off(self) -> float | bool:
        return False if self.digital else 0.0

    @staticmethod
    def parse(name: str, where: str = "output") -> "Output":
        m = _NAME.match(str(name).strip())
        if not m:
            raise InputError(f"{where}: an output is named digital_out[N], tool_digital_out[N] or analog_out[N], "
                             f"got {name!r}")
        return Output(m.group(1), int(m.group(2)))


@dataclass(frozen=True)
class EventAction:
    """What an event does: set ``output`` to ``value``, commanded ``lead_s`` [s] early."""
    output: Output
    value: float | bool
    lead_s: float = 0.0


@dataclass(frozen=True)
class ProcessMap:
    """Event name -> action, and the safe state of every output the events use."""
    events: dict[str, EventAction]
    safe: dict[Output, float | bool]
    source: str = "default"

    def action(self, name: str, where: str = "event") -> EventAction:
        if name not in self.events:
            known = ", ".join(sorted(self.events)) or "none"
            raise InputError(f"{where}: event {name!r} is not in the process map of {self.source} "
                             f"(known: {known}); add it under process.events")
        return self.events[name]

    @property
    def outputs(self) -> tuple[Output, ...]:
        """Every process output, sorted."""
        return tuple(sorted(self.safe))

    def to_dict(self) -> dict:
        return {"events": {n: {a.output.kind: a.output.index, "value": a.value, "lead_ms": a.lead_s * 1e3}
                           for n, a in sorted(self.events.items())},
                "safe": {o.name: v for o, v in sorted(self.safe.items())}}


EMPTY = ProcessMap({}, {}, "no process map")


def process_map_from(doc, where: str) -> ProcessMap:
    """The ``process`` section of a cell file (``doc``: the section, a mapping or None)."""
    if doc is None:
        return ProcessMap({}, {}, where)
    if not isinstance(doc, dict):
        raise InputError(f"{where}: process must be a mapping with events (and safe)")
    unknown = set(doc) - {"events", "safe"}
    if unknown:
        raise InputError(f"{where}: process: unknown field(s) {', '.join(sorted(unknown))} (expected events, safe)")
    events_doc = doc.get("events") or {}
    if not isinstance(events_doc, dict):
        raise InputError(f"{where}: process.events must map event names to outputs")
    events: dict[str, EventAction] = {}
    for name, spec in events_doc.items():
        at = f"{where}: process.events.{name}"
        if not isinstance(spec, dict):
            raise InputError(f"{at}: expected {{digital_out: N, value: true, lead_ms: 40}}")
        kinds = [k for k in OUTPUT_KINDS if k in spec]
        if len(kinds) != 1:
            raise InputError(f"{at}: name exactly one of {', '.join(OUTPUT_KINDS)}, got {kinds or 'none'}")
        extra = set(spec) - {kinds[0], "value", "lead_ms"}
        if extra:
            raise InputError(f"{at}: unknown field(s) {', '.join(sorted(extra))} (expected {kinds[0]}, value, lead_ms)")
        index = spec[kinds[0]]
        if isinstance(index, bool) or not isinstance(index, int):
            raise InputError(f"{at}: {kinds[0]} must be an output number, got {index!r}")
        try:
            out = Output(kinds[0], index)
        except InputError as e:
            raise InputError(f"{at}: {e}") from None
        if "value" not in spec:
            raise InputError(f"{at}: missing field 'value'")
        lead = spec.get("lead_ms", 0)
        if isinstance(lead, bool) or not isinstance(lead, (int, float)) or not 0 <= lead <= 5000:
            raise InputError(f"{at}: lead_ms must be a number of milliseconds in 0..5000, got {lead!r}")
        events[str(name)] = EventAction(out, out.check_value(spec["value"], at), float(lead) * 1e-3)
    safe: dict[Output, float | bool] = {a.output: a.output.off for a in events.values()}
    safe_doc = doc.get("safe") or {}
    if not isinstance(safe_doc, dict):
        raise InputError(f"{where}: process.safe must map output names (digital_out[0]) to values")
    for name, value in safe_doc.items():
        out = Output.parse(name, f"{where}: process.safe")
        safe[out] = out.check_value(value, f"{where}: process.safe.{name}")
    return ProcessMap(events, safe, where)


def load_process_map(path: str | os.PathLike) -> ProcessMap:
    """The process map of a cell file (an empty map when the file has no ``process`` section)."""
    from .files import check_format, load_document
    from .sim.arm import CELL_FORMAT
    path = Path(path)
    doc = load_document(path, "cell")
    check_format(doc, path, CELL_FORMAT)
    return process_map_from(doc.get("process"), str(path))
