"""The manifest of the shipped controllers (``benchmarks/data/models.toml``,
``benchmarks.manifest``) and the checkpoint schema: every entry loads, matches its sha256, builds
its env from the id and kwargs its checkpoint stores, and acts; the converted latent-state
checkpoints act bit for bit as before on recorded frames; a checkpoint of an earlier format is
refused with the conversion command, which rewrites it with the same weights and options; a malformed manifest is refused with one line."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401  (registers the envs)
from benchmarks.manifest import EXPERIMENTS, MANIFEST_PATH, ManifestError, load_manifest
from po4ncpa_agent import PO4NCPA
from po4ncpa_agent.controller import FORMAT, LEGACY_FORMATS, VERSION, LegacyCheckpointError, TrackedController
from po4ncpa_agent.tracked_config import TrackedConfig

torch.set_num_threads(1)
MANIFEST = load_manifest()
RECORDED = Path(__file__).resolve().parent / "data" / "latent_recorded_frames.npz"


def test_the_manifest_names_two_controllers_per_experiment():
    from benchmarks.experiments import EXPERIMENTS as PAPER_EXPERIMENTS

    assert EXPERIMENTS == tuple(PAPER_EXPERIMENTS)
    on_disk = sorted(p.name for p in MANIFEST_PATH.parent.glob("*.pt"))
    assert sorted(m.file for m in MANIFEST.models) == on_disk  # every shipped file, once
    assert [m.name for m in MANIFEST.find(experiment="static-pc", role="paper")] == []
    assert "no_paper_agent" in MANIFEST.experiments["static-pc"]
    for r0 in (95, 30, 20):
        assert {m.kind for m in MANIFEST.find(experiment="r0-sweep", r0=r0)} == {"po4ncpa", "po4ncpa-tracked"}
    assert MANIFEST.get("dynamic-si-best").spec.endswith("po4ncpa_tracked_dynamic_si.pt")
    assert all(m.budget_minutes <= 120 for m in MANIFEST.models)


@pytest.mark.parametrize("name", [m.name for m in MANIFEST.models])
def test_every_entry_loads_matches_builds_its_env_and_acts(name):
    model = MANIFEST.get(name)
    model.verify()
    data = torch.load(model.path, map_location="cpu", weights_only=True)  # plain data and tensors
    if model.kind == "po4ncpa":
        assert data["format"] == "po4ncpa-checkpoint" and data["version"] == 1
        # Algorithm 1's episodes, or those DAgger recorded (rounds x episodes per round)
        dagger = data.get("imitation") or {"rounds": [], "config": {"episodes_per_round": 0}}
        recorded = len(dagger["rounds"]) * dagger["config"]["episodes_per_round"]
        assert data["counters"]["num_episodes"] + recorded == model.train_episodes
        agent = PO4NCPA.load(model.path, verbose=0)
    else:
        assert data["format"] == FORMAT and data["version"] == VERSION
        # a trained policy's episodes; an integrator's controller trains nothing
        assert (data["training"] or {"num_episodes": 0})["num_episodes"] == model.train_episodes
        agent = TrackedController.load(model.path)
    assert (data["env_id"], data["env_kwargs"]) == (model.env_id, model.env_kwargs)
    assert (agent.env_id, agent.env_kwargs) == (model.env_id, model.env_kwargs)
    env = gym.make(data["env_id"], **data["env_kwargs"])
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        action, _ = agent.predict(obs)
        assert env.action_space.contains(action)
        obs, *_ = env.step(action)
    env.close()


RECORDED_SETTINGS = {"po4ncpa_latent_static_pc": {"fit": "gauss-newton", "dither": 0.08}}
"""The estimator settings the recordings were made with, where the checkpoint's now differ: the
tracked fit was Gauss-Newton unless named here (the diversity fit, the default behind the
coronagraphs and with an acquisition, came after them), and the static-PC checkpoint's dither
was ``DEFAULTS``' 0.08 (rewritten to 0 for the diversity fit)."""


def _recorded() -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = {}
    with np.load(RECORDED) as data:
        for key in data.files:
            name, field = key.split("/")
            out.setdefault(name, {})[field] = data[key]
    return out


@pytest.mark.parametrize("name", sorted(_recorded()))
def test_converted_latent_checkpoints_act_as_before(name):
    """Frames and commands recorded in closed loop (seed 7) with the checkpoint before its
    conversions (schema 2, then the tracked-controller format), with the tracked fit and dither
    of that time (``RECORDED_SETTINGS``): the composed controller of the converted file gives the
    same commands with them, bit for bit. (The r0 sweep's files are no longer the converted ones:
    they were truncated to 50 extra modes, ``po4ncpa truncate``, and their recording dropped.)"""
    rec = _recorded()[name]
    shipped = TrackedController.load(MANIFEST_PATH.parent / f"{name}.pt")
    config = shipped.config
    settings = {"fit": "gauss-newton", **RECORDED_SETTINGS.get(name, {})}
    # the fit's own iterations, prior weight and twin check, as the recording's controller resolved them
    estimator = dataclasses.replace(config.estimator, iterations=None, prior_weight=None, twin_frames=None,
                                    **settings)
    controller = TrackedController(shipped.model, dataclasses.replace(config, estimator=estimator),
                                   shipped.actor, shipped.calibration)
    for images, prev, expected in zip(rec["images"], rec["prev_action"], rec["actions"]):
        action, _ = controller.predict({"images": images, "prev_action": prev})
        assert action.dtype == expected.dtype
        np.testing.assert_array_equal(action, expected)
    assert controller.state is not None  # past the probes / the acquisition


