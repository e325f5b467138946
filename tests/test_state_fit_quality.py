"""benchmarks/research/state_fit_quality.py: the mode parity, the truth it scores against, a short run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks.research import state_fit_quality as sfq
from benchmarks.agents import DATA_DIR
from po4ncpa_agent import PO4NCPA

torch.set_num_threads(1)


def test_even_radial_order_of_noll_indices():
    # Noll 2-3 tip/tilt (n = 1), 4-6 (n = 2), 7-10 (n = 3), 11-15 (n = 4), 56 starts n = 10
    assert sfq.even_radial_order(2, 14).tolist() == [False] * 2 + [True] * 3 + [False] * 4 + [True] * 5
    assert sfq.even_radial_order(56, 1).tolist() == [True]


@pytest.mark.slow
def test_truth_is_the_latent_the_model_renders_the_frames_from():
    """The scored truth, -(ncpa - dm) / z_max in action units, is the model's own latent
    convention: rendered at its DM positions it reproduces the env's frames to the fitting error."""
    agent = PO4NCPA.load(DATA_DIR / "po4ncpa_dynamic_si.pt", verbose=0)
    frames, pos, truth, z_max, even = sfq.closed_loop(agent, "NCPA-DynamicSI-v0", 12, seed=3)
    assert frames.shape == (13, 33, 33) and truth.shape == (13, 55) and even.sum() == 27
    model = agent.dynamics

    def error(scale):
        with torch.no_grad():
            pred = model.render(model.pad(torch.as_tensor(scale * truth, dtype=torch.float32)))
        return float(((pred - frames) ** 2).sum() / (frames ** 2).sum())

    # the DM-mode part explains about half of the frames (the rest: the modes beyond the DM);
    # the opposite sign, twice the size or no aberration explain far less
    assert error(1.0) < 0.6 * error(0.0)  # 0.54 against 1
    assert error(1.0) < 0.75 * min(error(-1.0), error(2.0))  # 0.54 against 1.56 and 0.91


@pytest.mark.slow
def test_short_run_prints_the_table(capsys):
    assert sfq.main(["--steps", "20", "--from-step", "10", "--windows", "2",
                     "--tracked", "2:0.01", "--iterations", "2"]) == 0
    out = capsys.readouterr().out
    assert "| window of 2 frames |" in out and "| tracked, 2 frames, lam 0.01 |" in out
