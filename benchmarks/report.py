"""Shared by the benchmark scripts: the result as indented JSON on stdout (optionally a file), and the
name of the CPU the numbers were measured on."""

from __future__ import annotations

import json
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else the platform's processor or machine string;
    `platform.processor()` alone is empty or just the architecture on Linux."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def emit_json(result: dict, out: Path | None = None) -> None:
    """Print `result` as JSON and, when `out` is given, write the same text there."""
    text = json.dumps(result, indent=2)
    print(text)
    if out is not None:
        out.write_text(text + "\n")
