"""What a new user meets first: set-up output, progress bars in a log, agent labels as typed, the
table's number format, figures in which every agent shows, DM-stroke clipping reported, the env
keywords that the id fixes, clear errors for bad reset arguments that change nothing, and the one
line printed while the VVC operators are built.

Real envs and the real commands (subprocesses), nothing mocked.
"""

from __future__ import annotations

import fcntl
import json
import os
import pty
import re
import shutil
import struct
import subprocess
import sys
import termios
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import ncpa_gym  # noqa: F401  (registers the ids)
from ncpa_gym.evaluation import evaluate, make_eval_env
from benchmarks.registry import make_agent

ROOT = Path(__file__).resolve().parents[1]
LATENT_PC = ROOT / "benchmarks" / "data" / "po4ncpa_latent_static_pc.pt"


def _env(**extra: str) -> dict:
    env = dict(os.environ)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    env["MPLBACKEND"] = "Agg"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.update(extra)
    return env


def _bench(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "benchmarks.cli", *args], cwd=ROOT, env=_env(), text=True,
                          capture_output=True, timeout=600, **kw)


# ---------------------------------------------------------------------------- set-up
@pytest.mark.slow
def test_setup_reads_the_torch_pin_without_importing_torch_before_numpy(tmp_path):
    """scripts/setup.sh in a venv that has torch but no numpy yet (as right after it installs
    PyTorch's CPU build) prints no "Failed to initialize NumPy" up to the project install, which
    fails here only because this venv has no pip (nothing is downloaded)."""
    import torch

    site = Path(torch.__file__).resolve().parents[1]
    visible = tmp_path / "torch_only"
    visible.mkdir()
    for pattern in ("torch", "torchgen", "torch-*.dist-info", "typing_extensions.py", "sympy", "mpmath", "networkx",
                    "jinja2", "markupsafe", "filelock", "fsspec"):
        matches = list(site.glob(pattern))
        assert matches, f"{pattern} not found in {site}"
        for m in matches:
            (visible / m.name).symlink_to(m)
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts" / "setup.sh", repo / "scripts" / "setup.sh")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(repo / ".venv")], check=True)
    py = repo / ".venv" / "bin" / "python"
    venv_site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                    capture_output=True, text=True, check=True).stdout.strip())
    (venv_site / "torch_only.pth").write_text(str(visible) + "\n")
    premise = subprocess.run([str(py), "-c", "import importlib.util as u, torch; assert u.find_spec('numpy') is None"],
                             capture_output=True, text=True)
    assert premise.returncode == 0, premise.stderr
    assert "Failed to initialize NumPy" in premise.stderr  # the warning that setup.sh must not trigger
    env = {k: v for k, v in _env().items() if k != "PYTHONPATH"}
    run = subprocess.run(["bash", str(repo / "scripts" / "setup.sh")], env=env, capture_output=True, text=True,
                         timeout=300)
    out = run.stdout + run.stderr
    assert "No module named pip" in out, out  # it reached the install step
    assert "Failed to initialize NumPy" not in out, out


# ---------------------------------------------------------------------------- the compare command
@pytest.fixture(scope="module")
def compare_si(tmp_path_factory):
    """`ncpa-bench compare` as a user types it, progress bars on, its stderr a pipe (a log)."""
    out = tmp_path_factory.mktemp("compare_si")
    run = _bench("compare", "--agents", "open-loop,fitting", "--episodes", "2", "--steps", "3", "--out", str(out),
                 "--no-figures")
    assert run.returncode == 0, run.stderr
    return run, out


def test_no_progress_bar_escape_codes_in_a_log(compare_si):
    """tqdm's bars (one per agent inside one over the agents) are off when stderr is not a
    terminal; the one-line result of each agent is still printed."""
    run, _ = compare_si
    assert "\r" not in run.stderr and "\x1b[" not in run.stderr, run.stderr[:500]
    assert "\r" not in run.stdout and "\x1b[" not in run.stdout
    assert "open-loop on NCPA-StaticSI-v0 (static, 2 x 3 steps)" in run.stdout


