"""Beyond the paper: train the PO4NCPA policy on the optics model's tracked state.

The paper's policy maps images ``(o_t, o_{t-1}, a_{t-1})`` to a command, and so must solve the
phase retrieval (the even modes' sign included) inside a CNN. Here the optics model does that
part (a :class:`~.controller.TrackedController`'s estimator: tracked state, twin check, known
dither), and the policy is a small network on its latent state (:class:`~.control_law.LatentActor`),
the design of latent-state actors in model-based RL (PlaNet, Dreamer). What stays the paper's: the
policy is trained only by back-propagating the env's differentiable reward through imagined
roll-outs of the model (random horizon H in [2, 7], minibatches of stored states, Adam), on the
states its own live episodes visit (Algorithm 1's loop, with the dynamic envs' continuing schedule).

The model is the optics model (:class:`OpticsDynamics`) of the env's calibration (or a given
one); it is not refined here. An untrained policy commands nothing (open loop plus the known
probes and dither); what it learns is measured against the integrator on the same tracked state
(``docs/reproduction.md``).

    agent = LatentPolicyAgent(gym.make("NCPA-DynamicSI-v0"))
    agent.learn(total_episodes=200, time_limit=3600)
    agent.save("latent.pt")                          # a TrackedController checkpoint
    controller = TrackedController.load("latent.pt")  # no env needed
    action, _ = controller.predict(obs)               # SB3 signature, one env
    agent = LatentPolicyAgent.load("latent.pt", env)  # to train further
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
from .control_law import LatentActor
from .controller import TrackedController, config_for_env, calibration_model, read_checkpoint
from .optics_model import OpticsDynamics
from .tracked_config import TrackedConfig

__all__ = ["LatentPolicyAgent", "LatentPolicyConfig", "imagined_return"]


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


class LatentPolicyAgent:
    """Train the latent-state PO4NCPA policy of a :class:`~.controller.TrackedController` on one SI,
    PC or VVC env (beyond the paper).

    Args:
        env: the env to train on (None for an agent loaded for prediction only).
        config: :class:`LatentPolicyConfig`, the training's.
        model: the optics model (default: ``calibration_model`` of ``env``, with the extra modes
            of the tracked config).
        tracked: the controller's :class:`~.tracked_config.TrackedConfig` (its control law is the
            policy; None: the defaults of the env).
        tensorboard_log: folder for TensorBoard scalars (None: none).
        controller: a loaded controller whose policy to train further (:meth:`load`), in place
            of ``model`` and ``tracked``.
    """

    name = "po4ncpa-tracked"

    def __init__(self, env: Any = None, config: LatentPolicyConfig | None = None,
                 model: OpticsDynamics | None = None, tracked: TrackedConfig | None = None,
                 tensorboard_log: str | Path | None = None, controller: TrackedController | None = None):
        self.config = config or LatentPolicyConfig()
        self.env = env
        if controller is None:
            if env is None:
                raise ValueError("LatentPolicyAgent needs an env (or a loaded controller)")
            tracked = config_for_env(env, tracked, model)
            if model is None:
                model = calibration_model(env, tracked.estimator.extra_modes)
            torch.manual_seed(self.config.seed)
            actor = LatentActor(model.n_modal, model.n_commands, self.config.hidden, self.config.actor_inputs)
            controller = TrackedController.from_env(env, tracked, model=model, actor=actor)
        elif controller.actor is None:
            raise ValueError("the controller has no policy to train (its law is the integrator)")
        self.controller = controller
        self.model, self.actor = controller.model, controller.actor
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.action_dim = self.model.n_commands
        self.optimizer = torch.optim.Adam(self.actor.parameters(), lr=self.config.lr)
        self.num_episodes = self.num_timesteps = 0
        self.train_seconds = 0.0
        self.history: list[dict[str, float]] = []
        self.tensorboard_log = tensorboard_log
        self._states = torch.zeros(0, self.model.n_modal)
        self._positions = torch.zeros(0, self.model.n_commands)
        self._rng = np.random.default_rng(self.config.seed)
        self._obs = None

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """The next command of one env (SB3 signature): the controller's (:meth:`TrackedController.predict`)."""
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
        """The controller's checkpoint (:meth:`TrackedController.save`) with the training's record:
        the config, counters and history."""
        config = dataclasses.asdict(self.config)
        config["horizon"] = list(config["horizon"])
        self.controller.save(path, training={
            "config": config, "num_episodes": self.num_episodes, "num_timesteps": self.num_timesteps,
            "train_seconds": self.train_seconds, "history": self.history})

    @classmethod
    def load(cls, path: str | Path, env: Any = None) -> "LatentPolicyAgent":
        """A trained policy's checkpoint (``env`` to train further), its training record restored."""
        data = read_checkpoint(path)
        if data["training"] is None:
            raise ValueError(f"{path} holds no trained policy (an integrator's controller): "
                             "TrackedController.load reads it")
        training = data["training"]
        cfg = dict(training["config"])
        cfg["horizon"] = tuple(cfg["horizon"])
        agent = cls(env, LatentPolicyConfig(**cfg), controller=TrackedController.from_checkpoint(data))
        for key in ("num_episodes", "num_timesteps", "train_seconds", "history"):
            setattr(agent, key, training[key])
        return agent
