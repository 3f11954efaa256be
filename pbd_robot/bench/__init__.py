"""Benchmarks: each ``pbd-robot bench NAME`` prints a table and writes JSON.

A benchmark is not a test: it measures and reports; tests assert bounds with margin.
Speed is quoted as a ratio against a yardstick measured in the same run, because the
machine is shared and noisy.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

from ..files import atomic_write_text, json_plain
from ..tables import format_table  # noqa: F401  (the benchmarks import it from here)

DEFAULT_DIR = Path("bench_results")


def result_path(name: str, path: str | Path | None) -> Path:
    """Where a benchmark writes its JSON: ``path`` or ``bench_results/NAME.json``."""
    return Path(path) if path else DEFAULT_DIR / f"{name}.json"


def write_results(name: str, results: dict[str, Any], path: str | Path | None = None) -> Path:
    """Write ``results`` (plain values, numpy scalars/arrays allowed) with run metadata."""
    doc = {
        "format": "pbd-robot.bench",
        "version": 1,
        "benchmark": name,
        "when": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": {"python": platform.python_version(), "platform": platform.platform()},
        "results": results,
    }
    return atomic_write_text(result_path(name, path), json.dumps(doc, indent=2, default=json_plain) + "\n")


def timed(fn, *args, repeat: int = 1, **kwargs) -> tuple[Any, list[float]]:
    """Run ``fn`` ``repeat`` times; return (last result, list of wall times [s])."""
    times = []
    result = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn(*args, **kwargs)
        times.append(time.perf_counter() - t0)
    return result, times


