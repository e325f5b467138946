"""ncpa-bench: the real command in subprocesses on tiny budgets (all started at once, then checked).

Checks results.json against the schema (keys and types), that every figure exists and is a valid
PNG, that `envs` lists the six ids, and that bad arguments exit non-zero with a clear message.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV_IDS = ("NCPA-StaticSI-v0", "NCPA-DynamicSI-v0", "NCPA-StaticPC-v0", "NCPA-DynamicPC-v0",
           "NCPA-StaticVVC-v0", "NCPA-DynamicVVC-v0")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("traces", "long_exposure", "contrast", "modal_rms")


def _env():
    env = dict(os.environ)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    env["MPLBACKEND"] = "Agg"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _start(*args: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "benchmarks.cli", *args]
    return subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


class _Runs(dict):
    """Lazily started commands: ``runs[key]`` is ``(returncode, stdout, stderr)``.

    Without pytest-xdist every command is started at once when the fixture is set up (they are
    independent, so they overlap); under xdist (``-n``) each worker starts only the commands its
    own tests need, so nothing runs twice.
    """

    def __init__(self, tmp: Path):
        super().__init__()
        self.tmp = tmp
        missing = tmp / "no_such_checkpoint.pt"
        self.commands = {
            "pc": ("compare", "--env", "NCPA-StaticPC-v0", "--agents", "open-loop,fitting", "--episodes", "2",
                   "--out", str(tmp / "pc"), "--no-progress"),
            "dyn": ("paper", "dynamic-si", "--agents", "open-loop,fitting-delay", "--steps", "30",
                    "--out", str(tmp / "dyn"), "--no-progress"),
            "r0": ("paper", "r0-sweep", "--r0", "95,15", "--steps", "25", "--out", str(tmp / "r0"),
                   "--no-progress"),
            "envs": ("envs", "--no-progress"),
            "bad_env": ("compare", "--env", "NCPA-Nope-v0", "--agents", "open-loop", "--out", str(tmp / "x")),
            "bad_agent": ("compare", "--agents", "open-loop,pid-controller", "--out", str(tmp / "x")),
            "missing_ckpt": ("compare", "--agents", f"open-loop,po4ncpa:{missing}", "--out", str(tmp / "x")),
        }
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, key: str) -> None:
        if key not in self.procs:
            self.procs[key] = _start(*self.commands[key])

    def __missing__(self, key: str):
        self.start(key)
        out, err = self.procs[key].communicate(timeout=300)
        self[key] = (self.procs[key].returncode, out, err)
        return self[key]

    def close(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    handles = _Runs(tmp_path_factory.mktemp("bench"))
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        for key in handles.commands:
            handles.start(key)
    yield handles
    handles.close()


def _check_png(path: Path) -> None:
    import matplotlib.image as mpimg

    assert path.is_file(), f"missing figure {path}"
    with open(path, "rb") as fh:
        assert fh.read(8) == PNG_MAGIC, f"{path} is not a PNG"
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4) and img.shape[0] > 200 and img.shape[1] > 200, img.shape


def _is_float(x) -> bool:
    return isinstance(x, float) and math.isfinite(x)


def _check_trace(tr, n_episodes: int, n_frames: int) -> None:
    assert isinstance(tr, list) and len(tr) == n_episodes
    for ep in tr:
        assert isinstance(ep, list) and len(ep) == n_frames
        assert all(_is_float(v) for v in ep)


def _check_results(outdir: Path, env_id: str, agents: list[str], n_episodes: int, n_steps: int,
                   coronagraphic: bool, protocol: str) -> dict:
    data = json.loads((outdir / "results.json").read_text())
    top = {"schema": str, "schema_version": int, "command": str, "env_id": str, "env_kwargs": dict,
           "protocol": str, "n_episodes": int, "n_steps": int, "seed": int, "created_utc": str,
           "wall_time_s": float, "versions": dict, "figures": dict, "agents": dict,
           "focal_grid_lambda_d": list, "ideal_image": list}
    for key, typ in top.items():
        assert isinstance(data.get(key), typ), (key, type(data.get(key)))
    assert data["schema"] == "ncpa-bench-results" and data["schema_version"] == 1
    assert data["env_id"] == env_id and data["protocol"] == protocol
    assert (data["n_episodes"], data["n_steps"]) == (n_episodes, n_steps)
    assert list(data["agents"]) == agents
    for name, res in data["agents"].items():
        assert res["agent"] == name and res["env_id"] == env_id
        for key in ("strehl_mean", "residual_rms_nm_median", "residual_rms_control_nm_median", "reward_mean",
                    "strehl_median", "strehl_long_exposure", "return_mean"):
            assert _is_float(res[key]), (name, key, res[key])
        assert 0.0 < res["strehl_mean"] <= 1.0
        if coronagraphic:
            assert _is_float(res["coronagraphic_light_mean"]) and res["coronagraphic_light_mean"] > 0
            _check_trace(res["coronagraphic_light"], n_episodes, n_steps + 1)
        else:
            assert res["coronagraphic_light_mean"] is None and res["coronagraphic_light"] is None
        _check_trace(res["reward"], n_episodes, n_steps)
        for key in ("strehl", "residual_rms_nm", "residual_rms_control_nm"):
            _check_trace(res[key], n_episodes, n_steps + 1)
        assert len(res["modal_rms_nm"]) == len(res["mode_indices"]) == 55
        assert len(res["separation_lambda_d"]) == len(res["contrast_psf"]) == len(res["contrast_image"]) > 3
        assert len(res["long_exposure_psf"]) == 33 and len(res["long_exposure_psf"][0]) == 33
        assert isinstance(res["metadata"]["spec"], str)
        for key in ("best_episode", "median_episode", "worst_episode"):
            assert isinstance(res[key], int) and 0 <= res[key] < n_episodes
    # the per-agent blocks are exactly EvaluationResult.to_dict()
    from ncpa_gym.evaluation import EvaluationResult

    for res in data["agents"].values():
        assert EvaluationResult.from_dict(res).to_dict() == res
    assert set(data["figures"]) == set(FIGURES)
    for rel in data["figures"].values():
        _check_png(outdir / rel)
    summary = (outdir / "summary.md").read_text()
    assert all(a in summary for a in agents)
    return data


@pytest.mark.slow
def test_compare_static_pc(runs, tmp_path):
    rc, out, err = runs["pc"]
    assert rc == 0, err[-3000:]
    assert "| agent |" in out and "open-loop" in out and "fitting" in out
    data = _check_results(runs.tmp / "pc", "NCPA-StaticPC-v0", ["open-loop", "fitting"], 2, 20, True, "static")
    ol, fit = data["agents"]["open-loop"], data["agents"]["fitting"]
    assert fit["coronagraphic_light_mean"] < ol["coronagraphic_light_mean"]
    assert fit["residual_rms_control_nm_median"] < 1.0 < ol["residual_rms_control_nm_median"]
    assert data["paper_reference"] is None
    # `ncpa-bench plot` re-draws the same figures from results.json alone
    from benchmarks.cli import main

    assert main(["plot", str(runs.tmp / "pc"), "--out", str(tmp_path)]) == 0
    for name in FIGURES:
        _check_png(tmp_path / f"{name}.png")


@pytest.mark.slow
def test_paper_dynamic_si(runs):
    rc, out, err = runs["dyn"]
    assert rc == 0, err[-3000:]
    assert "paper Strehl" in out and "95.40 %" in out and "99.60 %" in out  # the paper's number beside the measured one
    data = _check_results(runs.tmp / "dyn", "NCPA-DynamicSI-v0", ["open-loop", "fitting-delay"], 1, 30,
                          False, "dynamic")
    assert data["experiment"] == "dynamic-si"
    assert data["paper_reference"]["numbers"]["open-loop"]["strehl"] == pytest.approx(0.954)


@pytest.mark.slow
def test_envs_lists_the_six_ids(runs):
    rc, out, err = runs["envs"]
    assert rc == 0, err[-3000:]
    header = next(line for line in out.splitlines() if line.startswith("| parameter"))
    assert [c.strip() for c in header.strip("|").split("|")][1:] == list(ENV_IDS)
    for param in ("focal_plane", "r0", "wind_speed", "num_modes", "noise", "DM modes (Noll)"):
        assert f"| {param}" in out


@pytest.mark.parametrize("case,needle", [
    ("bad_env", "unknown env 'NCPA-Nope-v0'"),
    ("bad_agent", "unknown agent 'pid-controller'"),
    ("missing_ckpt", "checkpoint file not found"),
])
def test_bad_arguments_exit_nonzero_with_a_message(runs, case, needle):
    rc, out, err = runs[case]
    assert rc == 2, (rc, err)
    assert needle in err and "error:" in err
    assert "Traceback" not in err
    assert "usage: ncpa-bench compare" in err


@pytest.mark.parametrize("sub", ["compare", "paper", "speed", "envs", "models", "plot", "sweep"])
def test_help_of_each_subcommand(sub, capsys):
    from benchmarks.cli import main

    with pytest.raises(SystemExit) as exc:
        main([sub, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert f"ncpa-bench {sub}" in text and "--" in text


def test_agent_spec_parsing(tmp_path):
    from benchmarks.cli import CLIError, agent_labels, parse_agent_specs

    ckpt = tmp_path / "agent.pt"
    ckpt.write_bytes(b"")
    specs = parse_agent_specs(f" open-loop, Fitting_Delay ,po4ncpa:{ckpt},PO4NCPA:{ckpt}")
    assert specs == ["open-loop", "fitting-delay", f"po4ncpa:{ckpt}", f"po4ncpa:{ckpt}"]
    assert agent_labels(specs) == ["open-loop", "fitting-delay", "po4ncpa:agent", "po4ncpa:agent#2"]
    for bad in ("", "fitting:x.pt", "po4ncpa", "po4ncpa:", "nope"):
        with pytest.raises(CLIError):
            parse_agent_specs(bad)


def test_paper_reference_numbers_match_spec():
    from benchmarks.experiments import EXPERIMENTS, PAPER_R0_RMS_NM

    assert set(EXPERIMENTS) == {"static-si", "static-pc", "dynamic-si", "dynamic-pc", "metis-vvc", "r0-sweep"}
    assert EXPERIMENTS["static-si"].paper["po4ncpa"]["rms_control_bmw"] == (9, 17, 26)
    assert EXPERIMENTS["dynamic-pc"].paper["fitting-delay"]["coronagraphic_light"] == pytest.approx(0.00257)
    assert EXPERIMENTS["metis-vvc"].env_id == "NCPA-DynamicVVC-v0"
    assert EXPERIMENTS["r0-sweep"].env_kwargs == {"remove_tip_tilt": False}
    assert PAPER_R0_RMS_NM == (520.0, 1336.0, 1902.0, 2412.0, 3377.0)


def test_agent_speed_output_parsing():
    from benchmarks.cli import parse_agent_speed_output

    text = ("PO4NCPA speed on x86_64, torch 2.3, 1 thread(s), device cpu\n"
            "what                              value\n"
            "--------------------------------  ----------\n"
            "policy forward, batch 1 (median)  0.226 ms\n"
            "training episode: total           1679 ms\n")
    header, rows = parse_agent_speed_output(text)
    assert header.startswith("PO4NCPA speed")
    assert rows == [("policy forward, batch 1 (median)", "0.226 ms"), ("training episode: total", "1679 ms")]


@pytest.mark.slow
def test_sign_ambiguity_tables(tmp_path, capsys):
    """The ceilings order as physics says, and the sign test's true rewards rank the commands."""
    import ncpa_gym  # noqa: F401
    from benchmarks.research.sign_ambiguity import main
    from po4ncpa_agent import PO4NCPA, PO4NCPAConfig

    agent = PO4NCPA("NCPA-StaticSI-v0", PO4NCPAConfig(ensemble_size=2, warmup_episodes=0), verbose=0)
    agent.save(tmp_path / "fresh.pt", include_replay=False)
    assert main(["--episodes", "3", "--checkpoint", str(tmp_path / "fresh.pt")]) == 0
    lines = [line.split("|")[1:-1] for line in capsys.readouterr().out.splitlines()
             if line.startswith("| ") and "%" in line]
    strehl = {cells[0].strip(): float(cells[1].strip(" %")) for cells in lines if len(cells) == 2}
    assert strehl["none (open loop)"] < strehl["odd orders"] < strehl["odd + order 2"]
    assert strehl["odd + order 2"] < strehl["odd + orders 2, 4"] < strehl["all (fitting)"]
    sign_rows = [cells for cells in lines if len(cells) == 7]
    assert len(sign_rows) == 4
    for cells in sign_rows:
        plus, minus, zero = (float(v) for v in cells[3].split("/"))
        assert plus > zero > minus  # correcting the even modes helps, doubling them hurts


