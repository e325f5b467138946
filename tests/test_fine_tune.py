"""``po4ncpa train --fine-tune``: a trained agent goes on learning on another bench."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from po4ncpa_agent import PO4NCPA
from po4ncpa_agent.cli import main as po4ncpa_main

SHIPPED = Path(__file__).resolve().parents[1] / "benchmarks" / "data" / "po4ncpa_static_si.pt"


@pytest.mark.parametrize("extra, message", [
    (["--preset", "paper"], "--fine-tune takes its configuration and networks from the checkpoint"),
    (["--resume", str(SHIPPED)], "--fine-tune takes its configuration and networks from"),
    (["--pretrained-dynamics", str(SHIPPED)], "--pretrained-dynamics do not apply"),
])
def test_fine_tune_refuses_options_that_do_not_apply(extra, message, tmp_path):
    with pytest.raises(SystemExit, match=message):
        po4ncpa_main(["train", "--fine-tune", str(SHIPPED), "--episodes", "1",
                      "--checkpoint", str(tmp_path / "x.pt"), *extra])


def test_fine_tune_needs_a_file_and_a_checkpoint(tmp_path):
    with pytest.raises(SystemExit, match="no such file"):
        po4ncpa_main(["train", "--fine-tune", str(tmp_path / "none.pt"), "--episodes", "1",
                      "--checkpoint", str(tmp_path / "x.pt")])
    with pytest.raises(SystemExit, match="needs --checkpoint"):
        po4ncpa_main(["train", "--fine-tune", str(SHIPPED), "--episodes", "1"])


@pytest.mark.training
def test_fine_tune_continues_the_shipped_agent_on_a_perturbed_bench(tmp_path, capsys):
    out = tmp_path / "ft.pt"
    assert po4ncpa_main(["train", "--fine-tune", str(SHIPPED), "--env", "NCPA-StaticSI-v0",
                         "--env-kwargs", '{"dm_gain_error": 0.1}', "--episodes", "2",
                         "--checkpoint", str(out), "--no-progress"]) == 0
    assert "fine-tuned 2 episodes" in capsys.readouterr().out
    before, after = PO4NCPA.load(SHIPPED, verbose=0), PO4NCPA.load(out, verbose=0)
    assert after.env_kwargs == {"dm_gain_error": 0.1}
    assert after.num_episodes == before.num_episodes + 2
    assert len(after.history) == 2  # the new episodes only: fresh data
    # the trained weights went on learning (changed, and still close), not a fresh start
    w0, w1 = (torch.cat([p.flatten() for p in a.policy.parameters()]) for a in (before, after))
    assert not torch.equal(w0, w1)
    assert torch.nn.functional.cosine_similarity(w0, w1, dim=0) > 0.99
