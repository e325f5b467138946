"""Sweep files: the ready ones expand into the trials they promise; bad ones stop with one line
naming the key; the project and `ncpa-bench sweep --dry-run` work without Ray, and a real sweep
without Ray says how to install it. No Ray is started here (tests/test_sweep_ray.py runs trials)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.sweep_spec import SweepError, load_sweep, parse_sweep

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = ROOT / "benchmarks" / "sweeps"
SMALL = """
seeds = [0, 1]
[train]
episodes = 4
[evaluate]
episodes = 2
[[envs]]
id = "NCPA-StaticSI-v0"
grid = { r0 = [95, 30] }
[[agents]]
type = "po4ncpa"
config = { ensemble_size = 2 }
[[agents]]
type = "reference"
name = "fitting"
"""


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.slow
def test_ready_sweep_files():
    names = sorted(p.stem for p in SWEEPS.glob("*.toml"))
    assert names == ["dynamic-pc", "dynamic-si", "metis-vvc", "r0-sweep", "robustness-static-si", "smoke",
                     "static-pc", "static-si"]
    for path in SWEEPS.glob("*.toml"):
        sweep = load_sweep(path)
        assert sweep.name == path.stem and sweep.trials
        assert {t.agent for t in sweep.trials} >= {"po4ncpa", "open-loop", "fitting"}

    r0 = load_sweep(SWEEPS / "r0-sweep.toml")
    assert r0.env_keys == ["r0"]
    po = [t for t in r0.trials if t.kind == "po4ncpa"]
    assert sorted({t.env_kwargs["r0"] for t in po}) == [10.0, 15.0, 20.0, 30.0, 95.0]
    assert all(t.env_id == "NCPA-DynamicSI-v0" and t.env_kwargs["remove_tip_tilt"] is False for t in r0.trials)
    assert len(po) == 5 * 3 and len([t for t in r0.trials if t.kind == "reference"]) == 5 * 3
    transfers = [t for t in r0.trials if t.kind == "transfer"]
    assert len(transfers) == 2 * 3 and all(t.phase == 1 for t in transfers)
    for t in transfers:  # the policy trained at 20 m, evaluated at 15 and 10 m
        src = r0.trial(t.source)
        assert src.env_kwargs["r0"] == 20.0 and src.seed == t.seed
        assert t.env_kwargs["r0"] in (15.0, 10.0) and t.point["trained_at"] == "r0=20"

    robustness = load_sweep(SWEEPS / "robustness-static-si.toml")  # bench errors, classical agents as references
    assert robustness.env_keys == ["dm_gain_error", "dm_shift", "bandwidth"]
    assert {t.agent for t in robustness.trials if t.kind == "reference"} >= {"fast-and-furious", "optics-feedback"}
    assert len([t for t in robustness.trials if t.kind == "po4ncpa"]) == 5 + 3 + 3  # one seed per bench
    assert [0.02, 0.0] in [t.env_kwargs.get("dm_shift") for t in robustness.trials]

    smoke = load_sweep(SWEEPS / "smoke.toml")
    assert len(smoke.trials) == 2 * 2 + 2 * 2  # a 2 x 2 PO4NCPA grid (r0 x seed) + 2 references x 2 r0


def test_grid_expansion_and_names(tmp_path):
    text = SMALL.replace("config = { ensemble_size = 2 }",
                         "config = { ensemble_size = 2 }\ngrid = { lr_policy = [3e-4, 1e-3] }")
    sweep = load_sweep(_write(tmp_path, text))
    po = [t for t in sweep.trials if t.kind == "po4ncpa"]
    assert len(po) == 2 * 2 * 2  # lr x r0 x seed
    assert sweep.agent_keys == ["lr_policy"] and sweep.env_keys == ["r0"]
    names = {t.name for t in po}
    assert "po4ncpa-lr_policy=0.001__StaticSI-v0-r0=30__s1" in names
    t = next(t for t in po if t.name == "po4ncpa-lr_policy=0.001__StaticSI-v0-r0=30__s1")
    assert t.env_kwargs == {"r0": 30.0} and isinstance(t.env_kwargs["r0"], float)
    assert t.agent_config == {"preset": "paper", "overrides": {"ensemble_size": 2, "lr_policy": 1e-3}}
    assert t.point == {"r0": 30.0, "lr_policy": 1e-3} and t.seed == 1
    assert len({x.group for x in po}) == 4  # the seeds of one configuration share a row


@pytest.mark.parametrize("change,needle", [
    (("seeds = [0, 1]", "seeds = [0, 1]\nlearning_rate = 3"), "unknown key 'learning_rate'"),
    (("episodes = 4", "episodes = 4\nepisdes = 3"), "[train]: unknown key 'episdes'"),
    (("NCPA-StaticSI-v0", "NCPA-Nope-v0"), "unknown env 'NCPA-Nope-v0'"),
    (("r0 = [95, 30]", "r0 = []"), "grid.r0: empty grid"),
    (("r0 = [95, 30]", "r00 = [95]"), "unknown env keyword 'r00'"),
    (("ensemble_size = 2", "ensemble_sise = 2"), "config.ensemble_sise: unknown PO4NCPAConfig field"),
    (("name = \"fitting\"", "name = \"fiting\""), "unknown reference 'fiting'"),
    (("type = \"po4ncpa\"", "type = \"po4ncpa\"\npreset = \"fast\""), "unknown preset 'fast'"),
    (("seeds = [0, 1]", "seeds = []"), "seeds"),
    (("[train]\nepisodes = 4", "[train]"), "give a training budget"),
])
def test_bad_sweep_files_stop_with_one_line_naming_the_key(tmp_path, capsys, change, needle):
    from benchmarks.cli import main

    old, new = change
    assert old in SMALL
    path = _write(tmp_path, SMALL.replace(old, new, 1))
    with pytest.raises(SweepError, match=None) as exc:
        load_sweep(path)
    assert needle in str(exc.value) and "\n" not in str(exc.value)
    assert main(["sweep", str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err and err.startswith("ncpa-bench sweep: error: s.toml: ")


def test_bad_values_and_transfers():
    base = {"train": {"episodes": 2}, "envs": [{"id": "NCPA-StaticSI-v0", "grid": {"r0": [20, 10]}}],
            "agents": [{"type": "po4ncpa"}]}
    with pytest.raises(SweepError, match=r"\[resources\]\.cpus: must be > 0"):
        parse_sweep({**base, "resources": {"cpus": 0}})
    with pytest.raises(SweepError, match=r"config: .*action_scale|config"):
        parse_sweep({**base, "agents": [{"type": "po4ncpa", "config": {"action_scale": "big"}}]})
    with pytest.raises(SweepError, match=r"\[\[transfers\]\] #1.from: no 'po4ncpa' training trial"):
        parse_sweep({**base, "transfers": [{"agent": "po4ncpa", "from": {"r0": 30}, "to": {"r0": [15]}}]})
    with pytest.raises(SweepError, match=r"\[\[transfers\]\] #1.agent"):
        parse_sweep({**base, "transfers": [{"agent": "ppo", "from": {"r0": 20}, "to": {"r0": [15]}}]})
    sw = parse_sweep({**base, "transfers": [{"agent": "po4ncpa", "from": {"r0": 20}, "to": {"r0": [15, 5]}}]})
    assert [t.env_kwargs["r0"] for t in sw.trials if t.kind == "transfer"] == [15.0, 5.0]
    with pytest.raises(SweepError, match=r"\[\[agents\]\] #1.hyperparams.lerning_rate"):
        parse_sweep({**base, "agents": [{"type": "sb3", "algo": "ppo", "hyperparams": {"lerning_rate": 1}}]})
    with pytest.raises(SweepError, match=r"algo: unknown SB3 algorithm 'dqn'"):
        parse_sweep({**base, "agents": [{"type": "sb3", "algo": "dqn"}]})


def _without_ray(code: str, tmp_path: Path) -> subprocess.CompletedProcess:
    # sys.modules["ray"] = None makes every `import ray` fail, as on an install without Ray
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-c", "import sys; sys.modules['ray'] = None\n" + code],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_without_ray(tmp_path):
    out = tmp_path / "out"
    proc = _without_ray(
        "import baselines, ncpa_gym, po4ncpa_agent, benchmarks.sweep, benchmarks.sweep_report\n"
        "from benchmarks.cli import main\n"
        "assert main(['sweep', 'smoke', '--dry-run']) == 0\n"
        f"sys.exit(main(['sweep', 'smoke', '--out', {str(out)!r}]))\n", tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "po4ncpa__StaticSI-v0-r0=95__s0" in proc.stdout  # the dry run listed the trials
    err = proc.stderr.strip().splitlines()
    assert err[-1].startswith("ncpa-bench sweep: error: ncpa-bench sweep needs Ray Tune: pip install -e '.[sweep]'")
    assert "Traceback" not in proc.stderr
    assert not list((out / "trials").glob("*/results.json"))
