"""Output shared by the benchmark scripts: the result as indented JSON on stdout, optionally a file."""

from __future__ import annotations

import json
from pathlib import Path


def emit_json(result: dict, out: Path | None = None) -> None:
    """Print `result` as JSON and, when `out` is given, write the same text there."""
    text = json.dumps(result, indent=2)
    print(text)
    if out is not None:
        out.write_text(text + "\n")
