"""Output of the benchmark scripts: a markdown table printed and written with its rows as JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def write_table(out_dir: Path, lines: list[str], rows: dict[str, Any]) -> None:
    """Print the table ``lines`` and write ``out_dir/table.md`` and ``out_dir/results.json`` (``rows``)."""
    table = "\n".join(lines)
    print(table)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "table.md").write_text(table + "\n")
    (out_dir / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
