"""Helpers shared by the scripts: CSV files that several commands may append to (resumption), the plotting backend."""

from __future__ import annotations

import csv
import fcntl
import os
from pathlib import Path


def append_rows(path: Path, rows: list[dict]) -> None:
    """Append ``rows`` to a CSV file (header on creation), under a file lock: several commands may share one file.
    Rows whose columns differ from the file's header are refused (they would be written under the wrong names)."""
    if not rows:
        return
    fields = list(rows[0])
    with open(path, "a+", newline="") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        new = fh.seek(0, os.SEEK_END) == 0
        if not new:
            fh.seek(0)
            header = next(csv.reader(fh), [])
            if header != fields:
                raise ValueError(
                    f"{path} has the columns {header}, these rows {fields}: it was written by another version of the "
                    "script; give a new --out directory"
                )
            fh.seek(0, os.SEEK_END)
        writer = csv.DictWriter(fh, fieldnames=fields)
        if new:
            writer.writeheader()
        writer.writerows(rows)


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend, or ``None`` (with a message) when the plots extra is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install -e .[plots]): no figure")
        return None
    return plt