def _earlier_copies(path: Path, out: Path) -> tuple[Path, Path]:
    """``path`` written in the two formats before the present one (``out``-v2.pt, ``out``-v1.pt):
    version 2 held the controller's options as flat keywords of the first design, the
    training record at the top level; the first format had no version, no env kwargs, the
    horizon and image shape as tuples and an acquisition's calibration as numpy arrays."""
    data = torch.load(path, map_location="cpu", weights_only=True)
    config = data["config"]
    est = dict(config["estimator"])
    flat = {("estimator" if k == "fit" else k): v for k, v in est.items()
            if k not in ("forecast", "wind", "extra_modes", "refinement")}
    if est["forecast"]:
        flat["forecast_wind"] = tuple(est["wind"])
    sup = {("seed" if k == "probe_seed" else k): v for k, v in config["supervisor"].items()}
    flat.update(config["control"], **sup)
    if data["calibration"] is not None:
        flat["calibration"] = data["calibration"]
    training = data["training"]
    v2 = {"format": LEGACY_FORMATS[1], "version": 2, "config": training["config"],
          "model_meta": data["model_meta"], "model": data["model"], "actor": data["actor"]["weights"],
          "controller_kwargs": flat, "env_id": data["env_id"], "env_kwargs": data["env_kwargs"],
          "image_shape": data["image_shape"],
          **{k: training[k] for k in ("num_episodes", "num_timesteps", "train_seconds", "history")}}
    torch.save(v2, out.with_name(out.stem + "-v2.pt"))
    v1 = dict(v2, format=LEGACY_FORMATS[0], image_shape=tuple(v2["image_shape"]),
              config=dict(v2["config"], horizon=tuple(v2["config"]["horizon"])))
    del v1["version"], v1["env_kwargs"]
    if "calibration" in flat:
        v1["controller_kwargs"] = dict(flat, calibration={
            k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in flat["calibration"].items()})
    torch.save(v1, out.with_name(out.stem + "-v1.pt"))
    return out.with_name(out.stem + "-v2.pt"), out.with_name(out.stem + "-v1.pt")


def test_an_earlier_format_checkpoint_is_refused_with_the_conversion_command(tmp_path, capsys):
    from po4ncpa_agent.cli import main as po4ncpa_main

    shipped = MANIFEST.get("r0-sweep-20m-best").path
    v2, v1 = _earlier_copies(shipped, tmp_path / "old")
    for old in (v2, v1):
        with pytest.raises(LegacyCheckpointError) as refused:
            TrackedController.load(old)
        message = str(refused.value)
        assert "\n" not in message and f"po4ncpa convert {old} NEW.pt" in message
        for command in (["info", "--checkpoint", str(old)],
                        ["plot", "--checkpoint", str(old), "--out", str(tmp_path / "c.png")]):
            with pytest.raises(SystemExit, match="po4ncpa convert"):
                po4ncpa_main(command)
    with pytest.raises(SystemExit, match="did not record the env kwargs"):  # the first format: required
        po4ncpa_main(["convert", str(v1), str(tmp_path / "new1.pt")])
    with pytest.raises(SystemExit, match="records its env kwargs"):
        po4ncpa_main(["convert", str(v2), str(tmp_path / "new2.pt"), "--env-kwargs", "{}"])
    kwargs = {"remove_tip_tilt": False, "r0": 20, "max_episode_steps": 60}
    assert po4ncpa_main(["convert", str(v1), str(tmp_path / "new1.pt"), "--env-kwargs", json.dumps(kwargs)]) == 0
    assert po4ncpa_main(["convert", str(v2), str(tmp_path / "new2.pt")]) == 0
    capsys.readouterr()
    again = torch.load(shipped, map_location="cpu", weights_only=True)
    for new in ("new1.pt", "new2.pt"):
        converted = torch.load(tmp_path / new, map_location="cpu", weights_only=True)
        assert (converted["format"], converted["version"], converted["env_kwargs"]) == (FORMAT, VERSION, kwargs)
        assert converted["config"] == again["config"] and converted["training"] == again["training"]
        assert all(torch.equal(converted["model"][k], again["model"][k]) for k in again["model"])
        assert all(torch.equal(converted["actor"]["weights"][k], again["actor"]["weights"][k])
                   for k in again["actor"]["weights"])
    with pytest.raises(SystemExit, match="not a latent-policy checkpoint of an earlier format"):
        po4ncpa_main(["convert", str(tmp_path / "new2.pt"), str(tmp_path / "x.pt")])