@pytest.mark.slow
def test_progress_bars_still_draw_on_a_terminal(tmp_path):
    primary, secondary = pty.openpty()
    fcntl.ioctl(secondary, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # a 120-column terminal
    try:
        proc = subprocess.Popen([sys.executable, "-m", "benchmarks.cli", "compare", "--agents", "open-loop,fitting",
                                 "--episodes", "1", "--steps", "3", "--no-figures", "--out", str(tmp_path)],
                                cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL, stderr=secondary)
        os.close(secondary)
        chunks = []
        while True:
            try:
                data = os.read(primary, 65536)
            except OSError:  # the terminal closed with the process
                break
            if not data:
                break
            chunks.append(data)
        assert proc.wait(timeout=300) == 0
    finally:
        os.close(primary)
    text = b"".join(chunks).decode(errors="replace")
    assert "agents on NCPA-StaticSI-v0" in text and "\r" in text, text[-500:]


@pytest.mark.slow
def test_labels_keep_the_hyphen_the_user_typed(tmp_path):
    run = _bench("compare", "--env", "NCPA-StaticPC-v0", "--episodes", "1", "--steps", "2", "--out", str(tmp_path),
                 "--agents", f"open-loop,po4ncpa-tracked:{LATENT_PC}", "--no-figures", "--no-progress")
    assert run.returncode == 0, run.stderr
    data = json.loads((tmp_path / "results.json").read_text())
    assert list(data["agents"]) == ["open-loop", "po4ncpa-tracked:po4ncpa_latent_static_pc"]
    assert data["agents"]["po4ncpa-tracked:po4ncpa_latent_static_pc"]["metadata"]["spec"] == \
        f"po4ncpa-tracked:{LATENT_PC}"
    assert "| po4ncpa-tracked:po4ncpa_latent_static_pc |" in run.stdout


def test_unknown_agent_error_lists_the_hyphenated_spellings(tmp_path):
    run = _bench("compare", "--agents", "po4ncpa-latnt:x.pt", "--out", str(tmp_path))
    assert run.returncode == 2
    assert "unknown agent 'po4ncpa-latnt'" in run.stderr
    assert "po4ncpa-tracked:PATH" in run.stderr
    assert "po4ncpatracked" not in run.stderr


def test_underscores_read_as_hyphens_in_agent_specs():
    from benchmarks.agents import agent_labels, parse_agent_specs

    specs = parse_agent_specs(f"po4ncpa_tracked:{LATENT_PC}")
    assert specs == [f"po4ncpa-tracked:{LATENT_PC}"]
    assert agent_labels(specs) == ["po4ncpa-tracked:po4ncpa_latent_static_pc"]


def test_table_numbers_have_one_format(compare_si):
    """Best / median / worst cells are `x.y / x.y / x.y` for every agent, the fitting oracle's
    zeros included (it printed `0 / 0 / 0` beside `0.0 / ...`)."""
    _, out = compare_si
    summary = (out / "summary.md").read_text()
    rows = [line for line in summary.splitlines() if line.startswith("| ") and not line.startswith("| agent")]
    assert len(rows) == 2
    header = next(line for line in summary.splitlines() if line.startswith("| agent"))
    col = [c.strip() for c in header.strip("|").split("|")].index("control-space RMS best / median / worst (nm)")
    for row in rows:
        cell = [c.strip() for c in row.strip("|").split("|")][col]
        assert re.fullmatch(r"\d+\.\d / \d+\.\d / \d+\.\d", cell), (row, cell)
    fitting = next(r for r in rows if r.startswith("| fitting |"))
    assert "0.0 / 0.0 / 0.0" in fitting


# ---------------------------------------------------------------------------- DM stroke
@pytest.fixture(scope="module")
def si_results():
    """The references on 10 static SI episodes (seeds 20-29: the fitting oracle clips at the DM stroke
    in three of them)."""
    out = []
    for spec in ("open-loop", "fitting", "fitting-delay"):
        env = make_eval_env("NCPA-StaticSI-v0")
        out.append(evaluate(make_agent(spec, env), env, n_episodes=10, seed=20, progress=False, agent_name=spec))
        env.close()
    return out


def test_stroke_clipping_is_counted_where_the_oracle_leaves_a_residual(si_results):
    """The fitting oracle reaches every NCPA within the stroke exactly, so its control-space
    residual is non-zero in exactly the episodes whose last frame has a mode at |c| = z_max."""
    fitting = si_results[1]
    final = fitting.trace("residual_rms_control_nm")[:, -1]
    clipped = fitting.metadata["stroke_clipped_frames"]
    assert clipped == int(np.count_nonzero(final > 1e-6)) > 0
    assert sum(fitting.metadata["stroke_clipped_modes"]) >= clipped
    assert len(fitting.metadata["stroke_clipped_modes"]) == 55
    assert si_results[0].metadata["stroke_clipped_frames"] == 0  # open loop: a flat DM


def test_table_and_figure_report_stroke_clipping(si_results):
    from benchmarks.experiments import comparison_table
    from benchmarks.figures import _stroke_text

    table = comparison_table(si_results)
    header, _, *rows = table.splitlines()
    col = [c.strip() for c in header.strip("|").split("|")].index("episodes at DM stroke")
    k = si_results[1].metadata["stroke_clipped_frames"]
    assert [c.strip() for c in rows[1].strip("|").split("|")][col] == f"{k} / 10"
    assert _stroke_text(si_results[1]) == f"{k} of 10 episodes at the DM stroke"


def _colour_pixels(path: Path, colour: str) -> int:
    import matplotlib.image as mpimg
    from matplotlib.colors import to_rgb

    img = mpimg.imread(path)[..., :3]
    return int(np.count_nonzero(np.all(np.abs(img - np.array(to_rgb(colour))) < 0.03, axis=-1)))


@pytest.mark.slow
def test_every_agent_shows_in_the_contrast_and_modal_figures(si_results, tmp_path):
    """Coinciding curves (the two oracles are identical on static envs) each leave visible pixels
    of their own colour, and the SI contrast figure has the residual panel, where they separate."""
    from benchmarks import figures

    env = gym.make("NCPA-StaticSI-v0")
    ideal, grid = env.unwrapped.ideal_image, env.unwrapped.focal_grid_lambda_d
    colours = figures.agent_colors([r.agent for r in si_results])
    contrast = Path(figures.plot_contrast(si_results, str(tmp_path / "contrast.png"), ideal, grid))
    modal = Path(figures.plot_modal_rms(si_results, str(tmp_path / "modal_rms.png")))
    for path in (contrast, modal):
        for r in si_results:
            assert _colour_pixels(path, colours[r.agent]) > 100, (path.name, r.agent)
    import matplotlib.image as mpimg

    one_panel = Path(figures.plot_contrast(si_results, str(tmp_path / "no_ideal.png")))
    assert mpimg.imread(contrast).shape[1] > 1.7 * mpimg.imread(one_panel).shape[1]  # the residual panel


@pytest.mark.slow
def test_long_exposure_figure_has_the_residual_row(si_results, tmp_path):
    """With the ideal PSF, a second row shows |PSF - ideal PSF|: there the agents differ by an
    order of magnitude (open loop against the oracle), where the PSFs themselves look alike."""
    import matplotlib.image as mpimg

    from benchmarks import figures

    env = gym.make("NCPA-StaticSI-v0")
    ideal = np.asarray(env.unwrapped.ideal_image, dtype=np.float64)
    grid = env.unwrapped.focal_grid_lambda_d
    with_row = figures.plot_long_exposure(si_results, str(tmp_path / "a.png"), grid, ideal_image=ideal)
    without = figures.plot_long_exposure(si_results, str(tmp_path / "b.png"), grid)
    assert mpimg.imread(with_row).shape[0] > 1.6 * mpimg.imread(without).shape[0]
    residual = [np.abs(np.asarray(r.long_exposure_psf) - ideal).sum() for r in si_results]
    assert residual[0] > 5 * residual[1]


# ---------------------------------------------------------------------------- env keywords
@pytest.mark.parametrize("env_id, kwargs, suggestion", [
    ("NCPA-StaticSI-v0", {"dynamic": True}, "NCPA-DynamicSI-v0"),
    ("NCPA-DynamicPC-v0", {"dynamic": False}, "NCPA-StaticPC-v0"),
    ("NCPA-StaticSI-v0", {"focal_plane": "VVC"}, "NCPA-StaticVVC-v0"),
    ("NCPA-DynamicVVC-v0", {"focal_plane": "PC", "dynamic": False}, "NCPA-StaticPC-v0"),
])
def test_make_refuses_keywords_that_contradict_the_id(env_id, kwargs, suggestion):
    with pytest.raises(ValueError, match=rf"contradicts {env_id}.*make {suggestion} instead"):
        gym.make(env_id, **kwargs)
    with pytest.raises(ValueError, match=rf"contradicts {env_id}"):
        gym.make_vec(env_id, num_envs=2, **kwargs)


def test_make_accepts_keywords_that_repeat_the_id():
    env = gym.make("NCPA-DynamicPC-v0", dynamic=True, focal_plane="PC")
    assert env.unwrapped.config.dynamic and env.unwrapped.config.focal_plane == "PC"
    assert gym.make("NCPA-StaticSI-v0", dynamic=False).unwrapped.dynamic is False


# ---------------------------------------------------------------------------- reset errors
def _stepped_pair(env_id: str, vector: bool):
    """Two identical envs, reset and stepped alike: one gets the bad call, the other is the witness."""
    def make():
        env = gym.make_vec(env_id, num_envs=3) if vector else gym.make(env_id)
        env.reset(seed=4)
        env.step(np.full(env.action_space.shape, 0.1, dtype=np.float32))
        return env

    return make(), make()


def _assert_same_next_step(env, witness) -> None:
    action = np.full(env.action_space.shape, -0.05, dtype=np.float32)
    (o1, r1, *_), (o2, r2, *_) = env.step(action), witness.step(action)
    np.testing.assert_array_equal(o1["images"], o2["images"])
    np.testing.assert_array_equal(r1, r2)


@pytest.mark.parametrize("options, error, message", [
    ("flatten_dm", TypeError, r"reset options must be a dict \(supported keys: 'flatten_dm'\).*got str"),
    ({"reset_mask": np.array([True])}, ValueError, r"reset_mask is an option of the vector env"),
    ({"flatten": False}, ValueError, r"unknown reset option\(s\) \['flatten'\]; supported: 'flatten_dm'"),
])
def test_single_env_reset_errors_are_clear_and_change_nothing(options, error, message):
    env, witness = _stepped_pair("NCPA-StaticSI-v0", vector=False)
    with pytest.raises(error, match=message):
        env.reset(options=options)
    _assert_same_next_step(env, witness)


@pytest.mark.parametrize("kwargs, error, message", [
    ({"seed": 1.5}, TypeError, r"seed must be None, an int >= 0, or a list of 3 ints >= 0 \(or None\); got float 1.5"),
    ({"seed": [1, 2]}, ValueError, r"got a list of 2"),
    ({"seed": [1, None, 2.5]}, TypeError, r"got float 2.5 in the list"),
    ({"seed": -3}, ValueError, r"got -3"),
    ({"seed": [5, 6, 7], "options": {"reset_mask": np.zeros(3, dtype=bool)}}, ValueError,
     r"reset_mask selects no sub-env \(all False\)"),
    ({"options": "flatten_dm"}, TypeError, r"supported keys: 'flatten_dm', 'reset_mask'"),
])
def test_vector_env_reset_errors_are_clear_and_change_nothing(kwargs, error, message):
    env, witness = _stepped_pair("NCPA-StaticSI-v0", vector=True)
    with pytest.raises(error, match=message):
        env.reset(**kwargs)
    _assert_same_next_step(env, witness)


def test_vector_reset_mask_all_false_is_refused_as_gymnasium_does():
    """Gymnasium's SyncVectorEnv refuses an all-False reset_mask with a ValueError; so does ours."""
    sync = gym.make_vec("NCPA-StaticSI-v0", num_envs=2, vectorization_mode="sync")
    sync.reset(seed=0)
    with pytest.raises(ValueError):
        sync.reset(options={"reset_mask": np.zeros(2, dtype=bool)})
    ours = gym.make_vec("NCPA-StaticSI-v0", num_envs=2)
    ours.reset(seed=0)
    with pytest.raises(ValueError):
        ours.reset(options={"reset_mask": np.zeros(2, dtype=bool)})


# ---------------------------------------------------------------------------- vector and single envs
@pytest.mark.parametrize("env_id", ["NCPA-StaticSI-v0", "NCPA-StaticVVC-v0"])
def test_vector_and_single_envs_agree_as_the_docstring_says(env_id):
    """Within the figures that NCPAVectorEnv's docstring states: intensities to 5e-7 of the ideal
    peak, observations to 1e-4 (SI) / 5e-3 (VVC), rewards to 3e-6 relative."""
    vec = gym.make_vec(env_id, num_envs=3)
    singles = [gym.make(env_id) for _ in range(3)]
    obs, _ = vec.reset(seed=10)
    outs = [env.reset(seed=10 + i)[0] for i, env in enumerate(singles)]
    rng = np.random.default_rng(0)
    obs_bound = 5e-3 if "VVC" in env_id else 1e-4
    for _ in range(5):
        one = np.stack([o["images"] for o in outs]).astype(np.float64)
        many = obs["images"].astype(np.float64)
        assert np.max(np.abs(many ** 3 - one ** 3)) < 5e-7
        assert np.max(np.abs(many - one)) < obs_bound
        actions = rng.uniform(-0.2, 0.2, (3, 55)).astype(np.float32)
        obs, rewards, *_ = vec.step(actions)
        steps = [env.step(a) for env, a in zip(singles, actions)]
        outs = [s[0] for s in steps]
        np.testing.assert_allclose(rewards, [s[1] for s in steps], rtol=3e-6)


# ---------------------------------------------------------------------------- the VVC cache
@pytest.mark.slow
def test_one_line_while_the_vvc_operators_build(tmp_path):
    """The first VVC env on a machine (an empty cache) says so in one line on stderr; the next
    one, reading the cache, says nothing."""
    code = "import gymnasium as gym, ncpa_gym; gym.make('NCPA-StaticVVC-v0', pupil_pixels=16).reset(seed=0)"
    env = _env(NCPA_GYM_CACHE=str(tmp_path / "cache"))
    first = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=600)
    assert first.returncode == 0, first.stderr
    lines = [line for line in first.stderr.splitlines() if line.startswith("ncpa_gym:")]
    assert len(lines) == 1 and "building the ELT pupil and vector vortex operators" in lines[0], first.stderr
    assert str(tmp_path / "cache") in lines[0]
    second = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                            timeout=600)
    assert second.returncode == 0 and "ncpa_gym:" not in second.stderr, second.stderr
