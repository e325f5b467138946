"""``ncpa-bench robustness``: the real command in a subprocess on a tiny budget writes its table,
figure and results; bad arguments exit non-zero with a clear message."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", MPLBACKEND="Agg")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "benchmarks.cli", "robustness", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_short_robustness_run_writes_its_table_and_figure(tmp_path):
    out = tmp_path / "rob"
    done = run("--env", "NCPA-StaticPC-v0", "--error", "dm_shift", "--values", "0,0.05",
               "--agents", "open-loop,fitting,efc", "--episodes", "2", "--steps", "4", "--out", str(out),
               "--no-progress")
    assert done.returncode == 0, done.stderr
    data = json.loads((out / "results.json").read_text())
    rob = data["robustness"]
    assert rob["error"] == "dm_shift" and rob["values"] == [0.0, 0.05]
    assert rob["metric"] == "coronagraphic_light_mean"
    assert sorted(rob["by_agent"]) == ["efc", "fitting", "open-loop"]
    assert [run["env_kwargs"]["dm_shift"] for run in data["runs"]] == [[0.0, 0.0], [0.05, 0.0]]
    # the same screens at every magnitude: open loop does not see the DM
    assert rob["by_agent"]["open-loop"][0] == rob["by_agent"]["open-loop"][1]
    # the oracle's commands, on a DM shifted by 5 % of the pupil, leave more light
    assert rob["by_agent"]["fitting"][1] > 1.5 * rob["by_agent"]["fitting"][0]
    assert (out / data["figures"]["robustness"]).read_bytes()[:8] == PNG_MAGIC
    summary = (out / "summary.md").read_text()
    assert "| efc |" in summary and "dm_shift = 0.05" in summary
    # each cell: the metric, the residual RMS and the episodes at the DM stroke, k / n
    assert "episodes at DM stroke" in summary
    row = next(line for line in summary.splitlines() if line.startswith("| open-loop |"))
    assert all(cell.strip().endswith(" / 0 / 2") for cell in row.strip("|").split("|")[1:])
    assert "dm_shift = 0.05" in done.stdout


@pytest.mark.slow
def test_bad_error_name_and_magnitude_are_refused(tmp_path):
    done = run("--error", "dm_gain", "--out", str(tmp_path / "a"))
    assert done.returncode == 2 and "unknown bench error 'dm_gain'" in done.stderr
    done = run("--error", "bandwidth", "--values", "-0.1", "--agents", "open-loop", "--episodes", "1",
               "--out", str(tmp_path / "b"), "--no-progress")
    assert done.returncode == 2 and "bandwidth must be in [0, 0.5]" in done.stderr
