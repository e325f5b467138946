"""Beyond the paper: a PO4NCPA policy that acts on the optics model's tracked state.

The paper's policy maps images ``(o_t, o_{t-1}, a_{t-1})`` to a command, and so must solve the
phase retrieval (the even modes' sign included) inside a CNN. Here the optics model does that
part, as the state feedback of :mod:`.feedback` does (tracked state, twin check, known dither),
and the policy is a small network on its latent state, the design of latent-state actors in
model-based RL (PlaNet, Dreamer). What stays the paper's: the policy is trained only by
back-propagating the env's differentiable reward through imagined roll-outs of the model
(random horizon H in [2, 7], minibatches of stored states, Adam), on the states its own live
episodes visit (Algorithm 1's loop, with the dynamic envs' continuing schedule).

The model is the optics model (:class:`OpticsDynamics`) of the env's calibration (or of a PO4NCPA
checkpoint); it is not refined here. An untrained policy commands nothing (open loop plus the
known probes and dither); what it learns is measured against the integrator on the same tracked
state (``docs/reproduction.md``).

    agent = LatentPolicyAgent(gym.make("NCPA-DynamicSI-v0"))
    agent.learn(total_episodes=200, time_limit=3600)
    agent.save("latent.pt")
    agent = LatentPolicyAgent.load("latent.pt")     # no env needed
    action, _ = agent.predict(obs)                  # SB3 signature, one env

Checkpoints (schema ``FORMAT`` / ``VERSION`` 2) hold the resolved :class:`LatentPolicyConfig`, the
controller's options (an acquisition's calibration as tensors), the env id and kwargs, the model
and the actor: plain data and tensors, so they load with ``torch.load(weights_only=True)``. A
checkpoint of the earlier format (``LEGACY_FORMAT``) is refused with a
:class:`LegacyCheckpointError` that names the one-off conversion, ``po4ncpa convert OLD NEW
--env-kwargs JSON`` (:func:`convert_legacy_checkpoint`; the old format did not record the env's
kwargs, so the conversion is told them).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from .config import LatentPolicyConfig
from .feedback import TrackedStateFeedback, calibration_model, with_env
from .optics_model import OpticsDynamics

__all__ = ["LatentActor", "LatentPolicyConfig", "LatentPolicyController", "LatentPolicyAgent",
           "LegacyCheckpointError", "convert_legacy_checkpoint", "imagined_return"]

#: the checkpoint schema of :meth:`LatentPolicyAgent.save`: ``format`` and ``version`` keys
FORMAT = "po4ncpa-latent"
VERSION = 2
#: the format before version 2 (no version, no env kwargs, an acquisition's calibration pickled
#: as numpy arrays): refused by :meth:`LatentPolicyAgent.load`, converted by
#: :func:`convert_legacy_checkpoint` (``po4ncpa convert OLD NEW --env-kwargs JSON``)
LEGACY_FORMAT = "po4ncpa-latent-1"


class LatentActor(nn.Module):
    """Command ``a = W s + MLP(s)`` of a latent state ``s = (z, d)``: the model's modal state z
    (DM modes, then the extra ones; with ``inputs="dm"`` the DM modes only) and the DM position d
    (action units). Both output layers start at zero, so an untrained actor commands nothing."""

    INPUTS = ("all", "dm")

    def __init__(self, n_modal: int, n_commands: int, hidden: int = 256, inputs: str = "all"):
        super().__init__()
        if hidden < 1:
            raise ValueError("hidden must be >= 1")
        if inputs not in self.INPUTS:
            raise ValueError(f"inputs must be one of {self.INPUTS}, got {inputs!r}")
        self.n_modal, self.n_commands, self.hidden = int(n_modal), int(n_commands), int(hidden)
        self.inputs = inputs
        n_in = (self.n_modal if inputs == "all" else self.n_commands) + self.n_commands
        self.linear = nn.Linear(n_in, n_commands)
        self.mlp = nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, n_commands))
        for layer in (self.linear, self.mlp[-1]):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, z: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        s = torch.cat([z if self.inputs == "all" else z[..., : self.n_commands], position], dim=-1)
        return self.linear(s) + self.mlp(s)


def imagined_return(model: OpticsDynamics, actor: LatentActor, z: torch.Tensor,
                    position: torch.Tensor, horizon: int, reward_fn: Callable) -> torch.Tensor:
    """Return (B,) of ``horizon`` imagined steps from states z (B, P) at DM positions (B, K): each
    step commands ``actor(z, d)`` clipped as the env clips it (action and DM to [-1, 1]), moves
    the state by the DM's actual change and scores the model's image with ``reward_fn``."""
    total = z.new_zeros(z.shape[0])
    for _ in range(horizon):
        action = actor(z, position).clamp(-1.0, 1.0)
        moved = (position + action).clamp(-1.0, 1.0)
        z = z + model.pad(moved - position, z.shape[-1])
        position = moved
        total = total + reward_fn(model.render(z))
    return total


class LatentPolicyController(TrackedStateFeedback):
    """:class:`TrackedStateFeedback` with the actor's command in place of the integrator's (the
    same tracking, probes, twin check and known dither)."""

    name = "po4ncpa-latent"

    def __init__(self, model: OpticsDynamics, actor: LatentActor, **kwargs: Any):
        super().__init__(model, **kwargs)
        if actor.n_modal != model.n_modal or actor.n_commands != model.n_commands:
            raise ValueError(f"the actor takes {actor.n_modal} modal + {actor.n_commands} DM inputs, "
                             f"the model has {model.n_modal} + {model.n_commands}")
        self.actor = actor

    def _command(self, state: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        return self.actor(state, position)


class LatentPolicyAgent:
    """Train and run the latent-state PO4NCPA policy on one SI, PC or VVC env (beyond the paper).

    Args:
        env: the env to train on (None for an agent loaded for prediction only).
        config: :class:`LatentPolicyConfig`.
        model: the optics model (default: ``OpticsDynamics.from_env`` of ``env``, with the extra
            modes of :data:`feedback.DEFAULTS`).
        controller_kwargs: options of the tracking controller (dither, probes, twin check...;
            :class:`TrackedStateFeedback`).
        tensorboard_log: folder for TensorBoard scalars (None: none).
    """

    name = "po4ncpa-latent"

    def __init__(self, env: Any = None, config: LatentPolicyConfig | None = None,
                 model: OpticsDynamics | None = None, controller_kwargs: dict | None = None,
                 tensorboard_log: str | Path | None = None):
        self.config = config or LatentPolicyConfig()
        self.env = env
        if model is None:
            if env is None:
                raise ValueError("LatentPolicyAgent needs an env or a model")
            model = calibration_model(env)
        self.model = model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        torch.manual_seed(self.config.seed)
        self.actor = LatentActor(model.n_modal, model.n_commands, self.config.hidden,
                                 self.config.actor_inputs)
        self.controller_kwargs = with_env(dict(controller_kwargs or {}), env)
        self.controller = LatentPolicyController(self.model, self.actor, **self.controller_kwargs)
        self.action_dim = model.n_commands
        self.optimizer = torch.optim.Adam(self.actor.parameters(), lr=self.config.lr)
        self.env_id, self.env_kwargs = _env_spec(env)
        self.image_shape = tuple(env.observation_space["images"].shape[1:]) if env is not None else None
        self.num_episodes = self.num_timesteps = 0
        self.train_seconds = 0.0
        self.history: list[dict[str, float]] = []
        self.tensorboard_log = tensorboard_log
        self._states = torch.zeros(0, model.n_modal)
        self._positions = torch.zeros(0, model.n_commands)
        self._rng = np.random.default_rng(self.config.seed)
        self._obs = None

    # ------------------------------------------------------------------------------- acting
    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """The next command of one env (SB3 signature; see :meth:`TrackedStateFeedback.predict`)."""
        return self.controller.predict(observation, state, episode_start, deterministic)

    # ------------------------------------------------------------------------------- training
    def learn(self, total_episodes: int, time_limit: float | None = None,
              progress_bar: bool = True, callback: Callable | None = None,
              checkpoint_path: str | Path | None = None, checkpoint_every: int = 100
              ) -> "LatentPolicyAgent":
        """Run ``total_episodes`` more episodes: play one with the present actor (tracked states
        and DM positions stored), then ``policy_iterations`` actor steps on imagined returns from
        stored states. ``time_limit`` (seconds) stops the call after that much training time;
        the flat-DM schedule switches at ``flatten_dm_fraction`` of the episodes or of the time
        (trained before plus the limit), whichever comes first; so does the learning rate's
        decay. ``callback(agent, stats)`` returning False stops training. ``checkpoint_path`` is
        written every ``checkpoint_every`` episodes and at the end."""
        if self.env is None:
            raise RuntimeError("learn() needs an env")
        if total_episodes < 0:
            raise ValueError("total_episodes must be >= 0")
        if time_limit is not None and not time_limit > 0:
            raise ValueError("time_limit must be > 0 seconds")
        cfg = self.config
        target = self.num_episodes + int(total_episodes)
        schedule_seconds = None if time_limit is None else self.train_seconds + float(time_limit)
        call_start, episode_start = self.train_seconds, self.num_episodes
        dynamic = bool(self.env.unwrapped.core.config.dynamic)
        writer = None
        if self.tensorboard_log is not None:
            from torch.utils.tensorboard import SummaryWriter
            writer = SummaryWriter(str(self.tensorboard_log))
        bar = None
        if progress_bar:
            from tqdm.auto import tqdm
            bar = tqdm(total=int(total_episodes), desc="PO4NCPA-latent", unit="ep", dynamic_ncols=True,
                       disable=None)  # None: no bar when stderr is not a terminal (a log)
        try:
            while self.num_episodes < target:
                if time_limit is not None and self.train_seconds - call_start >= time_limit:
                    break
                t0 = time.perf_counter()
                progress = (self.num_episodes - episode_start) / max(target - episode_start, 1)
                if time_limit is not None:
                    progress = max(progress, (self.train_seconds - call_start) / time_limit)
                flatten = not dynamic or self._obs is None or (
                    self.num_episodes < cfg.flatten_dm_fraction * target
                    and (schedule_seconds is None
                         or self.train_seconds < cfg.flatten_dm_fraction * schedule_seconds))
                ep = self._play_episode(flatten)
                t_env = time.perf_counter() - t0
                lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + np.cos(np.pi * min(progress, 1.0)))
                lr = float(lr)
                for group in self.optimizer.param_groups:
                    group["lr"] = lr
                loss = self.train_actor(cfg.policy_iterations)
                self.num_episodes += 1
                self.num_timesteps += ep["steps"]
                self.train_seconds += time.perf_counter() - t0
                stats = {"episode": self.num_episodes, **ep, "flatten_dm": float(flatten),
                         "imagined_return": -loss, "lr": lr, "train_seconds": self.train_seconds,
                         "time_env": t_env, "states": float(len(self._states))}
                self.history.append(stats)
                if writer is not None:
                    for key in ("episode_reward", self.figure_key, "imagined_return", "flatten_dm", "lr"):
                        writer.add_scalar(f"latent/{key}", stats[key], self.num_episodes)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(R=f"{ep['episode_reward']:.3f}",
                                    last=f"{ep[self.figure_key]:.4g}")
                if checkpoint_path is not None and self.num_episodes % checkpoint_every == 0:
                    self.save(checkpoint_path)
                if callback is not None and callback(self, stats) is False:
                    break
            if checkpoint_path is not None:
                self.save(checkpoint_path)
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                writer.close()
        return self

    @property
    def figure_key(self) -> str:
        """The history's key of the env's figure of merit: the last step's Strehl (SI) or
        coronagraphic light (PC)."""
        return "strehl_last" if self.model.coronagraph == "none" else "coronagraphic_light_last"

    @torch.no_grad()
    def _play_episode(self, flatten: bool) -> dict[str, float]:
        """One live episode with the present actor; stores its tracked states. Returns the
        history's entries of PO4NCPA (``episode_reward``, ``steps``, ``strehl_last``, and
        ``coronagraphic_light_last`` on PC)."""
        if flatten:
            # PO4NCPA's training seeds: never the evaluations' (docs/reproduction.md, "Seeds")
            seed = np.random.SeedSequence([self.config.seed, 7919, self.num_episodes]).generate_state(1)[0]
            self._obs, _ = self.env.reset(seed=int(seed))
        else:
            self._obs, _ = self.env.reset(options={"flatten_dm": False})
        states, positions, rewards = [], [], []
        done = False
        while not done:
            action, _ = self.controller.predict(self._obs)
            if self.controller.state is not None:  # what the actor corrected (forecast or not)
                states.append(self.controller.command_state)
                positions.append(self.controller.frame_position)
            self._obs, reward, terminated, truncated, info = self.env.step(action)
            rewards.append(float(reward))
            done = terminated or truncated
        if states:
            keep = self.config.buffer_size
            self._states = torch.cat([self._states, torch.stack(states)])[-keep:]
            self._positions = torch.cat([self._positions, torch.stack(positions)])[-keep:]
        out = {"episode_reward": float(np.sum(rewards)), "steps": len(rewards),
               "strehl_last": float(info["strehl"])}
        if "coronagraphic_light" in info:
            out["coronagraphic_light_last"] = float(info["coronagraphic_light"])
        return out

    def train_actor(self, iterations: int) -> float:
        """``iterations`` Adam steps on minus the mean imagined return of stored states; returns
        the last step's loss (nan when nothing is stored or ``iterations`` is 0)."""
        cfg = self.config
        if not len(self._states) or iterations == 0:
            return float("nan")
        reward_fn = self.env.unwrapped.reward_fn
        lo, hi = cfg.horizon
        loss = torch.tensor(float("nan"))
        self.actor.train()
        for _ in range(iterations):
            idx = torch.from_numpy(self._rng.integers(len(self._states), size=cfg.batch_size))
            horizon = int(self._rng.integers(lo, hi + 1))
            loss = -imagined_return(self.model, self.actor, self._states[idx], self._positions[idx],
                                    horizon, reward_fn).mean()
            self.optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.grad_clip)
            self.optimizer.step()
        self.actor.eval()
        return float(loss.detach())

    # ------------------------------------------------------------------------------- files
    def save(self, path: str | Path) -> None:
        """Model, actor, controller options, config, env id and kwargs, and history (a small
        inference file, schema ``FORMAT`` version ``VERSION``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        config = dataclasses.asdict(self.config)
        config["horizon"] = list(config["horizon"])
        torch.save({"format": FORMAT, "version": VERSION, "config": config,
                    "model_meta": self.model.meta, "model": self.model.state_dict(),
                    "actor": self.actor.state_dict(), "controller_kwargs": _plain_kwargs(self.controller_kwargs),
                    "env_id": self.env_id, "env_kwargs": dict(self.env_kwargs),
                    "image_shape": list(self.image_shape) if self.image_shape else None,
                    "num_episodes": self.num_episodes, "num_timesteps": self.num_timesteps,
                    "train_seconds": self.train_seconds, "history": self.history}, path)

    @classmethod
    def load(cls, path: str | Path, env: Any = None) -> "LatentPolicyAgent":
        """An agent saved by :meth:`save` (``env`` only to train further); ``torch.load`` with
        ``weights_only=True``. A checkpoint of the format before version 2 raises
        :class:`LegacyCheckpointError` (convert it once: ``po4ncpa convert OLD NEW``)."""
        data = load_plain(Path(path))
        if not isinstance(data, dict) or data.get("format") not in (FORMAT, LEGACY_FORMAT):
            raise ValueError(f"{path} is not a latent-policy checkpoint ({FORMAT})")
        if data["format"] == LEGACY_FORMAT:
            raise LegacyCheckpointError(path)
        if data.get("version") != VERSION:
            raise ValueError(f"{path}: latent-policy checkpoint version {data.get('version')}, this "
                             f"code reads version {VERSION}")
        return cls._from_data(data, env)

    @classmethod
    def _from_data(cls, data: dict, env: Any) -> "LatentPolicyAgent":
        """The agent of a checkpoint's contents (this version's, or a legacy one's being
        converted: :func:`convert_legacy_checkpoint`)."""
        cfg = dict(data["config"])
        cfg["horizon"] = tuple(cfg["horizon"])
        model = OpticsDynamics.from_state_dict(data["model"], **data["model_meta"])
        model.load_state_dict(data["model"])
        kwargs = dict(data["controller_kwargs"])
        if isinstance(kwargs.get("calibration"), dict):  # an acquisition's, saved as tensors
            from ncpa_gym.calibration import BenchCalibration

            kwargs["calibration"] = BenchCalibration(**{
                k: v.numpy() if isinstance(v, torch.Tensor) else v
                for k, v in kwargs["calibration"].items()})
        agent = cls(env, LatentPolicyConfig(**cfg), model=model, controller_kwargs=kwargs)
        agent.actor.load_state_dict(data["actor"])
        agent.actor.eval()
        if env is None:
            agent.env_id, agent.env_kwargs = data["env_id"], dict(data["env_kwargs"])
        agent.image_shape = tuple(data["image_shape"]) if data["image_shape"] else None
        for key in ("num_episodes", "num_timesteps", "train_seconds", "history"):
            setattr(agent, key, data[key])
        return agent


class LegacyCheckpointError(ValueError):
    """A latent-policy checkpoint of the format before version 2, with the command that converts it."""

    def __init__(self, path: str | Path, what: str | None = None):
        what = what or f"{path} is a latent-policy checkpoint of the old format ({LEGACY_FORMAT})"
        super().__init__(f"{what}; convert it once with `po4ncpa convert {path} NEW.pt --env-kwargs "
                         "JSON` (the env kwargs it was trained with, '{}' for the defaults)")


def load_plain(path: Path) -> Any:
    """``torch.load(weights_only=True)`` of ``path``. A file that needs full unpickling is refused
    with :class:`LegacyCheckpointError` (the legacy format pickled an acquisition's numpy
    arrays), one torch cannot read with a ValueError."""
    import pickle

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "unsupported global" not in str(exc).lower():
            raise ValueError(f"{path} is not a checkpoint torch.load can read") from None
        raise LegacyCheckpointError(path, f"{path} holds pickled Python objects (torch.load with "
                                          f"weights_only=True refuses it): if it is a latent-policy "
                                          f"checkpoint of the old format ({LEGACY_FORMAT})") from None


def convert_legacy_checkpoint(src: str | Path, dst: str | Path, env_kwargs: dict) -> Path:
    """Rewrite the legacy-format checkpoint ``src`` (``LEGACY_FORMAT``) as ``dst`` in the present
    schema: ``env_kwargs`` (the kwargs of the env it was trained on; the old format did not record
    them) added, the config resolved in full, an acquisition's calibration as tensors, the
    model's metadata of the checkpoints that saved the coronagraph alone. The weights, options
    and history are unchanged, so the agent's actions are the same bit for bit.

    ``src`` is read with full unpickling (``weights_only=False``: only for files you trust).
    """
    src, dst = Path(src), Path(dst)
    data = torch.load(src, map_location="cpu", weights_only=False)
    if not isinstance(data, dict) or data.get("format") != LEGACY_FORMAT:
        raise ValueError(f"{src} is not a legacy latent-policy checkpoint ({LEGACY_FORMAT})")
    if not isinstance(env_kwargs, dict):
        raise ValueError(f"env_kwargs must be a dict, got {type(env_kwargs).__name__}")
    data = dict(data, env_kwargs=dict(env_kwargs))
    data["config"] = dataclasses.asdict(LatentPolicyConfig(**{**data["config"],
                                                              "horizon": tuple(data["config"]["horizon"])}))
    # checkpoints before the vortex model saved the coronagraph alone
    data["model_meta"] = data.get("model_meta") or {"coronagraph": data["coronagraph"]}
    LatentPolicyAgent._from_data(data, None).save(dst)
    return dst


def _env_spec(env: Any) -> tuple[str | None, dict]:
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


def _plain_kwargs(kwargs: dict) -> dict:
    """Controller options as plain data for a checkpoint: an acquisition's calibration as a
    dict of tensors and plain values (rebuilt by :meth:`LatentPolicyAgent.load`)."""
    calibration = kwargs.get("calibration")
    if calibration is None:
        return dict(kwargs)
    fields = calibration if isinstance(calibration, dict) else dataclasses.asdict(calibration)
    return {**kwargs, "calibration": {k: torch.from_numpy(np.array(v, order="K")) if isinstance(v, np.ndarray)
                                      else v for k, v in fields.items()}}
