"""`ncpa-bench sweep` on a real local Ray (2 CPUs, one per worker of this module) with tiny trials.

A 2 x 2 grid completes with one table; a trial that raises is retried and reported as failed while
the other finishes; a sweep killed part-way completes on rerun without redoing finished trials, and
the resumed PO4NCPA trial ends exactly where an uninterrupted run ends.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="Ray Tune is the optional [sweep] extra (bash scripts/setup.sh installs it)")
pytest.importorskip("ray.tune")

from benchmarks.sweep import run_sweep  # noqa: E402
from benchmarks.sweep_spec import load_sweep  # noqa: E402
from benchmarks.sweep_trial import CHECKPOINT, RESULTS, read_status, run_trial, trial_dir  # noqa: E402

# one worker runs them all, on one local Ray; Ray Tune is another library (not in the default run)
pytestmark = [pytest.mark.xdist_group("ray"), pytest.mark.integration]
ROOT = Path(__file__).resolve().parents[1]
TINY = ('config = { ensemble_size = 2, dyn_channels = [4, 8], dyn_hidden = 32, policy_channels = [4, 8], '
        'policy_hidden = [32], batch_size = 16, warmup_episodes = 2, dynamics_iterations = 2, policy_iterations = 2 }')


@pytest.fixture(scope="session")
def local_ray():
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 1024**2, log_to_driver=False,
                 logging_level="WARNING")
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


def _sweep_file(tmp_path: Path, body: str, name: str = "t") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'name = "{name}"\n' + body, encoding="utf-8")
    return path


def test_grid_2x2_completes_with_one_table(local_ray, tmp_path):
    path = _sweep_file(tmp_path, f"""
seeds = [0, 1]
[train]
episodes = 4
checkpoint_every = 2
[evaluate]
episodes = 2
[[envs]]
id = "NCPA-StaticSI-v0"
grid = {{ r0 = [95, 30] }}
[[agents]]
type = "po4ncpa"
{TINY}
""")
    out = tmp_path / "out"
    run = run_sweep(path, out, log=None)
    assert run.failed == [] and len(run.ran) == 4 and run.skipped == []
    rep = json.loads((out / "summary.json").read_text())
    assert rep["counts"] == {"finished": 4, "failed": 0, "unfinished": 0, "pending": 0}
    assert len(rep["trials"]) == 4 and len(rep["groups"]) == 2
    for g in rep["groups"]:  # one row per r0, mean and spread over the two seeds
        st = g["stats"]["strehl_mean"]
        assert g["n_finished"] == 2 and sorted(g["seeds"]) == [0, 1] and st["n"] == 2
        assert 0 < st["min"] <= st["mean"] <= st["max"] <= 1 and st["std"] >= 0
    assert {g["point"]["r0"] for g in rep["groups"]} == {95.0, 30.0}
    md = (out / "summary.md").read_text()
    assert md.count("| po4ncpa | NCPA-StaticSI-v0 |") == 2 and "| 2/2 |" in md and " ± " in md
    fig = out / rep["figures"]["strehl_mean_vs_r0"]
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for t in run.sweep.trials:  # every trial: its results and its exact-resume checkpoint
        d = trial_dir(out, t.name)
        data = json.loads((d / RESULTS).read_text())
        assert data["training"]["episodes"] == 4 and data["evaluation"]["n_episodes"] == 2
        assert data["evaluation"]["env_id"] == "NCPA-StaticSI-v0" and (d / CHECKPOINT).is_file()
        assert read_status(d)["state"] == "finished" and read_status(d)["attempts"] == 1
    # rerunning the finished sweep runs nothing
    again = run_sweep(path, out, log=None)
    assert sorted(again.skipped) == sorted(t.name for t in run.sweep.trials) and again.ran == []


def test_failing_trial_is_retried_then_reported(local_ray, tmp_path):
    # PPO refuses batch_size = 1 (its advantage normalisation): that trial raises on every attempt
    path = _sweep_file(tmp_path, """
