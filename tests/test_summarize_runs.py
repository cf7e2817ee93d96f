"""scripts/summarize_runs.py on hand-written workdirs with known numbers."""

import json
import subprocess
import sys

from conftest import REPO_ROOT


def _workdir(path, records, model):
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"__class__": "x", "model": model}))
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))


def test_table_reports_the_initial_and_last_validation(tmp_path):
    _workdir(tmp_path / "a", [
        {"event": "start", "step": 0},
        {"val/mae": 1.5, "val/rel<0.01": 2.0, "step": 0, "time": 1000.0},
        {"train/loss": 3.0, "step": 10, "time": 1030.0},
        {"val/mae": 0.5, "val/rel<0.01": 4.5, "step": 10, "time": 1060.0},
        {"train/loss": 2.0, "step": 20, "time": 1090.0},
        {"val/mae": 0.75, "val/rel<0.01": 12.25, "step": 20, "time": 1120.0},
        {"event": "end", "step": 20},
    ], {"propagation": "fixed", "perturbation": "uniform"})
    _workdir(tmp_path / "b", [{"train/loss": 3.0, "step": 5, "time": 10.0}],
             {"propagation": "plane_flow", "perturbation": "laplace"})
    res = subprocess.run([sys.executable, str(REPO_ROOT / "scripts" / "summarize_runs.py"), str(tmp_path / "a"),
                          str(tmp_path / "b")], capture_output=True, text=True, check=True)
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 4
    assert lines[2] == "| a | fixed | uniform | 20 | 2.0 | 1.5000 | 0.7500 | 2.00 | 12.25 | 0.5000 (10) |"
    assert lines[3] == "| b | plane_flow | laplace | 5 | n/a | n/a | n/a | n/a | n/a | n/a |"
    bad = subprocess.run([sys.executable, str(REPO_ROOT / "scripts" / "summarize_runs.py"), str(tmp_path / "nope")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "nope" in bad.stderr
