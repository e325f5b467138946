"""Stable-Baselines3 model-free agents for the NCPA envs.

- :class:`NCPAFeaturesExtractor`: a small CNN for the Dict observation. SB3's ``NatureCNN``
  wants uint8 images of at least 36 x 36 pixels; the NCPA images are 2 x 33 x 33 float32
  (signed, cube-root compressed), so they get their own encoder: three 3 x 3 convolutions
  (16, 32, 32 channels, stride 2 each: 33 -> 17 -> 9 -> 5 pixels) -> flatten, then the previous
  action joins at the first fully connected layer (as in the paper's policy) -> ``features_dim``
  features. It is kept small on purpose (about 1 M multiply-adds per image, 10x less than
  stride-1 first layers) so that off-policy agents do many gradient steps per CPU minute.
- :data:`HYPERPARAMS`: defaults per algorithm (PPO, SAC, TD3, A2C, DDPG), tuned for short
  20-step episodes with a dense per-step reward (discount 0.95, small initial exploration).
- :class:`TrainConfig` + :func:`train`: build the (vector) env, the model, TensorBoard logs,
  checkpoints, a tqdm progress bar, and save ``final_model.zip``. CLI: ``ncpa-sb3 train``.

On-policy algorithms (PPO, A2C) collect from several envs at once (``n_envs``, default 4), all in
one batch of the physics core (:class:`ncpa_gym.integrations.sb3.NCPASB3VecEnv`); off-policy ones
(SAC, TD3, DDPG) use one env and a replay buffer.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
from dataclasses import dataclass, field
from typing import Any, Optional

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

__all__ = [
    "NCPAFeaturesExtractor",
    "HYPERPARAMS",
    "ALGOS",
    "TrainConfig",
    "load_model",
    "make_model",
    "make_vec_env",
    "train",
    "TqdmCallback",
    "NCPAInfoCallback",
    "TimeBudgetCallback",
]

ON_POLICY = ("ppo", "a2c")
OFF_POLICY = ("sac", "td3", "ddpg")
ALGOS = ON_POLICY + OFF_POLICY


class NCPAFeaturesExtractor(BaseFeaturesExtractor):
    """CNN features for ``Dict(images=(C, H, W) float, prev_action=(N,))``.

    Any other Box key of the Dict is flattened and joined to ``prev_action``.

    Args:
        observation_space: the env's Dict observation space.
        features_dim: size of the output features.
        channels: output channels of the three convolutions.
        strides: their strides.
        image_key: key of the image stack.
    """

    def __init__(
        self,
        observation_space: gym.spaces.Dict,
        features_dim: int = 256,
        channels: tuple[int, int, int] = (16, 32, 32),
        strides: tuple[int, int, int] = (2, 2, 2),
        image_key: str = "images",
    ):
        super().__init__(observation_space, features_dim)
        if not isinstance(observation_space, gym.spaces.Dict) or image_key not in observation_space.spaces:
            raise ValueError(f"NCPAFeaturesExtractor needs a Dict space with {image_key!r}, got {observation_space}")
        self.image_key = image_key
        img_space = observation_space.spaces[image_key]
        if len(img_space.shape) != 3:
            raise ValueError(f"{image_key!r} must be (C, H, W), got {img_space.shape}")
        self.vector_keys = sorted(k for k in observation_space.spaces if k != image_key)
        n_vec = int(sum(int(np.prod(observation_space.spaces[k].shape)) for k in self.vector_keys))
        layers: list[nn.Module] = []
        c_in = img_space.shape[0]
        for c_out, stride in zip(channels, strides):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1), nn.ReLU()]
            c_in = c_out
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        with torch.no_grad():
            n_flat = self.cnn(torch.zeros((1,) + tuple(img_space.shape))).shape[1]
        self.head = nn.Sequential(nn.Linear(n_flat + n_vec, features_dim), nn.ReLU())

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        x = self.cnn(observations[self.image_key].float())
        parts = [x] + [observations[k].float().flatten(1) for k in self.vector_keys]
        return self.head(torch.cat(parts, dim=1))


def _policy_kwargs(features_dim: int = 256, **extra: Any) -> dict[str, Any]:
    kw = dict(
        features_extractor_class=NCPAFeaturesExtractor,
        features_extractor_kwargs=dict(features_dim=features_dim),
        normalize_images=False,
    )
    kw.update(extra)
    return kw


#: default constructor keywords per algorithm (``policy_kwargs`` included)
HYPERPARAMS: dict[str, dict[str, Any]] = {
    "ppo": dict(
        n_steps=256,  # per env: 4 envs x 256 = 1024 transitions per update
        batch_size=128,
        n_epochs=10,
        learning_rate=3e-4,
        gamma=0.95,
        gae_lambda=0.95,
        clip_range=0.2,
        ent_coef=0.0,
        max_grad_norm=0.5,
        policy_kwargs=_policy_kwargs(net_arch=dict(pi=[256], vf=[256]), log_std_init=-1.6),  # std 0.2
    ),
    "a2c": dict(
        n_steps=20,
        learning_rate=3e-4,
        gamma=0.95,
        gae_lambda=0.95,
        ent_coef=0.0,
        policy_kwargs=_policy_kwargs(net_arch=dict(pi=[256], vf=[256]), log_std_init=-1.6),
    ),
    "sac": dict(
        buffer_size=50_000,
        learning_starts=1_000,
        batch_size=128,
        learning_rate=3e-4,
        gamma=0.95,
        tau=0.005,
        train_freq=1,
        gradient_steps=1,
        ent_coef="auto",
        policy_kwargs=_policy_kwargs(net_arch=[256, 256], log_std_init=-1.6),
    ),
    "td3": dict(
        buffer_size=50_000,
        learning_starts=1_000,
        batch_size=128,
        learning_rate=3e-4,
        gamma=0.95,
        tau=0.005,
        train_freq=1,
        gradient_steps=1,
        policy_delay=2,
        action_noise_std=0.1,
        policy_kwargs=_policy_kwargs(net_arch=[256, 256]),
    ),
    "ddpg": dict(
        buffer_size=50_000,
        learning_starts=1_000,
        batch_size=128,
        learning_rate=3e-4,
        gamma=0.95,
        tau=0.005,
        train_freq=1,
        gradient_steps=1,
        action_noise_std=0.1,
        policy_kwargs=_policy_kwargs(net_arch=[256, 256]),
    ),
}


@dataclass
class TrainConfig:
    """What :func:`train` runs (``ncpa-sb3 train`` flags map one to one)."""

    env_id: str = "NCPA-StaticSI-v0"
    """registered NCPA env id"""
    algo: str = "ppo"
    """one of ppo, sac, td3, a2c, ddpg"""
    timesteps: int = 100_000
    """total env steps (summed over the vector envs)"""
    logdir: str = "runs/sb3"
    """TensorBoard logs, checkpoints, final_model.zip and config.json go here"""
    seed: Optional[int] = 0
    """seed of model and envs"""
    n_envs: Optional[int] = None
    """parallel envs; default 4 for PPO/A2C, 1 for SAC/TD3/DDPG"""
    checkpoint_freq: int = 10_000
    """save a checkpoint every this many env steps (0: never)"""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """extra ``gymnasium.make`` keywords (r0, noise, ...)"""
    hyperparams: dict[str, Any] = field(default_factory=dict)
    """overrides of :data:`HYPERPARAMS` for the algorithm"""
    device: str = "cpu"
    """torch device"""
    torch_threads: Optional[int] = None
    """torch.set_num_threads (None: leave as is)"""
    subproc: bool = False
    """run the vector envs in subprocesses (SubprocVecEnv) instead of DummyVecEnv"""
    num_workers: int = 0
    """the batched adapter's physics split over this many worker processes
    (``NCPAVectorEnv(num_workers=N)``; 0: in this process); not with ``subproc``"""
    progress_bar: bool = True
    """tqdm progress bar"""
    max_minutes: Optional[float] = None
    """stop after this many minutes of wall-clock time even if ``timesteps`` is not reached"""
    max_cpu_minutes: Optional[float] = None
    """stop after this many minutes of process CPU time (a fixed compute budget)"""
    verbose: int = 0
    """SB3 verbosity"""


def make_vec_env(env_id: str, n_envs: int = 1, seed: Optional[int] = 0, env_kwargs: Optional[dict] = None,
                 subproc: bool = False, num_workers: int = 0):
    """SB3 ``VecEnv`` of ``n_envs`` sub-envs of ``env_id`` (with episode statistics).

    By default the batched adapter :class:`ncpa_gym.integrations.sb3.NCPASB3VecEnv`: every
    sub-env in one physics batch, in ``VecMonitor``. ``subproc=True`` (and ``n_envs > 1``) runs one
    single env per ``SubprocVecEnv`` worker instead (SB3's ``make_vec_env``, ``Monitor`` per env).
    ``num_workers``: the batched adapter's physics over that many worker processes.
    """
    import ncpa_gym  # noqa: F401  (registers the ids)

    if subproc and num_workers:
        raise ValueError("subproc and num_workers both ask for processes: subproc runs one single "
                         "env per process, num_workers splits the batched adapter; choose one")
    if not subproc or n_envs == 1:
        from ncpa_gym.integrations.sb3 import make_sb3_vec_env

        kwargs = dict(env_kwargs or {})
        if num_workers:
            kwargs["num_workers"] = num_workers
        return make_sb3_vec_env(env_id, n_envs=n_envs, seed=seed, **kwargs)
    from stable_baselines3.common.env_util import make_vec_env as _sb3_make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    return _sb3_make_vec_env(env_id, n_envs=n_envs, seed=seed, env_kwargs=dict(env_kwargs or {}),
                             vec_env_cls=SubprocVecEnv)


def _algo_class(algo: str):
    import stable_baselines3 as sb3

    key = algo.lower()
    if key not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGOS)}")
    return getattr(sb3, key.upper())


def load_model(algo: str, path: str):
    """A model of ``algo`` saved with ``model.save(path)``, loaded on the CPU."""
    return _algo_class(algo).load(path, device="cpu")


def make_model(algo: str, env, *, seed: Optional[int] = 0, tensorboard_log: Optional[str] = None,
               device: str = "cpu", verbose: int = 0, **overrides: Any):
    """An untrained SB3 model with :data:`HYPERPARAMS` (``overrides`` win)."""
    key = algo.lower()
    cls = _algo_class(key)
    params = copy.deepcopy(HYPERPARAMS[key])
    extra_policy = overrides.pop("policy_kwargs", None)
    params.update(overrides)
    if extra_policy:
        params["policy_kwargs"] = {**params.get("policy_kwargs", {}), **extra_policy}
    noise_std = params.pop("action_noise_std", None)
    if noise_std:
        from stable_baselines3.common.noise import NormalActionNoise

        n = int(np.prod(env.action_space.shape))
        params["action_noise"] = NormalActionNoise(np.zeros(n), float(noise_std) * np.ones(n))
    return cls("MultiInputPolicy", env, seed=seed, tensorboard_log=tensorboard_log, device=device,
               verbose=verbose, **params)


class TqdmCallback(BaseCallback):
    """tqdm progress bar over env steps (SB3's own needs ``rich``)."""

    def __init__(self, total: int):
        super().__init__()
        self.total = int(total)
        self.bar = None

    def _on_training_start(self) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(total=self.total, unit="step", desc="training", dynamic_ncols=True,
                        disable=None)  # None: no bar when stderr is not a terminal (a log)

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        if self.bar is not None:
            self.bar.close()


class TimeBudgetCallback(BaseCallback):
    """Stops training after ``minutes`` of wall-clock time or ``cpu_minutes`` of process CPU time.

    The CPU budget is the fair one on a shared machine. Logs ``time/cpu_seconds`` beside SB3's
    own ``time/`` figures.
    """

    def __init__(self, minutes: Optional[float] = None, cpu_minutes: Optional[float] = None):
        super().__init__()
        self.seconds = 60.0 * float(minutes) if minutes else float("inf")
        self.cpu_seconds = 60.0 * float(cpu_minutes) if cpu_minutes else float("inf")
        self.t0 = 0.0
        self.cpu0 = 0.0

    def _on_training_start(self) -> None:
        import time

        self.t0 = time.monotonic()
        self.cpu0 = time.process_time()

    def _on_step(self) -> bool:
        import time

        cpu = time.process_time() - self.cpu0
        if self.n_calls % 100 == 0:
            self.logger.record("time/cpu_seconds", cpu)
        return time.monotonic() - self.t0 < self.seconds and cpu < self.cpu_seconds


class NCPAInfoCallback(BaseCallback):
    """Logs the NCPA metrics of the last frame of every finished episode under ``ncpa/``.

    ``ncpa/final_strehl``, ``ncpa/final_coronagraphic_light`` (PC/VVC),
    ``ncpa/final_residual_rms_nm``, ``ncpa/final_residual_rms_control_nm`` (means over the episodes
    that ended since the last log). Also writes the hyper-parameters once as TensorBoard text.
    """

    KEYS = ("strehl", "coronagraphic_light", "residual_rms_nm", "residual_rms_control_nm")

    def __init__(self, hparams_text: Optional[str] = None):
        super().__init__()
        self.hparams_text = hparams_text

    def _on_training_start(self) -> None:
        if not self.hparams_text:
            return
        from stable_baselines3.common.logger import TensorBoardOutputFormat

        for fmt in self.logger.output_formats:
            if isinstance(fmt, TensorBoardOutputFormat):
                fmt.writer.add_text("hyperparameters", self.hparams_text, 0)
                fmt.writer.flush()

    def _on_step(self) -> bool:
        dones = self.locals.get("dones")
        infos = self.locals.get("infos")
        if dones is None or infos is None:
            return True
        for done, info in zip(dones, infos):
            if done:
                for k in self.KEYS:
                    if k in info:
                        self.logger.record_mean(f"ncpa/final_{k}", float(info[k]))
        return True


def _jsonable_params(params: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in params.items():
        if isinstance(v, dict):
            out[k] = _jsonable_params(v)
        elif isinstance(v, type):
            out[k] = f"{v.__module__}.{v.__qualname__}"
        elif isinstance(v, (int, float, str, bool, list, tuple)) or v is None:
            out[k] = v
        else:
            out[k] = repr(v)
    return out


def train(config: TrainConfig):
    """Train an SB3 agent; returns the model (also saved as ``logdir/final_model.zip``).

    ``logdir`` receives ``config.json`` (config + effective hyper-parameters), TensorBoard event
    files (``tb/``), checkpoints (``checkpoints/ALGO_STEPS_steps.zip``) and ``final_model.zip``.
    """
    algo = config.algo.lower()
    _algo_class(algo)
    if config.timesteps < 1:
        raise ValueError("timesteps must be >= 1")
    if config.torch_threads:
        torch.set_num_threads(int(config.torch_threads))
    n_envs = config.n_envs or (4 if algo in ON_POLICY else 1)
    os.makedirs(config.logdir, exist_ok=True)

    env = make_vec_env(config.env_id, n_envs=n_envs, seed=config.seed, env_kwargs=config.env_kwargs,
                       subproc=config.subproc, num_workers=config.num_workers)
    overrides = dict(config.hyperparams)
    if algo in OFF_POLICY:
        overrides.setdefault("learning_starts", min(HYPERPARAMS[algo]["learning_starts"], max(config.timesteps // 10, 1)))
    model = make_model(algo, env, seed=config.seed, tensorboard_log=os.path.join(config.logdir, "tb"),
                       device=config.device, verbose=config.verbose, **overrides)

    effective = copy.deepcopy(HYPERPARAMS[algo])
    effective.update(copy.deepcopy(overrides))
    record = {"config": dataclasses.asdict(config) | {"n_envs": n_envs}, "hyperparams": _jsonable_params(effective)}
    text = json.dumps(record, indent=2, default=repr)
    with open(os.path.join(config.logdir, "config.json"), "w", encoding="utf-8") as fh:
        fh.write(text)

    callbacks: list[BaseCallback] = [NCPAInfoCallback(hparams_text="```\n" + text + "\n```")]
    if config.checkpoint_freq > 0:
        callbacks.append(CheckpointCallback(save_freq=max(config.checkpoint_freq // n_envs, 1),
                                            save_path=os.path.join(config.logdir, "checkpoints"),
                                            name_prefix=algo))
    if config.progress_bar:
        callbacks.append(TqdmCallback(config.timesteps))
    if config.max_minutes or config.max_cpu_minutes:
        callbacks.append(TimeBudgetCallback(config.max_minutes, config.max_cpu_minutes))
    import time

    t0, cpu0 = time.monotonic(), time.process_time()
    try:
        model.learn(total_timesteps=int(config.timesteps), callback=CallbackList(callbacks), tb_log_name=algo)
    finally:
        model.save(os.path.join(config.logdir, "final_model"))
        env.close()
        summary = {"timesteps_done": int(model.num_timesteps), "wall_seconds": time.monotonic() - t0,
                   "cpu_seconds": time.process_time() - cpu0}
        with open(os.path.join(config.logdir, "train_summary.json"), "w", encoding="utf-8") as fh:
            json.dump(summary, fh, indent=2)
    return model
