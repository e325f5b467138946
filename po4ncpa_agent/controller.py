"""Beyond the paper: the tracked-state controller, one class for every PO4NCPA controller on the optics model.

PO4NCPA learns a policy (images -> command) by back-propagating the imagined reward through its
dynamics model. A :class:`TrackedController` keeps the optics-structured model and splits the
work in three composable parts (:mod:`.tracked_config` configures each):

- the **estimator** (:class:`~.estimator.TrackedEstimator`) fits the model's latent state of every
  frame from the last frames and the DM's known positions, checks it against its sign twin, and
  moves it between frames by the frozen-flow forecast;
- the **control law** commands from that state: the integrator (:class:`~.control_law.Integrator`)
  or the PO4NCPA policy on the state (:class:`~.control_law.LatentActor`, trained by
  :class:`~.latent_policy.LatentPolicyAgent`); a known alternating dither is added for the fit's
  diversity;
- the **supervisor** (:class:`~.supervisor.Supervisor`) commands while the tracking does not: the
  known probes of an episode's start, or the Fast & Furious acquisition and its relock.

    controller = TrackedController.from_env(env)                 # the integrator on the env's calibration
    controller = TrackedController.load("benchmarks/data/po4ncpa_latent_forecast_dynamic_pc.pt")
    action, _ = controller.predict(obs)                          # SB3 signature, one env
    controller.save("bench.pt", env=env)                         # one checkpoint format

Checkpoints (``FORMAT`` version ``VERSION``) hold the resolved :class:`~.tracked_config.TrackedConfig`,
the model, the law (an actor's weights), an acquisition's calibration as tensors, the env id and
kwargs, and a trained policy's training record: plain data and tensors, loaded with
``torch.load(weights_only=True)``. The latent-policy formats before it are refused with a
:class:`LegacyCheckpointError` naming the one-off conversion (``po4ncpa convert OLD NEW``).
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from .control_law import Integrator, LatentActor
from .estimator import ESTIMATOR_STAGES, TrackedEstimator
from .optics_model import OpticsDynamics
from .supervisor import Supervisor
from .tracked_config import TrackedConfig

__all__ = ["FORMAT", "LEGACY_FORMATS", "STAGES", "VERSION", "LegacyCheckpointError", "TrackedController",
           "calibration_model", "config_for_env", "env_spec", "focal_plane", "load_plain", "optics_feedback",
           "optics_feedback_acquired", "optics_feedback_refined", "read_checkpoint"]

FORMAT = "po4ncpa-tracked"
VERSION = 3
#: the latent-policy checkpoint formats before ``FORMAT`` (``po4ncpa-latent-1``: no version, no env
#: kwargs; ``po4ncpa-latent`` version 2: flat controller options): refused by :meth:`TrackedController.load`,
#: converted by :func:`~.checkpoint_conversion.convert_checkpoint` (``po4ncpa convert OLD NEW``)
LEGACY_FORMATS = ("po4ncpa-latent-1", "po4ncpa-latent")

STAGES = (*ESTIMATOR_STAGES, "command")
"""The stages of :attr:`TrackedController.stage_seconds`: the tracked fit, the comparison of the
sign candidates, the frozen-flow forecast, the control law (integrator or policy)."""


class TrackedController:
    """A tracked-state controller on the optics model (SB3 ``predict`` protocol; one SI, PC or VVC env).

    Args:
        model: the modal optics model (:func:`calibration_model` builds an env's).
        config: a :class:`~.tracked_config.TrackedConfig` (None: the defaults), resolved for the
            model's focal plane (``TrackedConfig.resolve``).
        actor: None (the integrator, ``config.control.gain``), or the policy on the state.
        calibration: the env's :class:`~ncpa_gym.calibration.BenchCalibration`, for an acquisition.
        dynamic: whether the env is dynamic (the defaults of the dither and the forecast).
    """

    name = "po4ncpa-tracked"

    def __init__(self, model: OpticsDynamics, config: TrackedConfig | None = None,
                 actor: LatentActor | None = None, calibration: Any = None, dynamic: bool = True):
        if not isinstance(model, OpticsDynamics):
            raise ValueError(f"TrackedController needs an OpticsDynamics model, got {type(model).__name__}")
        config = TrackedConfig() if config is None else config
        if not isinstance(config, TrackedConfig):
            raise ValueError(f"config must be a TrackedConfig, got {type(config).__name__}")
        self.config = config.resolve(model.coronagraph, dynamic, model.n_modal - model.n_commands)
        if actor is not None:
            if not isinstance(actor, LatentActor):
                raise ValueError(f"actor must be a LatentActor, got {type(actor).__name__}")
            if actor.n_modal != model.n_modal or actor.n_commands != model.n_commands:
                raise ValueError(f"the actor takes {actor.n_modal} modal + {actor.n_commands} DM "
                                 f"inputs, the model has {model.n_modal} + {model.n_commands}")
            if self.config.estimator.refinement is not None:
                raise ValueError("refinement needs the integrator (a policy's command ignores the "
                                 "learnt coupling)")
        self.model = model.eval()
        self.action_dim = model.n_commands
        self.supervisor = Supervisor(self.config.supervisor, self.action_dim, calibration)
        self.estimator = TrackedEstimator(model, self.config.estimator, self.config.supervisor.probe_steps + 1)
        self.actor = actor
        self.law = actor if actor is not None else Integrator(self.config.control.gain, self.estimator.dm_part)
        self.calibration = calibration
        self.env_id: str | None = None
        self.env_kwargs: dict = {}
        self.image_shape: tuple[int, int] | None = None
        self._command_seconds = 0.0
        self._started = False
        self.reset()

    # ------------------------------------------------------------------------------ building
    @classmethod
    def from_env(cls, env: Any, config: TrackedConfig | None = None, model: OpticsDynamics | None = None,
                 actor: LatentActor | None = None) -> "TrackedController":
        """The controller of an ncpa_gym env: the model of its calibration (``model`` None:
        :func:`calibration_model`, nothing learnt, never the aberration), the forecast at its
        configured wind, its calibration for an acquisition, the defaults of its focal plane and
        of a static or dynamic env (:func:`config_for_env`)."""
        config = config_for_env(env, config, model)
        if model is None:
            model = calibration_model(env, config.estimator.extra_modes)
        calibration = None
        if config.supervisor.acquisition is not None:
            from ncpa_gym.calibration import BenchCalibration

            calibration = BenchCalibration.from_env(env)
        out = cls(model, config, actor=actor, calibration=calibration, dynamic=bool(env.unwrapped.dynamic))
        out.env_id, out.env_kwargs = env_spec(env)
        out.image_shape = tuple(env.observation_space["images"].shape[1:])
        return out

    # ------------------------------------------------------------------------------ acting
    def reset(self) -> None:
        """Forget the episode: flat DM, no frames, no state; the probes start again."""
        self._position = torch.zeros(self.action_dim)
        self.estimator.reset()
        self.supervisor.reset()

    @property
    def state(self) -> torch.Tensor | None:
        """The tracked latent state of the newest frame (None during the probes)."""
        return self.estimator.state

    @property
    def command_state(self) -> torch.Tensor | None:
        """The state the next command corrects (:attr:`TrackedEstimator.command_state`)."""
        return self.estimator.command_state

    @property
    def frame_position(self) -> torch.Tensor | None:
        """The DM position (action units, as the controller books it) at the newest frame."""
        return self.estimator.frame_position

    @property
    def stage_seconds(self) -> dict[str, float]:
        """Seconds spent in each of ``STAGES`` (and the refinement's) since :meth:`reset_timings`."""
        return {**self.estimator.stage_seconds, "command": self._command_seconds}

    def reset_timings(self) -> None:
        """Zero :attr:`stage_seconds` (the estimator's and the control law's)."""
        self.estimator.stage_seconds = dict.fromkeys(self.estimator.stage_seconds, 0.0)
        self._command_seconds = 0.0

    @torch.no_grad()
    def predict(self, observation: Mapping[str, Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        """The next command from an observation of one env; a reset's observation (no previous
        action, ``o_{t-1} = o_t``) or ``episode_start`` starts a new episode, probes first. The
        state is fitted relative to the DM's own positions, so only the clip's bookkeeping
        assumes the DM flat there (an episode that continues with the DM where it was is probed
        again, as a new one)."""
        images = np.asarray(observation["images"], dtype=np.float32)
        prev = np.asarray(observation["prev_action"])
        if images.ndim != 3 or prev.shape != (self.action_dim,):
            raise ValueError(f"{self.name} controls one env: images (2, m, m) and prev_action "
                             f"({self.action_dim},) expected, got {images.shape} and {prev.shape}")
        if not (np.isfinite(images).all() and np.isfinite(prev).all()):
            raise ValueError(f"{self.name}: the observation holds NaN or inf (a bad frame or "
                             "command); nothing of it was used")
        fresh = not np.any(prev) and np.array_equal(images[0], images[1])
        if not self._started or fresh or (episode_start is not None and np.any(episode_start)):
            self.reset()
            self._started = True
            refiner = self.estimator.refiner
            if refiner is not None and refiner.reregistration_due:
                self._reregister()
        estimator, supervisor = self.estimator, self.supervisor
        # inference mode (x0.8-0.9 of no_grad's time on dynamic SI); not with a refinement,
        # whose coupling learns by gradients from the frames and states kept here
        with torch.inference_mode(estimator.refiner is None):
            supervisor.check_lock(images[0], prev, estimator, self._position)
            estimator.observe(torch.from_numpy(images[0]), self._position)
            tracked = None
            if supervisor.tracking:
                if estimator.state is None and supervisor.acquirer is not None:
                    estimator.start_from_zero()  # then tracked from it
                tracked = estimator.update()
                if not bool(torch.isfinite(estimator.state).all()):
                    self._restart_after_non_finite(prev)
                    tracked = None
            if estimator.state is None:
                action = supervisor.command(observation, self._position)
            else:
                t0 = time.perf_counter()
                command_state = estimator.command_state
                t1 = time.perf_counter()
                action = self.law(command_state, self._position)
                estimator.stage_seconds["forecast"] += t1 - t0
                self._command_seconds += time.perf_counter() - t1
                sign = 1.0 if supervisor.step % 2 else -1.0
                action = action + self.config.estimator.dither * sign * estimator.dithered
            action = action.clamp(-1.0, 1.0)
            self._position = (self._position + action).clamp(-1.0, 1.0)  # the env's DM clip
            supervisor.step += 1
        if tracked is not None and estimator.refiner is not None:
            estimator.refine(*tracked)  # after the command: it does not delay this frame's
        return action.numpy().astype(np.float32), state

    def _reregister(self) -> None:
        """Beyond the paper (``OnlineRefinement.reregister``): the model rebuilt on the learnt
        registration (:func:`~.refinement.reregistered_model`: the design's DM modes evaluated on
        the registered footprint, the latent basis extended by their part outside the nominal
        one), with the exact coupling and the least-squares command fixed; a new estimator on it,
        the timings kept. At an episode start only (the tracked state's basis changes). A
        re-registered model that predicts the kept frames no better than the nominal one
        (``OnlineRefiner.observation_error``) is not taken: the nominal model's own coupling, no
        more refinement."""
        from .refinement import registered_command_maps, reregistered_model

        t0 = time.perf_counter()
        old = self.estimator
        refiner, settings = old.refiner, old.refiner.settings
        affine = refiner.affine.detach().clone()
        gains = refiner.gains.detach().clone() if settings.reregister_gains else None
        model, coupling, command_matrix, info = reregistered_model(
            self.model, registered_command_maps(self.model, affine, gains))
        errors = {"error_nominal": refiner.observation_error(),
                  "error_reregistered": refiner.observation_error(model, coupling)}
        registration = {"affine": affine, "gains": gains, "refinements": refiner.refinements, **info,
                        **errors, "taken": errors["error_reregistered"] < errors["error_nominal"]}
        if not registration["taken"]:  # it predicts the kept frames no better: the nominal model
            refiner.freeze(None, None, registration)
            old.stage_seconds["refinement"] += time.perf_counter() - t0
            return
        estimator = dataclasses.replace(self.config.estimator, extra_modes=model.n_modal - model.n_commands)
        self.config = dataclasses.replace(self.config, estimator=estimator)
        self.model = model
        self.estimator = TrackedEstimator(model, estimator, self.config.supervisor.probe_steps + 1)
        self.estimator.refiner.freeze(coupling, command_matrix, registration)
        self.law = Integrator(self.config.control.gain, self.estimator.dm_part)
        seconds = dict(old.stage_seconds)
        seconds["refinement"] += time.perf_counter() - t0
        self.estimator.stage_seconds = seconds

    def _restart_after_non_finite(self, prev: np.ndarray) -> None:
        """The fit diverged (a state of NaN or inf): the tracking starts again, with a warning."""
        supervisor = self.supervisor
        warnings.warn(f"{self.name}: the tracked fit gave a non-finite state at step "
                      f"{supervisor.step} of the episode; the tracking starts again (probes or "
                      "the acquisition, then a first fit)", RuntimeWarning, stacklevel=2)
        supervisor.restart(self.estimator, self._position, prev)
        supervisor.restarts += 1

    def with_extra_modes(self, extra_modes: int) -> "TrackedController":
        """This controller on the first ``extra_modes`` of its model's extra modes (beyond the
        paper): the later extra maps dropped from the model, and a latent-state policy's weights
        of them, so that the policy reads those modes as zero and the fit no longer estimates
        them. A fit of fewer modes is faster (its Gram matrices go as the modes squared); what
        it costs in correction is to be measured (``docs/reproduction.md`` gives the r0 sweep's).
        The env, the calibration and the rest of the config are kept."""
        model = self.model
        if not 0 <= extra_modes <= model.n_extra:
            raise ValueError(f"extra_modes must be in [0, {model.n_extra}] (the model's), got {extra_modes}")
        state = model.state_dict()
        state["extra_maps"] = state["extra_maps"][:extra_modes].clone()
        smaller = OpticsDynamics.from_state_dict(state, **model.meta)
        smaller.load_state_dict(state)
        actor = None
        if self.actor is not None:
            old, k = self.actor, model.n_commands
            actor = LatentActor(smaller.n_modal, k, old.hidden, old.inputs)
            weights = old.state_dict()
            if old.inputs == "all":  # the inputs: the state's modes, then the DM position
                keep = list(range(smaller.n_modal)) + list(range(model.n_modal, model.n_modal + k))
                for name in ("linear.weight", "mlp.0.weight"):
                    weights[name] = weights[name][:, keep]
            actor.load_state_dict(weights)
            actor.eval()
        estimator = dataclasses.replace(self.config.estimator, extra_modes=extra_modes)
        out = TrackedController(smaller, dataclasses.replace(self.config, estimator=estimator),
                                actor=actor, calibration=self.calibration)
        out.env_id, out.env_kwargs, out.image_shape = self.env_id, dict(self.env_kwargs), self.image_shape
        return out

    # ------------------------------------------------------------------------------ files
    def save(self, path: str | Path, training: dict | None = None) -> None:
        """The controller as one checkpoint (``FORMAT`` version ``VERSION``): its resolved config,
        model, law, calibration, env id and kwargs, and ``training`` (a trained policy's record,
        plain data) when given."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        calibration = None
        if self.calibration is not None:
            calibration = {k: torch.from_numpy(np.array(v, order="K")) if isinstance(v, np.ndarray) else v
                           for k, v in dataclasses.asdict(self.calibration).items()}
        actor = None if self.actor is None else {
            "hidden": self.actor.hidden, "inputs": self.actor.inputs, "weights": self.actor.state_dict()}
        torch.save({"format": FORMAT, "version": VERSION, "config": self.config.to_dict(),
                    "model_meta": self.model.meta, "model": self.model.state_dict(), "actor": actor,
                    "calibration": calibration, "env_id": self.env_id, "env_kwargs": dict(self.env_kwargs),
                    "image_shape": list(self.image_shape) if self.image_shape else None,
                    "training": training}, path)

    @classmethod
    def load(cls, path: str | Path, env: Any = None) -> "TrackedController":
        """A controller saved by :meth:`save` (``env`` is not needed); ``torch.load`` with
        ``weights_only=True``. The formats before this one raise :class:`LegacyCheckpointError`."""
        return cls.from_checkpoint(read_checkpoint(path))

    @classmethod
    def from_checkpoint(cls, data: dict) -> "TrackedController":
        """The controller of a checkpoint's contents (:func:`read_checkpoint`)."""
        model = OpticsDynamics.from_state_dict(data["model"], **data["model_meta"])
        model.load_state_dict(data["model"])
        actor = None
        if data["actor"] is not None:
            actor = LatentActor(model.n_modal, model.n_commands, data["actor"]["hidden"], data["actor"]["inputs"])
            actor.load_state_dict(data["actor"]["weights"])
            actor.eval()
        calibration = None
        if data["calibration"] is not None:
            from ncpa_gym.calibration import BenchCalibration

            calibration = BenchCalibration(**{k: v.numpy() if isinstance(v, torch.Tensor) else v
                                              for k, v in data["calibration"].items()})
        out = cls(model, TrackedConfig.from_dict(data["config"]), actor=actor, calibration=calibration)
        out.env_id, out.env_kwargs = data["env_id"], dict(data["env_kwargs"])
        out.image_shape = tuple(data["image_shape"]) if data["image_shape"] else None
        return out


def optics_feedback(env: Any, **options: Any) -> TrackedController:
    """Agent spec ``optics-feedback``: the integrator on the optics model of the env's calibration,
    the env's defaults (the forecast on a dynamic env); ``options`` are :class:`TrackedConfig`'s
    fields (``TrackedConfig.from_options``)."""
    return TrackedController.from_env(env, TrackedConfig.from_options(**options))


def optics_feedback_refined(env: Any, **options: Any) -> TrackedController:
    """Agent spec ``optics-feedback-refined``: :func:`optics_feedback` whose model learns the DM's
    registration online and, at the first episode start after the warm-up, is rebuilt on it
    (``refinement``: ``OnlineRefinement(reregister=True)`` unless given; no forecast). The
    rebuild needs an episode start: in the one long episode of a dynamic env's protocol the
    controller keeps the learnt coupling on the nominal basis."""
    if options.get("refinement") is None:
        from .refinement import OnlineRefinement

        options["refinement"] = OnlineRefinement(reregister=True)
    return optics_feedback(env, **options)


def optics_feedback_acquired(env: Any, **options: Any) -> TrackedController:
    """Agent spec ``optics-feedback-acquired``: :func:`optics_feedback` with the Fast & Furious
    acquisition (large aberrations on SI; ``acquisition`` unless given)."""
    return optics_feedback(env, **{"acquisition": "fast-and-furious", **options})


class LegacyCheckpointError(ValueError):
    """A latent-policy checkpoint of a format before ``FORMAT``, with the command that converts it."""

    def __init__(self, path: str | Path, what: str):
        super().__init__(f"{what}; convert it once with `po4ncpa convert {path} NEW.pt` (a file of "
                         "the first format also needs --env-kwargs JSON: the env kwargs it was "
                         "trained with, '{}' for the defaults)")


def load_plain(path: str | Path) -> Any:
    """``torch.load(weights_only=True)`` of ``path``. A file that needs full unpickling is refused
    with :class:`LegacyCheckpointError` (the first latent-policy format pickled an acquisition's
    numpy arrays), one torch cannot read with a ValueError."""
    import pickle

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "unsupported global" not in str(exc).lower():
            raise ValueError(f"{path} is not a checkpoint torch.load can read") from None
        raise LegacyCheckpointError(path, f"{path} holds pickled Python objects (torch.load with "
                                          "weights_only=True refuses it): if it is a latent-policy "
                                          "checkpoint of the first format") from None
    except (RuntimeError, EOFError, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise ValueError(f"{path} is not a checkpoint torch.load can read") from None


def read_checkpoint(path: str | Path) -> dict:
    """The contents of a tracked-controller checkpoint, checked for its format and version."""
    data = load_plain(path)
    if not isinstance(data, dict) or data.get("format") not in (FORMAT, *LEGACY_FORMATS):
        raise ValueError(f"{path} is not a tracked-controller checkpoint ({FORMAT})")
    if data["format"] in LEGACY_FORMATS:
        raise LegacyCheckpointError(path, f"{path} is a latent-policy checkpoint of an earlier format "
                                          f"({data['format']}, version {data.get('version', 1)})")
    if data.get("version") != VERSION:
        raise ValueError(f"{path}: tracked-controller checkpoint version {data.get('version')}, this "
                         f"code reads version {VERSION}")
    return data


def config_for_env(env: Any, config: TrackedConfig | None = None,
                   model: OpticsDynamics | None = None) -> TrackedConfig:
    """``config`` (None: the defaults) resolved for an env: its focal plane, static or dynamic,
    the forecast's wind the env's where none is given, the extra modes ``model``'s when given."""
    config = TrackedConfig() if config is None else config
    plane, dynamic = focal_plane(env), bool(env.unwrapped.dynamic)
    est = config.estimator
    if est.wants_forecast(dynamic) and est.wind is None:
        from .frozen_flow import env_wind

        config = dataclasses.replace(config, estimator=dataclasses.replace(est, wind=env_wind(env)))
    return config.resolve(plane, dynamic, None if model is None else model.n_modal - model.n_commands)


def calibration_model(env: Any, extra_modes: int) -> OpticsDynamics:
    """The optics model of an env's calibration alone (``OpticsDynamics.from_env``: pupil, DM mode
    maps and stroke, focal sampling, ``extra_modes`` Zernike modes beyond the DM's)."""
    return OpticsDynamics.from_env(env, extra_modes=extra_modes)


def focal_plane(env: Any) -> str:
    """The focal plane of an ncpa_gym env (``tracked_config.FOCAL_PLANES``)."""
    core = getattr(getattr(env, "unwrapped", None), "core", None)
    if core is None:
        raise ValueError("the optics model needs an ncpa_gym env (env.unwrapped.core)")
    return OpticsDynamics.FOCAL_PLANES[core.optics.focal_type]


def env_spec(env: Any) -> tuple[str | None, dict]:
    """The env id of ``env``'s spec and the kwargs it was made with beyond the registered ones
    (``gym.make(env_id, **kwargs)`` makes it again; ``max_episode_steps`` where it differs from
    the registration's), or (None, {}) without a spec. Kwargs that are not plain data are
    refused (ValueError): the checkpoint must be able to record them."""
    import gymnasium as gym

    from .agent import _json_like

    spec = getattr(env, "spec", None)
    if spec is None:
        return None, {}
    registered = gym.spec(spec.id)
    kw = {k: v for k, v in (spec.kwargs or {}).items()
          if k not in (registered.kwargs or {}) or registered.kwargs[k] != v}
    if spec.max_episode_steps != registered.max_episode_steps:
        kw["max_episode_steps"] = spec.max_episode_steps
    odd = sorted(k for k, v in kw.items() if not _json_like(v))
    if odd:
        raise ValueError(f"env kwargs {', '.join(odd)} of {spec.id} are not plain data (numbers, "
                         "strings, lists, dicts): a checkpoint could not record them")
    return spec.id, kw
