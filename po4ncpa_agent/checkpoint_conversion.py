"""Rewrite a latent-policy checkpoint of an earlier format as a tracked-controller checkpoint.

The formats before :data:`~.controller.FORMAT` held the controller's options as one flat dict of
keywords (``controller_kwargs``); the first (``po4ncpa-latent-1``) also lacked the env's kwargs
and pickled an acquisition's calibration as numpy arrays. :func:`convert_checkpoint` maps the
options onto the :class:`~.tracked_config.TrackedConfig` parts, resolved as that format resolved
them (the twin check of the prior and no forecast unless given, the dither of ``DEFAULTS``), so
the converted controller's actions are the same bit for bit (``po4ncpa convert OLD NEW``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from .config import LatentPolicyConfig
from .controller import LEGACY_FORMATS, TrackedController
from .optics_model import OpticsDynamics
from .tracked_config import ControlConfig, EstimatorConfig, SupervisorConfig, TrackedConfig

__all__ = ["convert_checkpoint"]

_RENAMED = {"estimator": "fit", "seed": "probe_seed"}
#: options of the earlier formats that the present design dropped, with the value that means "off"
_DROPPED = {"high_even_gain": 1.0, "dither_pattern": "alternating"}


def _tracked_config(kwargs: dict) -> TrackedConfig:
    """The earlier formats' flat controller options as a TrackedConfig (unresolved)."""
    parts: dict[str, dict] = {"estimator": {"twin_of": "prior", "forecast": False}, "control": {},
                              "supervisor": {}}
    fields = {part: {f.name for f in dataclasses.fields(cls)} for part, cls in
              (("estimator", EstimatorConfig), ("control", ControlConfig), ("supervisor", SupervisorConfig))}
    for key, value in kwargs.items():
        if key == "calibration":
            continue
        if key in _DROPPED:
            if value != _DROPPED[key]:
                raise ValueError(f"option {key}={value!r} was removed (measured no better); the "
                                 f"checkpoint cannot be converted")
            continue
        if key == "forecast_wind":
            if value is not None:
                parts["estimator"].update(forecast=True, wind=tuple(float(w) for w in value))
            continue
        key = _RENAMED.get(key, key)
        part = next((p for p, names in fields.items() if key in names), None)
        if part is None:
            raise ValueError(f"unknown controller option {key!r} in the checkpoint")
        parts[part][key] = value
    return TrackedConfig(EstimatorConfig(**parts["estimator"]), ControlConfig(**parts["control"]),
                         SupervisorConfig(**parts["supervisor"]))


def convert_checkpoint(src: str | Path, dst: str | Path, env_kwargs: dict | None = None) -> Path:
    """Rewrite the latent-policy checkpoint ``src`` of an earlier format (``LEGACY_FORMATS``) as
    ``dst`` in the present one. The first format did not record the env's kwargs: ``env_kwargs``
    gives them (and is refused for a later file, which has them). The weights, options and
    training record are unchanged.

    A file of the first format is read with full unpickling (``weights_only=False``: only for
    files you trust).
    """
    src, dst = Path(src), Path(dst)
    data = torch.load(src, map_location="cpu", weights_only=False)
    if not isinstance(data, dict) or data.get("format") not in LEGACY_FORMATS:
        raise ValueError(f"{src} is not a latent-policy checkpoint of an earlier format ({', '.join(LEGACY_FORMATS)})")
    first = data["format"] == LEGACY_FORMATS[0]
    if first and not isinstance(env_kwargs, dict):
        raise ValueError(f"{src} is of the first format, which did not record the env kwargs: give "
                         "them (--env-kwargs JSON, '{}' for the defaults)")
    if not first and env_kwargs is not None:
        raise ValueError(f"{src} records its env kwargs; --env-kwargs is for files of the first format")
    if first:
        data = dict(data, env_kwargs=dict(env_kwargs))
    # checkpoints before the vortex model saved the coronagraph alone
    meta = data.get("model_meta") or {"coronagraph": data["coronagraph"]}
    model = OpticsDynamics.from_state_dict(data["model"], **meta)
    model.load_state_dict(data["model"])
    kwargs = dict(data["controller_kwargs"])
    calibration = kwargs.get("calibration")
    if calibration is not None:
        from ncpa_gym.calibration import BenchCalibration

        fields = calibration if isinstance(calibration, dict) else dataclasses.asdict(calibration)
        calibration = BenchCalibration(**{k: v.numpy() if isinstance(v, torch.Tensor) else v
                                          for k, v in fields.items()})
    cfg = LatentPolicyConfig(**{**data["config"], "horizon": tuple(data["config"]["horizon"])})
    from .control_law import LatentActor

    actor = LatentActor(model.n_modal, model.n_commands, cfg.hidden, cfg.actor_inputs)
    actor.load_state_dict(data["actor"])
    controller = TrackedController(model, _tracked_config(kwargs), actor=actor.eval(), calibration=calibration)
    controller.env_id, controller.env_kwargs = data["env_id"], dict(data["env_kwargs"])
    controller.image_shape = tuple(data["image_shape"]) if data["image_shape"] else None
    config = dataclasses.asdict(cfg)
    config["horizon"] = list(config["horizon"])
    controller.save(dst, training={"config": config, **{k: data[k] for k in (
        "num_episodes", "num_timesteps", "train_seconds", "history")}})
    return dst