retries = 1
[train]
episodes = 2
[evaluate]
episodes = 1
[[envs]]
id = "NCPA-StaticSI-v0"
[[agents]]
name = "broken-ppo"
type = "sb3"
algo = "ppo"
hyperparams = { batch_size = 1, n_steps = 8 }
[[agents]]
type = "reference"
name = "fitting"
""")
    out = tmp_path / "out"
    lines: list[str] = []
    run = run_sweep(path, out, log=lines.append)
    bad = "broken-ppo__StaticSI-v0__s0"
    assert run.failed == [bad]
    st = read_status(trial_dir(out, bad))
    assert st["state"] == "failed" and st["attempts"] == 2 and "batch_size" in st["error"]
    assert (trial_dir(out, "fitting__StaticSI-v0") / RESULTS).is_file()
    rep = json.loads((out / "summary.json").read_text())
    assert rep["counts"]["finished"] == 1 and rep["counts"]["failed"] == 1
    md = (out / "summary.md").read_text()
    assert "## Failed trials" in md and f"`{bad}` after 2 attempt(s)" in md
    assert any(f"retrying {bad}" in line for line in lines) and any(f"FAILED {bad}" in line for line in lines)
    assert any("1/2 done" in line and "1 failed" in line for line in lines)


def _episodes(ckpt: Path) -> int:
    import torch

    return int(torch.load(ckpt, map_location="cpu", weights_only=True)["counters"]["num_episodes"])


def test_killed_sweep_resumes_where_it_stopped(local_ray, tmp_path):
    episodes = 100
    path = _sweep_file(tmp_path, f"""
[train]
episodes = {episodes}
checkpoint_every = 4
[evaluate]
episodes = 2
[[envs]]
id = "NCPA-StaticSI-v0"
[[agents]]
type = "po4ncpa"
{TINY}
[[agents]]
type = "reference"
name = "open-loop"
""")
    out = tmp_path / "out"
    po, ref = "po4ncpa__StaticSI-v0__s0", "open-loop__StaticSI-v0"
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    # the real command, on the same Ray (a cluster address), killed once the reference has finished
    # and the training has written a checkpoint
    proc = subprocess.Popen([sys.executable, "-m", "benchmarks.cli", "sweep", str(path), "--out", str(out),
                             "--address", local_ray], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    ckpt = trial_dir(out, po) / CHECKPOINT
    deadline = time.monotonic() + 240
    try:
        while not ((trial_dir(out, ref) / RESULTS).is_file() and ckpt.is_file()):
            assert proc.poll() is None, proc.stderr.read()[-3000:]
            assert time.monotonic() < deadline, "the sweep did not reach its first checkpoint"
            time.sleep(0.1)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stderr.close()
    assert not (trial_dir(out, po) / RESULTS).is_file(), "the training finished before it was killed"
    killed_at = _episodes(ckpt)
    assert 0 < killed_at < episodes
    ref_time = (trial_dir(out, ref) / RESULTS).stat().st_mtime_ns

    run = run_sweep(path, out, log=None)
    assert run.skipped == [ref] and run.ran == [po] and run.failed == []
    assert (trial_dir(out, ref) / RESULTS).stat().st_mtime_ns == ref_time  # not redone
    st = read_status(trial_dir(out, po))
    resumed_from = st["resumed_from_episode"]
    assert st["state"] == "finished" and resumed_from[0] == 0 and resumed_from[-1] >= killed_at > 0
    resumed = json.loads((trial_dir(out, po) / RESULTS).read_text())
    assert resumed["training"]["episodes"] == episodes == _episodes(ckpt)

    # the same trial uninterrupted (in this process, no Ray): the same episodes and the same result
    sweep = load_sweep(path)
    fresh = run_trial(sweep.trial(po), tmp_path / "fresh")
    assert fresh["train_episodes"] == episodes
    assert fresh["strehl_mean"] == pytest.approx(resumed["summary"]["strehl_mean"], rel=1e-6)
    assert fresh["reward_mean"] == pytest.approx(resumed["summary"]["reward_mean"], rel=1e-6)