def test_an_unreadable_checkpoint_is_not_called_a_legacy_one(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="is not a checkpoint torch.load can read") as refused:
        TrackedController.load(tmp_path / "junk.pt")
    assert not isinstance(refused.value, LegacyCheckpointError)


def _manifest_copy(tmp_path: Path, text: str | None = None) -> Path:
    """The manifest in ``tmp_path`` (its text replaced by ``text``) beside links to the files."""
    for model in MANIFEST.models:
        os.symlink(model.path, tmp_path / model.file)
    path = tmp_path / "models.toml"
    path.write_text(MANIFEST_PATH.read_text() if text is None else text)
    return path


_BEST_SI = 'name = "dynamic-si-best"\nkind = "po4ncpa-tracked"'
BAD = {
    "missing key": (('file = "po4ncpa_dynamic_pc.pt"\n', ""), "'dynamic-pc-paper': missing key(s) file"),
    "unknown kind": ((_BEST_SI, 'name = "dynamic-si-best"\nkind = "ppo"'),
                     "'dynamic-si-best': unknown kind 'ppo'"),
    "unknown role": (('roles = ["paper"]\nexperiment = "dynamic-pc"', 'roles = ["baseline"]\nexperiment = "dynamic-pc"'),
                     "'dynamic-pc-paper': roles must be distinct values of paper, best, imitation"),
    "unknown experiment": (('experiment = "metis-vvc"\nfile = "po4ncpa_dynamic_vvc.pt"',
                            'experiment = "metis"\nfile = "po4ncpa_dynamic_vvc.pt"'),
                           "'metis-vvc-paper': unknown experiment 'metis'"),
    "file absent": (('file = "po4ncpa_dynamic_si.pt"', 'file = "po4ncpa_dynamic_si_v2.pt"'),
                    "'dynamic-si-paper': file 'po4ncpa_dynamic_si_v2.pt' is not in"),
    "unknown key": (('budget_minutes = 48\n', 'budget_minutes = 48\nbudget_hours = 0.8\n'),
                    "'dynamic-pc-best': unknown key(s) budget_hours"),
    "two best": (('roles = ["paper"]\nexperiment = "dynamic-si"', 'roles = ["best"]\nexperiment = "dynamic-si"'),
                 "dynamic-si has 0 'paper' entries, expected one"),
    "two imitation": (('name = "static-si"\nkind = "po4ncpa"\nroles = ["paper"]',
                       'name = "static-si"\nkind = "po4ncpa"\nroles = ["paper", "imitation"]'),
                      "static-si has 2 'imitation' entries, expected at most one"),
    "values per seed": (('values = { strehl = [0.9854, 0.9855] }', 'values = { strehl = [0.9854] }'),
                        "values.strehl must be 2 number(s), one per seed"),
    "not TOML": (('schema = 1', 'schema = = 1'), "not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_malformed_manifest_is_refused_with_one_line(tmp_path, case):
    (old, new), expected = BAD[case]
    text = MANIFEST_PATH.read_text()
    assert old in text
    path = _manifest_copy(tmp_path, text.replace(old, new, 1))
    with pytest.raises(ManifestError) as refused:
        load_manifest(path)
    assert "\n" not in str(refused.value) and expected in str(refused.value)


def test_a_file_that_does_not_match_its_sha256_is_named(tmp_path):
    path = _manifest_copy(tmp_path)
    target = tmp_path / "po4ncpa_static_si.pt"
    target.unlink()
    shutil.copyfile(MANIFEST.get("static-si").path, target)
    with open(target, "ab") as f:
        f.write(b"\0")
    manifest = load_manifest(path)
    manifest.get("dynamic-si-paper").verify()
    with pytest.raises(ManifestError, match=r"po4ncpa_static_si\.pt: sha256 .* does not match") as refused:
        manifest.verify()
    assert "\n" not in str(refused.value)


def test_ncpa_bench_models(tmp_path, capsys):
    from benchmarks.cli import main

    assert main(["models", "--verify"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| ") and not line.startswith("| name")]
    assert len(rows) == len(MANIFEST.models) == 20
    assert rows[0].startswith("| static-si | po4ncpa | paper | static-si | NCPA-StaticSI-v0 | 99.18 %")
    assert "all 20 files match" in out
    assert main(["models", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [m["name"] for m in listed["models"]] == [m.name for m in MANIFEST.models]
    assert listed["models"][0]["evaluations"][0]["values"] == {"strehl": [0.9918]}
    bad = _manifest_copy(tmp_path, MANIFEST_PATH.read_text().replace('kind = "po4ncpa-tracked"', 'kind = "sac"', 1))
    with pytest.raises(SystemExit) as refused:
        main(["models", "--manifest", str(bad)])
    assert refused.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "unknown kind 'sac'" in err[-1]
