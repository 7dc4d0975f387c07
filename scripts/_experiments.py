"""Helpers shared by the experiment scripts: CSV files that several commands may append to, and resumption."""

from __future__ import annotations

import csv
import fcntl
import json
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


def check_settings(path: Path, settings: dict) -> None:
    """Record a run's settings in ``path`` (JSON) on the first call; refuse to resume into it with other settings,
    which would mix runs of two experiments under one name."""
    if path.exists():
        saved = json.loads(path.read_text())
        if saved != settings:
            changed = sorted(k for k in set(saved) | set(settings) if saved.get(k) != settings.get(k))
            details = ", ".join(f"{k}: {saved.get(k)!r} there, {settings.get(k)!r} now" for k in changed)
            raise SystemExit(
                f"{path.parent} holds runs with other settings ({details}); give a new --out directory or the same "
                "settings to resume"
            )
    else:
        path.write_text(json.dumps(settings, indent=1, sort_keys=True) + "\n")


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
