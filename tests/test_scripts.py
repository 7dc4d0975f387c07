"""The experiment scripts end to end on tiny budgets: outputs, resumption, tables."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).parent.parent / "scripts"


def run(script, *args, ok=True):
    """stdout of a successful run, or (``ok=False``) stderr of a run that must fail."""
    out = subprocess.run([sys.executable, str(SCRIPTS / script), *map(str, args)], capture_output=True, text=True, check=False)
    assert (out.returncode == 0) is ok, out.stderr[-2000:]
    return out.stdout if ok else out.stderr


@pytest.mark.parametrize("agent", ["mlp5", "vqc"])
def test_random_buffer_script_writes_tables_and_resumes(tmp_path, agent):
    args = [
        "--out",
        tmp_path,
        "--buffers",
        30,
        "--agents",
        agent,
        "--seeds",
        0,
        "--quantum-steps",
        60,
        "--classical-steps",
        60,
        "--eval-every",
        30,
        "--authors-every",
        20,
        "--quiet",
    ]
    first = run("paper_random_buffers.py", *args)
    assert "1 runs to do" in first
    runs = (tmp_path / "runs.csv").read_text().splitlines()
    assert len(runs) == 2 and f"paper_{agent}_n30_lr0.01_s0" in runs[1]
    evaluations = (tmp_path / "evaluations.csv").read_text()
    assert evaluations.count(",paper,") == 2 and evaluations.count(",authors,") == 3
    assert (tmp_path / "models" / f"paper_{agent}_n30_lr0.01_s0.zip").exists()
    assert "0 runs to do (1 already" in run("paper_random_buffers.py", *args)  # resumed: nothing redone
    table = (tmp_path / "table.md").read_text()
    assert ("MLP 5x5" if agent == "mlp5" else "VQC cyclic DRU") in table and "| 1 |" in table
    glob = run("globality_test.py", "--models", tmp_path / "models", "--out", tmp_path / "glob", "--cap", 1000)
    assert "reached the cap" in glob and (tmp_path / "glob" / "globality.csv").exists()


def test_expert_script_and_bad_option(tmp_path):
    out = run(
        "paper_expert_buffers.py",
        "--out",
        tmp_path,
        "--buffers",
        25,
        "--agents",
        "mlp4",
        "--seeds",
        0,
        "--steps",
        40,
        "--eval-every",
        20,
    )
    assert "MLP 4x4 (50x2) | 25 | 1 |" in out
    assert json.loads((tmp_path / "settings.json").read_text())["steps"] == 40
    # resuming into the same folder with other settings would mix two experiments: refused, nothing written
    before = (tmp_path / "runs.csv").read_text()
    err = run("paper_expert_buffers.py", "--out", tmp_path, "--agents", "mlp4", "--steps", 80, "--amsgrad", ok=False)
    assert "other settings" in err and "steps: 40 there, 80 now" in err and "amsgrad: False there, True now" in err
    assert (tmp_path / "runs.csv").read_text() == before
    assert "must be JSON" in run("paper_random_buffers.py", "--out", tmp_path, "--option", "threshold=oops", ok=False)


def test_expert_script_quantum_lr_option_is_checked(tmp_path):
    for bad in ("50:0.001", "50=fast"):
        assert "N=LR pairs" in run("paper_expert_buffers.py", "--out", tmp_path, "--quantum-lr", bad, ok=False)


def test_csv_rows_with_other_columns_are_refused(tmp_path):
    sys.path.insert(0, str(SCRIPTS))
    try:
        from _experiments import append_rows, read_rows
    finally:
        sys.path.remove(str(SCRIPTS))
    path = tmp_path / "runs.csv"
    append_rows(path, [dict(run="a", final=1.0)])
    append_rows(path, [dict(run="b", final=2.0)])
    with pytest.raises(ValueError, match="another version"):
        append_rows(path, [dict(run="c", final=3.0, learning_rate=0.1)])
    assert read_rows(path) == [dict(run="a", final="1.0"), dict(run="b", final="2.0")]
