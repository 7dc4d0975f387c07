"""Helpers shared by the scripts: their command-line help, CSV files that several commands may append to (resumption),
the plotting backend."""

from __future__ import annotations

import argparse
import csv
import fcntl
import os
import sys
from pathlib import Path


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The docstring as written, and the default of every option that has one in its help."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if not any(action.default is v for v in (None, False, argparse.SUPPRESS)) and "%(default)" not in text:
            text += " (default: %(default)s)"
        return text


def script_parser(doc: str) -> argparse.ArgumentParser:
    """A parser whose ``--help`` shows the script's docstring whole (its first paragraph as the description, the rest,
    with its usage lines, after the options) and each option's default."""
    if os.getcwd() not in sys.path:  # env ids such as my_module:MyEnv-v0 find my_module here, as python -m does
        sys.path.insert(1, os.getcwd())  # after the scripts' folder, which python puts first
    head, _, rest = doc.strip().partition("\n\n")
    return argparse.ArgumentParser(description=head, epilog=rest or None, formatter_class=_HelpFormatter)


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