def test_r0_sweep_loads_no_shipped_policy_of_the_registered_physics():
    """The shipped dynamic-SI policy was trained with tip/tilt removed: the r0 sweep (tip/tilt
    kept) does not take it as its default PO4NCPA, unless --po4ncpa names one."""
    from benchmarks.agents import default_agents

    assert not any(s.startswith("po4ncpa") for s in default_agents("NCPA-DynamicSI-v0", shipped=False))
    assert default_agents("NCPA-DynamicSI-v0", "x.pt", shipped=False)[-1] == "po4ncpa:x.pt"
    # with the shipped ones, a given checkpoint takes the place of the paper's agent only
    assert default_agents("NCPA-DynamicSI-v0", "x.pt")[-3:] == [
        "po4ncpa:x.pt", "po4ncpa-tracked:benchmarks/data/po4ncpa_tracked_dynamic_si.pt",
        "po4ncpa:benchmarks/data/po4ncpa_imitation_dynamic_si.pt"]


@pytest.mark.slow
def test_r0_sweep_runs_the_policy_shipped_for_each_r0(runs):
    """Where a policy trained at an r0 is shipped (benchmarks/data/po4ncpa_r0_sweep_R0m.pt, and
    the latent-state one with the acquisition, po4ncpa_latent_acquired_r0_sweep_R0m.pt), the
    sweep runs it at that r0; below 20 m it runs the 20 m one (the paper's transfer run); where
    neither applies, no PO4NCPA row."""
    from benchmarks.agents import r0_sweep_agents, shipped_r0_checkpoint

    assert shipped_r0_checkpoint(95) is not None and shipped_r0_checkpoint(15) is None
    assert list(r0_sweep_agents(95)) == ["po4ncpa (trained at this r0)", "po4ncpa-tracked (trained at this r0)"]
    assert list(r0_sweep_agents(15)) == ["po4ncpa (r0 = 20 m policy)", "po4ncpa-tracked (r0 = 20 m policy)"]
    rc, out, err = runs["r0"]
    assert rc == 0, err[-3000:]
    rows = [line for line in out.splitlines() if line.startswith("| ") and "po4ncpa" in line]
    assert len(rows) == 4 and rows[0].startswith("| 95 | po4ncpa (trained at this r0) |")
    assert rows[1].startswith("| 95 | po4ncpa-tracked (trained at this r0) |")
    assert rows[2].startswith("| 15 | po4ncpa (r0 = 20 m policy) |")
    assert rows[3].startswith("| 15 | po4ncpa-tracked (r0 = 20 m policy) |")
    # the frames at the DM stroke, k of the 6 summary frames (frames 20-25)
    assert "| frames at DM stroke |" in out
    assert all(re.search(r"\| \d / 6 \|", row) for row in rows)
    data = json.loads((runs.tmp / "r0" / "results.json").read_text())
    refs = ["open-loop", "fitting", "fitting-delay", "fast-and-furious"]
    assert [sorted(run["agents"]) for run in data["runs"]] == [
        sorted(refs + ["po4ncpa (trained at this r0)", "po4ncpa-tracked (trained at this r0)"]),
        sorted(refs + ["po4ncpa (r0 = 20 m policy)", "po4ncpa-tracked (r0 = 20 m policy)"])]
    _check_png(runs.tmp / "r0" / "strehl_vs_r0.png")
