"""The PO4NCPA agent: Algorithm 1 of the paper, with SB3's ``predict`` interface.

Usage::

    import gymnasium as gym, ncpa_gym
    from po4ncpa_agent import PO4NCPA, PO4NCPAConfig

    agent = PO4NCPA("NCPA-StaticSI-v0", PO4NCPAConfig(warmup_episodes=200), tensorboard_log="runs/a")
    agent.learn(total_episodes=2000)
    agent.save("po4ncpa.pt")
    agent = PO4NCPA.load("po4ncpa.pt")           # predict-only without an env
    action, _ = agent.predict(obs)

The agent never hard-codes the reward: the imagined roll-outs are scored with
``env.unwrapped.reward_fn`` (a differentiable torch function of images), so any env with the same
observation layout (``{"images": (2, H, W), "prev_action": (N,)}``) and such a reward works.
"""

from __future__ import annotations

import math
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch

from .buffer import ReplayBuffer
from .config import PO4NCPAConfig, resolve_device
from .models import EnsembleDynamics, Policy, frozen, relative_loss
from .optics_model import OpticsDynamics, fit_episode, track_episode

CHECKPOINT_FORMAT = "po4ncpa-checkpoint"
CHECKPOINT_VERSION = 1

Callback = Callable[["PO4NCPA", dict[str, Any]], Any]

PRETRAINED_LAYOUT_FIELDS = ("ensemble_size", "dyn_channels", "dyn_hidden", "activation", "patch",
                            "dyn_joint_layers", "dyn_multiplicative", "dyn_gate_channels",
                            "dyn_gate_hidden")
"""The configuration fields that set the CNN ensemble's layout: a pre-trained ensemble loads
into an agent whose fields equal its file's (:meth:`PO4NCPA.load_pretrained_dynamics`)."""


def _as_list(value: Any) -> Any:
    """Tuples as lists, so that a config read back from JSON or torch compares equal."""
    return list(value) if isinstance(value, (list, tuple)) else value


def _json_like(value: Any) -> bool:
    if value is None or isinstance(value, (bool, int, float, str)):
        return True
    if isinstance(value, (list, tuple)):
        return all(_json_like(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _json_like(v) for k, v in value.items())
    return False


class PO4NCPA:
    """Model-based policy optimisation for NCPA control (Nousiainen et al., Algorithm 1).

    Parameters
    ----------
    env:
        A Gymnasium env, or an env id for ``gymnasium.make`` (``env_kwargs`` go with it), or None for
        a predict-only agent (then ``image_shape`` and ``action_dim`` are required).
    config:
        Hyper-parameters; the defaults are the paper's.
    tensorboard_log:
        Directory of the TensorBoard event files (None: no logging).
    verbose:
        0 silent, 1 progress bar and short messages.
    """

    def __init__(self, env: gym.Env | str | None = None, config: PO4NCPAConfig | None = None, *,
                 tensorboard_log: str | Path | None = None, verbose: int = 1,
                 env_kwargs: dict[str, Any] | None = None,
                 image_shape: tuple[int, int] | None = None, action_dim: int | None = None):
        self.config = cfg = config if config is not None else PO4NCPAConfig()
        if not isinstance(cfg, PO4NCPAConfig):
            raise TypeError(f"config must be a PO4NCPAConfig, got {type(cfg).__name__}")
        self.device = torch.device(resolve_device(cfg.device))
        self.tensorboard_log = None if tensorboard_log is None else str(tensorboard_log)
        self.verbose = int(verbose)
        self.env: gym.Env | None = None
        self.env_started = False
        self.env_id: str | None = None
        self.env_kwargs: dict[str, Any] = {}
        self.reward_fn: Callable[[torch.Tensor], torch.Tensor] | None = None
        self.action_low = self.action_high = None
        if env is not None:
            self.set_env(env, env_kwargs)
            assert self.image_shape is not None
        else:
            if image_shape is None or action_dim is None:
                raise ValueError("without an env, image_shape and action_dim are required")
            self.image_shape = (int(image_shape[0]), int(image_shape[1]))
            self.action_dim = int(action_dim)
        if self.action_low is None:
            self.action_low = -np.ones(self.action_dim, np.float32)
            self.action_high = np.ones(self.action_dim, np.float32)

        # ---- networks, optimisers, data, random state (Alg. 1, lines 1-2)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        size = self.image_shape[0]
        self.optics = cfg.dynamics_model == "optics"
        if self.optics:
            if (self.env is not None and cfg.optics_fit_window == 0
                    and getattr(self.env.unwrapped, "dynamic", False)):
                raise ValueError("the optics model fits one state per episode unless "
                                 "optics_fit_window >= 2; a dynamic env's screen moves within an "
                                 "episode: set optics_fit_window (e.g. --preset optics-dynamic)")
            # Built from the env's calibration; a predict-only load builds it from the checkpoint.
            self.dynamics = (None if self.env is None else OpticsDynamics.from_env(
                self.env, cfg.optics_extra_modes, iterations=cfg.optics_fit_iterations,
                zonal_iterations=cfg.optics_zonal_iterations).to(self.device))
        else:
            self.dynamics = EnsembleDynamics(size, self.action_dim, cfg.ensemble_size,
                                             cfg.dyn_channels, cfg.dyn_hidden, cfg.activation,
                                             cfg.patch, cfg.dyn_joint_layers,
                                             cfg.dyn_multiplicative, cfg.dyn_gate_channels,
                                             cfg.dyn_gate_hidden).to(self.device)
        self.policy = Policy(size, self.action_dim, cfg.policy_channels, cfg.policy_hidden,
                             cfg.activation, cfg.action_scale, cfg.patch,
                             cfg.policy_intensity_head, cfg.policy_twin_odd,
                             cfg.policy_demodulated_head).to(self.device)
        self.dynamics_optimizer = (None if self.dynamics is None else torch.optim.Adam(
            self.dynamics.parameters(), lr=cfg.lr_dynamics, weight_decay=cfg.weight_decay))
        self.policy_optimizer = torch.optim.Adam(self.policy.parameters(), lr=cfg.lr_policy,
                                                 weight_decay=cfg.weight_decay)
        latent_dim = self.dynamics.n_latent if self.optics and self.dynamics is not None else 0
        self.buffer = ReplayBuffer(self.image_shape, self.action_dim, cfg.ensemble_size,
                                   cfg.buffer_capacity, cfg.bootstrap, latent_dim)
        self.num_episodes = 0  # training episodes played (warm-up included)
        self.num_timesteps = 0
        self.schedule_total = 0  # episode count the flatten-DM schedule refers to
        self.schedule_seconds: float | None = None  # training wall time it refers to (time limit)
        self.train_seconds = 0.0  # training wall time so far, over all learn calls (resumes too)
        self._last_flatten = True  # whether the latest training episode started with a flat DM
        # the DM position (action units) at the start of the latest episode and now: what the
        # controller commanded, carried over when an episode continues the previous one
        self._dm_start = self._dm_now = np.zeros(self.action_dim, np.float32)
        # ``optics_track_weight``: the tracked state of the latest episode's last frame, which a
        # continuing episode starts from (None after a flat start)
        self._track_carry: torch.Tensor | None = None
        self.timings = {"env": 0.0, "dynamics": 0.0, "policy": 0.0, "pretrain": 0.0}
        self.history: list[dict[str, float]] = []  # one row per training episode
        # po4ncpa_agent.imitation (beyond the paper): the DAgger config and one row per round
        self.imitation: dict[str, Any] | None = None
        # beyond the paper: where the CNN ensemble was pre-trained in simulation (its file, env
        # and Adam steps), set by load_pretrained_dynamics
        self.pretrained_dynamics: dict[str, Any] | None = None
        self._writer = None
        self._flatten_option_ok: bool | None = None

    # =============================================================================== environment
    def set_env(self, env: gym.Env | str, env_kwargs: dict[str, Any] | None = None) -> None:
        """Attach (or replace) the training env; its spaces must match the networks."""
        if isinstance(env, str):
            self.env_id, self.env_kwargs = env, dict(env_kwargs or {})
            env = gym.make(env, **self.env_kwargs)
        else:
            spec = getattr(env, "spec", None)
            self.env_id = spec.id if spec is not None else None
            kw = dict(spec.kwargs) if spec is not None and spec.kwargs else {}
            if spec is not None and spec.max_episode_steps is not None:
                kw["max_episode_steps"] = spec.max_episode_steps
            self.env_kwargs = {k: v for k, v in kw.items() if _json_like(v)}
        obs_space = env.observation_space
        if not (isinstance(obs_space, gym.spaces.Dict) and "images" in obs_space.spaces
                and "prev_action" in obs_space.spaces):
            raise ValueError("PO4NCPA needs a Dict observation space with 'images' (2, H, W) and "
                             f"'prev_action' (N,); got {obs_space}")
        img = obs_space["images"].shape
        if len(img) != 3 or img[0] != 2 or img[1] != img[2]:
            raise ValueError(f"'images' must be (2, H, H), got {img}")
        n = int(np.prod(env.action_space.shape))
        if obs_space["prev_action"].shape != (n,):
            raise ValueError("'prev_action' must have the action's shape")
        if getattr(self, "image_shape", None) is not None and hasattr(self, "policy"):
            if tuple(img[1:]) != self.image_shape or n != self.action_dim:
                raise ValueError(f"env spaces {(img, n)} do not match the agent "
                                 f"{(self.image_shape, self.action_dim)}")
        reward_fn = getattr(env.unwrapped, "reward_fn", None)
        if reward_fn is None or not callable(reward_fn):
            raise ValueError("the env must expose a differentiable `env.unwrapped.reward_fn(images)`")
        self.env = env
        self.env_started = False  # a fresh env has no episode to continue: its first reset is flat
        self.reward_fn = reward_fn
        self.image_shape = (int(img[1]), int(img[2]))
        self.action_dim = n
        self.action_low = np.asarray(env.action_space.low, np.float32).reshape(n)
        self.action_high = np.asarray(env.action_space.high, np.float32).reshape(n)

    def _episode_seed(self, episode: int) -> int:
        return int(np.random.SeedSequence([self.config.seed, 7919, episode]).generate_state(1)[0])

    def _flatten_dm_now(self) -> bool:
        """The paper's schedule: flatten at reset for the first part of training, then continue.

        The part is ``flatten_dm_fraction`` of the episodes (``schedule_total``) and, when
        training runs under a time limit, also of the training wall time (``schedule_seconds``):
        the switch comes at whichever is reached first.
        """
        frac = self.config.flatten_dm_fraction
        if self.num_episodes >= frac * max(self.schedule_total, 1):
            return False
        return self.schedule_seconds is None or self.train_seconds < frac * self.schedule_seconds

    def _reset_env(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        assert self.env is not None
        seed = self._episode_seed(self.num_episodes)
        self._last_flatten = True
        if self._flatten_dm_now() or self._flatten_option_ok is False or not self.env_started:
            # (a resumed run in the continuing phase: the env's screen and DM are not in the
            # checkpoint, so its first episode starts flat)
            self.env_started = True
            return self.env.reset(seed=seed)
        try:
            out = self.env.reset(seed=seed, options={"flatten_dm": False})
            self._flatten_option_ok = True
            self._last_flatten = False
            return out
        except (TypeError, ValueError, KeyError) as exc:
            # A static env always starts flat; the default schedule is then moot, so only a
            # fraction the user chose is worth a warning.
            default = PO4NCPAConfig.__dataclass_fields__["flatten_dm_fraction"].default
            if self.config.flatten_dm_fraction != default:
                warnings.warn(f"flatten_dm_fraction={self.config.flatten_dm_fraction} asks for "
                              f"continuing episodes, but the env does not accept "
                              f"reset(options={{'flatten_dm': False}}) ({exc}); every episode "
                              "starts with a flat DM", stacklevel=2)
            self._flatten_option_ok = False
            return self.env.reset(seed=seed)

    # =============================================================================== acting
    def _as_batch(self, observation: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor, bool]:
        images = np.asarray(observation["images"], dtype=np.float32)
        prev = np.asarray(observation["prev_action"], dtype=np.float32)
        single = images.ndim == 3
        if single:
            images, prev = images[None], prev[None]
        if images.ndim != 4 or images.shape[1:] != (2, *self.image_shape):
            raise ValueError(f"observation['images'] must be (2, H, W) or (B, 2, H, W) with "
                             f"H, W = {self.image_shape}; got {images.shape}")
        return (torch.from_numpy(images).to(self.device),
                torch.from_numpy(prev.reshape(len(images), self.action_dim)).to(self.device), single)

    def predict(self, observation: dict[str, Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        """SB3-style: the action (N,) for one observation dict, (B, N) for a batched one.

        The PO4NCPA policy is deterministic, so ``deterministic`` has no effect; ``state`` is
        returned unchanged (the policy keeps no recurrent state: a_{t-1} is in the observation).
        """
        images, prev, single = self._as_batch(observation)
        with torch.inference_mode():
            action = self.policy(images, prev)
        action = np.clip(action.cpu().numpy(), self.action_low, self.action_high)
        return (action[0] if single else action), state

    def __call__(self, observation: dict[str, Any]) -> np.ndarray:
        return self.predict(observation)[0]

    # =============================================================================== Algorithm 1
    def learn(self, total_episodes: int, callback: Callback | None = None,
              progress_bar: bool | None = None, eval_env: gym.Env | None = None,
              checkpoint_path: str | Path | None = None,
              reset_num_episodes: bool = False,
              schedule_episodes: int | None = None,
              time_limit: float | None = None) -> "PO4NCPA":
        """Run ``total_episodes`` more training episodes of Algorithm 1.

        Per episode: (1) play one episode in the env (random Gaussian commands during the warm-up,
        the policy afterwards) and append it to D; (2) ``dynamics_iterations`` Adam steps on the
        relative loss (eq. 11); (3) ``policy_iterations`` Adam steps on the model reward of
        imagined roll-outs of random horizon H (eq. 13). ``callback(agent, stats)`` runs after
        every episode; returning False stops training. ``checkpoint_path`` is written every
        ``config.checkpoint_every`` episodes and at the end. ``schedule_episodes`` is the total
        episode count that ``config.flatten_dm_fraction`` refers to (default: the largest target
        of any learn call so far; pass it when training in several chunks). ``time_limit``
        (seconds) stops this call after that much training wall time; the flatten-DM schedule
        then also switches at ``flatten_dm_fraction`` of the total training time (the time
        already trained, kept in checkpoints, plus this limit), if that comes before the episode
        fraction.
        """
        if self.env is None or self.reward_fn is None:
            raise RuntimeError("learn() needs an env: pass one to PO4NCPA(...) or call set_env()")
        if total_episodes < 0:
            raise ValueError("total_episodes must be >= 0")
        if time_limit is not None and not time_limit > 0:
            raise ValueError("time_limit must be > 0 seconds")
        cfg = self.config
        if cfg.num_threads is not None:  # applied when training, not when loading for inference
            torch.set_num_threads(cfg.num_threads)
        if reset_num_episodes:
            self.num_episodes = 0
        target = self.num_episodes + int(total_episodes)
        self.schedule_total = (int(schedule_episodes) if schedule_episodes is not None
                               else max(self.schedule_total, target))
        if time_limit is not None:
            self.schedule_seconds = self.train_seconds + float(time_limit)
        call_start = self.train_seconds
        writer = self._get_writer()
        show_bar = self.verbose > 0 if progress_bar is None else progress_bar
        bar = None
        if show_bar:
            from tqdm.auto import tqdm
            bar = tqdm(total=int(total_episodes), desc="PO4NCPA", unit="ep", dynamic_ncols=True,
                       disable=None)  # None: no bar when stderr is not a terminal (a log)

        if cfg.pretrain_episodes and self.num_episodes == 0 and len(self.buffer) == 0:
            t0 = time.perf_counter()
            self.pretrain_dynamics(cfg.pretrain_episodes)
            self.timings["pretrain"] = self.timings.get("pretrain", 0.0) + time.perf_counter() - t0
        try:
            while self.num_episodes < target:
                if time_limit is not None and self.train_seconds - call_start >= time_limit:
                    break
                t_episode = time.perf_counter()
                warmup = self.num_episodes < cfg.warmup_episodes

                # ---- 1. run the policy (or random commands) for one episode, append to D
                t0 = time.perf_counter()
                ep = self._run_episode(random_actions=warmup)
                t_env = time.perf_counter() - t0

                dyn_loss = pol_loss = horizon = float("nan")
                t_dyn = t_pol = 0.0
                if self.optics:  # the optics model's state of the new episode (phase diversity)
                    t0 = time.perf_counter()
                    self.fit_episode_states(ep["steps"], self._dm_start,
                                            continues=not self._last_flatten)
                    t_dyn += time.perf_counter() - t0
                if not warmup or cfg.train_during_warmup:
                    if self.num_episodes == cfg.warmup_episodes and cfg.dynamics_pretrain_iterations:
                        t0 = time.perf_counter()
                        self.train_dynamics(cfg.dynamics_pretrain_iterations)
                        t_dyn += time.perf_counter() - t0
                    # ---- 2. fit the dynamics ensemble (relative loss, eq. 11)
                    t0 = time.perf_counter()
                    dyn_loss = self.train_dynamics(cfg.dynamics_iterations)
                    t_dyn += time.perf_counter() - t0
                    # ---- 3. improve the policy through the model (eq. 13)
                    t0 = time.perf_counter()
                    pol_loss, horizon = self.train_policy(cfg.policy_iterations)
                    t_pol = time.perf_counter() - t0

                self.timings["env"] += t_env
                self.timings["dynamics"] += t_dyn
                self.timings["policy"] += t_pol
                self.num_episodes += 1
                self.num_timesteps += ep["steps"]
                stats = {"episode": self.num_episodes, "warmup": float(warmup),
                         "flatten_dm": float(self._last_flatten),
                         "train_seconds": self.train_seconds + time.perf_counter() - t_episode, **ep,
                         "dynamics_loss": dyn_loss, "policy_loss": pol_loss, "horizon": horizon,
                         "time_env": t_env, "time_dynamics": t_dyn, "time_policy": t_pol}

                # ---- bookkeeping: evaluation, logging, checkpoints, callback
                if eval_env is not None and cfg.eval_every and self.num_episodes % cfg.eval_every == 0:
                    ev = self.evaluate(eval_env, cfg.eval_episodes)
                    stats["eval_strehl_last"] = ev.strehl_mean
                    stats["eval_episode_reward"] = ev.return_mean
                self.history.append({k: float(v) for k, v in stats.items()})
                if writer is not None and self.num_episodes % cfg.log_every == 0:
                    self._log(writer, stats)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(R=f"{ep['episode_reward']:.3f}",
                                    SR=f"{ep['strehl_last']:.4f}", refresh=False)
                # the training wall time counts evaluation and checkpoints too (the time limit's)
                self.train_seconds += time.perf_counter() - t_episode
                if (checkpoint_path is not None and cfg.checkpoint_every
                        and self.num_episodes % cfg.checkpoint_every == 0):
                    self.save(checkpoint_path)
                if callback is not None and callback(self, stats) is False:
                    break
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                writer.flush()
        if checkpoint_path is not None:
            self.save(checkpoint_path)
        return self

    def _run_episode(self, random_actions: bool) -> dict[str, float]:
        """Play one episode and store it in the replay buffer."""
        assert self.env is not None
        cfg = self.config
        obs, info = self._reset_env()
        if self._last_flatten:
            self._dm_now = np.zeros(self.action_dim, np.float32)
        self._dm_start = self._dm_now.copy()
        first_images = np.asarray(obs["images"], np.float32).copy()
        frames, prevs, acts = [], [], []
        total, steps, strehls = 0.0, 0, []
        limit = 100_000 if self.env.spec is None or self.env.spec.max_episode_steps is None \
            else self.env.spec.max_episode_steps
        while True:
            if random_actions:
                action = self.rng.normal(0.0, cfg.warmup_action_std, self.action_dim)
            else:
                action = self.predict(obs)[0]
                if cfg.exploration_std > 0:
                    action = action + self.rng.normal(0.0, cfg.exploration_std, self.action_dim)
            action = np.clip(action, self.action_low, self.action_high).astype(np.float32)
            prevs.append(np.asarray(obs["prev_action"], np.float32))
            acts.append(action)
            self._dm_now = np.clip(self._dm_now + action, -1.0, 1.0)
            obs, reward, terminated, truncated, info = self.env.step(action)
            frames.append(np.asarray(obs["images"][0], np.float32))
            total += float(reward)
            steps += 1
            if "strehl" in info:
                strehls.append(float(info["strehl"]))
            light = info.get("coronagraphic_light")
            if terminated or truncated or steps >= limit:
                break
        self.buffer.add_episode(first_images, np.stack(frames), np.stack(prevs), np.stack(acts),
                                self.rng)
        out = {"episode_reward": total, "steps": steps,
               "strehl_last": strehls[-1] if strehls else float("nan"),
               "strehl_mean": float(np.mean(strehls)) if strehls else float("nan")}
        if light is not None:  # coronagraphic envs: the paper's metric, last step
            out["coronagraphic_light_last"] = float(light)
        return out

    def load_pretrained_dynamics(self, path: str | Path) -> int:
        """Beyond the paper ("pre-trained in simulation", which the paper's conclusion proposes):
        start Algorithm 1 from a CNN ensemble trained offline on recorded transitions of the same
        env, the file that ``python -m benchmarks.research.ensemble_scale --checkpoint PATH``
        writes (``{"config", "env", "steps", "dynamics", "optimizer"}``). The ensemble's weights
        and its Adam state are loaded (the learning rate stays this agent's ``lr_dynamics``); the
        file's layout fields and env must equal this agent's. Returns the pre-training's Adam
        steps; the file, env and steps are kept in the agent's checkpoints."""
        if self.optics or self.dynamics is None:
            raise ValueError("load_pretrained_dynamics loads a CNN ensemble; this agent's "
                             f"dynamics_model is {self.config.dynamics_model!r}")
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such pre-trained dynamics file")
        data = torch.load(path, map_location=self.device, weights_only=True)
        need = {"config", "env", "steps", "dynamics", "optimizer"}
        if not isinstance(data, dict) or not need <= set(data):
            raise ValueError(f"{path}: not a pre-trained dynamics file (it needs the keys "
                             f"{sorted(need)}; benchmarks.research.ensemble_scale writes it)")
        ours = self.config.to_dict()
        differ = [f"{k}: file {data['config'].get(k)!r}, agent {ours[k]!r}"
                  for k in PRETRAINED_LAYOUT_FIELDS
                  if _as_list(data["config"].get(k)) != _as_list(ours[k])]
        if differ:
            raise ValueError(f"{path}: the pre-trained ensemble's layout differs from this "
                             "agent's (set the agent's to the file's): " + "; ".join(differ))
        if self.env_id is not None and data["env"] != self.env_id:
            raise ValueError(f"{path}: pre-trained on {data['env']}, not on this agent's "
                             f"{self.env_id}")
        self.dynamics.load_state_dict(data["dynamics"])
        self.dynamics_optimizer.load_state_dict(data["optimizer"])
        for group in self.dynamics_optimizer.param_groups:
            group["lr"] = self.config.lr_dynamics
        self.pretrained_dynamics = {"path": str(path), "env": data["env"],
                                    "steps": int(data["steps"])}
        return int(data["steps"])

    def pretrain_dynamics(self, episodes: int, batch: int = 64) -> float:
        """Beyond the paper: record ``episodes`` random-command episodes (Gaussian, std
        ``warmup_action_std``) with the native vector env of the agent's env id, store them in D
        (they are not counted as training episodes) and fit the model: the optics model's state
        fits, then ``dynamics_pretrain_iterations`` dynamics steps. Returns the last loss."""
        if self.env_id is None:
            raise RuntimeError("pre-training records with gymnasium.make_vec: the agent needs an env id")
        if episodes < 1:
            raise ValueError("episodes must be >= 1")
        cfg = self.config
        steps = self.env.spec.max_episode_steps if self.env.spec is not None else None
        kwargs = {k: v for k, v in self.env_kwargs.items() if k != "max_episode_steps"}
        envs = gym.make_vec(self.env_id, num_envs=min(batch, episodes),
                            max_episode_steps=steps or 20, **kwargs)
        n, t = envs.num_envs, steps or 20
        seeds = np.random.SeedSequence([cfg.seed, 4409]).generate_state(-(-episodes // n) * n)
        done = 0
        while done < episodes:
            obs, _ = envs.reset(seed=[int(s) for s in seeds[done: done + n]])
            first = obs["images"].copy()
            frames, prevs, acts = [], [], []
            for _ in range(t):
                action = np.clip(self.rng.normal(0.0, cfg.warmup_action_std, (n, self.action_dim)),
                                 self.action_low, self.action_high).astype(np.float32)
                prevs.append(obs["prev_action"].copy())
                acts.append(action)
                obs, *_ = envs.step(action)
                frames.append(obs["images"][:, 0].copy())
            for i in range(min(n, episodes - done)):
                self.buffer.add_episode(first[i], np.stack([f[i] for f in frames]),
                                        np.stack([p[i] for p in prevs]),
                                        np.stack([a[i] for a in acts]), self.rng)
                if self.optics:
                    self.fit_episode_states(t)
            done += n
        envs.close()
        return self.train_dynamics(cfg.dynamics_pretrain_iterations)

    def fit_episode_states(self, steps: int, start: np.ndarray | None = None,
                           continues: bool = False) -> None:
        """Fit the optics model's state to the newest episode's frames (o_0..o_J, J + 1 =
        ``optics_fit_frames``, or windows of ``optics_fit_window`` frames, or tracked frame by
        frame with ``optics_track_weight``), each at its known DM position from ``start``
        (default flat), and store every transition's latent z_t and DM position d_t (action
        units, clipped as the env clips its DM). ``continues``: the episode continues the
        previous one (its o_0 is that one's last frame), whose tracked state it then starts from."""
        assert isinstance(self.dynamics, OpticsDynamics)
        buf = self.buffer
        idx = np.arange(len(buf) - steps, len(buf))
        frame_ids = buf.index.data[idx]
        frames = np.concatenate([buf.frames.data[frame_ids[:1, 1]], buf.frames.data[frame_ids[:, 2]]])
        actions = torch.from_numpy(buf.action.data[idx]).to(self.device)
        start_t = None if start is None else torch.from_numpy(start).to(self.device)
        frames_t, cfg = torch.from_numpy(frames).to(self.device), self.config
        if cfg.optics_track_weight:
            latent, position, self._track_carry = track_episode(
                self.dynamics, frames_t, actions, cfg.optics_track_weight,
                cfg.optics_track_frames, cfg.optics_fit_window, cfg.optics_track_iterations,
                start_t, self._track_carry if continues else None)
        else:
            latent, position = fit_episode(self.dynamics, frames_t, actions,
                                           cfg.optics_fit_frames, start_t, cfg.optics_fit_window)
        buf.set_latent(idx, latent.cpu().numpy(), position.cpu().numpy())

    def train_dynamics(self, iterations: int) -> float:
        """``iterations`` Adam steps of every member on its bootstrap-weighted relative loss
        (optics model: of the calibration on the prediction error from the stored states)."""
        cfg = self.config
        losses = []
        if self.optics:
            return self._refine_optics(iterations)
        self.dynamics.train()
        for _ in range(iterations):
            batch = self.buffer.transitions(self.buffer.sample(cfg.batch_size, self.rng), self.device)
            pred = self.dynamics(batch["images"], batch["prev_action"], batch["action"])
            per_member = relative_loss(pred, batch["next_image"], cfg.relative_loss_eps,
                                       batch["weights"] if cfg.bootstrap else None)
            loss = per_member.sum()  # members are independent: each gets its own gradient
            self.dynamics_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip_dynamics is not None:
                torch.nn.utils.clip_grad_norm_(self.dynamics.parameters(), cfg.grad_clip_dynamics)
            self.dynamics_optimizer.step()
            losses.append(float(per_member.detach().mean()))
        return float(np.mean(losses)) if losses else float("nan")

    def _refine_optics(self, iterations: int) -> float:
        """Adam steps on the optics model's calibration: the observation error of o_t and
        o_{t+1} rendered from the stored states z_t and z_t + (d_{t+1} - d_t)."""
        assert isinstance(self.dynamics, OpticsDynamics)
        losses = []
        for _ in range(iterations):
            idx = self.buffer.sample(self.config.batch_size, self.rng)
            batch = self.buffer.transitions(idx, self.device)
            z, d = self.buffer.model_states(idx, self.device)
            step = torch.clamp(d + batch["action"], -1.0, 1.0) - d
            frames = torch.stack([batch["images"][:, 0], batch["next_image"]], dim=1)
            loss = self.dynamics.refine_loss(z, frames, torch.stack([torch.zeros_like(step), step], 1))
            self.dynamics_optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.dynamics_optimizer.step()
            losses.append(float(loss.detach()))
        return float(np.mean(losses)) if losses else float("nan")

    def _imagine_optics(self, images: torch.Tensor, prev_action: torch.Tensor, z: torch.Tensor,
                        position: torch.Tensor, horizon: int) -> torch.Tensor:
        """Imagined return with the optics model: the latent moves by the clipped DM step
        (``optics_clip_leak``: the gradient through a saturated mode)."""
        assert self.reward_fn is not None and isinstance(self.dynamics, OpticsDynamics)
        o_t, o_prev, a_prev = images[:, 0], images[:, 1], prev_action
        ret = torch.zeros(images.shape[0], device=images.device)
        leak = self.config.optics_clip_leak
        for _ in range(horizon):
            action = self.policy(torch.stack([o_t, o_prev], dim=1), a_prev)
            raw = position + action
            new_position = torch.clamp(raw, -1.0, 1.0)
            if leak:  # same value; gradient ``leak`` instead of 0 through a saturated mode
                excess = raw - new_position
                new_position = new_position + leak * (excess - excess.detach())
            z = z + self.dynamics.pad(new_position - position)
            pred = self.dynamics.render(z)
            ret = ret + self.reward_fn(pred) - self._effort(action)
            o_prev, o_t, a_prev, position = o_t, pred, action, new_position
        return ret

    def imagine(self, images: torch.Tensor, prev_action: torch.Tensor, horizon: int,
                latent: torch.Tensor | None = None, position: torch.Tensor | None = None
                ) -> torch.Tensor:
        """Model return of an imagined roll-out: sum over t of the ensemble-mean model reward.
        (The optics model starts from the stored states ``latent`` and DM ``position`` of the
        start states, ``ReplayBuffer.model_states``.)

        s_1 = (images, prev_action); a_t = pi(s_t); the members predict o_{t+1}^i; R_t is the mean
        of ``reward_fn(o_{t+1}^i)`` over members (minus the optional ``disagreement_penalty`` and
        ``action_penalty`` terms); s_{t+1} = (mean_i o_{t+1}^i, o_t, a_t).
        Returns the per-start-state return (B,), differentiable w.r.t. the policy.
        """
        assert self.reward_fn is not None
        if self.optics:
            if latent is None or position is None:
                raise ValueError("the optics model imagines from stored states: pass latent and "
                                 "position (ReplayBuffer.model_states)")
            return self._imagine_optics(images, prev_action, latent, position, horizon)
        o_t, o_prev, a_prev = images[:, 0], images[:, 1], prev_action
        ret = torch.zeros(images.shape[0], device=images.device)
        if self.config.rollout == "member":
            return self._imagine_members(o_t, o_prev, a_prev, horizon)
        if self.config.rollout == "split":
            return self._imagine_split(o_t, o_prev, a_prev, horizon)
        for _ in range(horizon):
            state_images = torch.stack([o_t, o_prev], dim=1)
            action = self.policy(state_images, a_prev)
            pred = self.dynamics(state_images, a_prev, action)  # (B, E, H, W)
            ret = ret + self._model_reward(pred) - self._effort(action)
            o_prev, o_t, a_prev = o_t, pred.mean(dim=1), action
        return ret

    def _model_reward(self, pred: torch.Tensor) -> torch.Tensor:
        """Imagined reward (B,) of the members' predictions (B, E, H, W): the members' mean env
        reward, minus ``disagreement_penalty`` times the summed per-pixel member variance."""
        assert self.reward_fn is not None
        reward = self.reward_fn(pred).mean(dim=1)
        lam = self.config.disagreement_penalty
        if lam > 0 and pred.shape[1] > 1:
            reward = reward - lam * pred.var(dim=1, unbiased=False).sum(dim=(-2, -1))
        return reward

    def _effort(self, action: torch.Tensor) -> torch.Tensor:
        """L1 control-effort penalty (B,) of actions (B, N) or (B, E, N) (mean over members)."""
        c = self.config.action_penalty
        if c == 0:
            return torch.zeros(action.shape[0], device=action.device)
        effort = action.abs().sum(dim=-1)
        return c * (effort.mean(dim=1) if effort.dim() == 2 else effort)

    def _imagine_members(self, o_t: torch.Tensor, o_prev: torch.Tensor, a_prev: torch.Tensor,
                         horizon: int) -> torch.Tensor:
        """``rollout="member"``: member i continues from its own prediction o_{t+1}^i."""
        assert self.reward_fn is not None
        B, E = o_t.shape[0], self.dynamics.n_members
        ret = torch.zeros(B, device=o_t.device)
        for t in range(horizon):
            if t == 0:  # shared start state
                state_images = torch.stack([o_t, o_prev], dim=1)
                action = self.policy(state_images, a_prev)
                pred = self.dynamics(state_images, a_prev, action)  # (B, E, H, W)
                action = action.unsqueeze(1).expand(B, E, -1)
            else:
                state_images = torch.stack([o_t, o_prev], dim=2)  # (B, E, 2, H, W)
                action = self.policy(state_images.flatten(0, 1), a_prev.flatten(0, 1))
                action = action.reshape(B, E, -1)
                pred = self.dynamics(state_images, a_prev, action)
            ret = ret + self._model_reward(pred) - self._effort(action)
            o_prev = o_t if t > 0 else o_t.unsqueeze(1).expand_as(pred)
            o_t, a_prev = pred, action
        return ret

    def _imagine_split(self, o_t: torch.Tensor, o_prev: torch.Tensor, a_prev: torch.Tensor,
                       horizon: int) -> torch.Tensor:
        """``rollout="split"``: every start state is imagined by one member (round robin), so a
        roll-out costs one member's forward and backward instead of the whole ensemble's."""
        assert self.reward_fn is not None
        B, E = o_t.shape[0], self.dynamics.n_members
        rows = -(-B // E)
        wrap = torch.arange(rows * E, device=o_t.device) % B  # pads the last row by wrapping

        def per_member(x: torch.Tensor) -> torch.Tensor:
            return x[wrap].reshape(rows, E, *x.shape[1:])

        o_t, o_prev, a_prev = per_member(o_t), per_member(o_prev), per_member(a_prev)
        ret = torch.zeros(rows, E, device=o_t.device)
        for _ in range(horizon):
            state_images = torch.stack([o_t, o_prev], dim=2)  # (rows, E, 2, H, W)
            action = self.policy(state_images.flatten(0, 1), a_prev.flatten(0, 1))
            action = action.reshape(rows, E, -1)
            pred = self.dynamics(state_images, a_prev, action)  # (rows, E, H, W)
            ret = ret + self.reward_fn(pred) - self.config.action_penalty * action.abs().sum(-1)
            o_prev, o_t, a_prev = o_t, pred, action
        return ret.flatten()[:B]

    def train_policy(self, iterations: int) -> tuple[float, float]:
        """``iterations`` Adam steps of the policy on the model return (eq. 13)."""
        cfg = self.config
        losses, horizons = [], []
        with frozen(self.dynamics):
            for _ in range(iterations):
                idx = self.buffer.sample(cfg.batch_size, self.rng, cfg.policy_start_recent)
                images, prev = self.buffer.states(idx, self.device)
                horizon = int(self.rng.integers(cfg.horizon_min, cfg.horizon_max + 1))
                states = self.buffer.model_states(idx, self.device) if self.optics else (None, None)
                loss = -self.imagine(images, prev, horizon, *states).mean()
                self.policy_optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip_policy is not None:
                    torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip_policy)
                self.policy_optimizer.step()
                losses.append(float(loss.detach()) / horizon)  # per imagined step
                horizons.append(horizon)
        if not losses:
            return float("nan"), float("nan")
        return float(np.mean(losses)), float(np.mean(horizons))

    # =============================================================================== evaluation
    def evaluate(self, env: gym.Env | str, episodes: int = 10, seed: int = 1_000_000):
        """The policy under the static protocol of :func:`ncpa_gym.evaluation.evaluate`:
        ``episodes`` episodes of the env's time limit, reset with seeds ``seed + i``. Returns the
        :class:`~ncpa_gym.evaluation.EvaluationResult`; its ``strehl_mean`` is the mean last-step
        Strehl, its ``return_mean`` the mean episode reward. An env id is made with
        ``gymnasium.make`` and closed afterwards."""
        from ncpa_gym.evaluation import evaluate

        own = isinstance(env, str)
        if own:
            env = gym.make(env)
        try:
            return evaluate(self, env, protocol="static", n_episodes=episodes, seed=seed, progress=False,
                            agent_name="po4ncpa")
        finally:
            if own:
                env.close()

    # =============================================================================== logging
    def _get_writer(self):
        if self.tensorboard_log is None:
            return None
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(self.tensorboard_log)
            self._writer.add_text("hparams", self.config.describe(), self.num_episodes)
            if self.env_id is not None:
                self._writer.add_text("env", f"{self.env_id} {self.env_kwargs}", self.num_episodes)
        return self._writer

    def _log(self, writer, s: dict[str, float]) -> None:
        step = self.num_episodes
        writer.add_scalar("train/episode_reward", s["episode_reward"], step)
        writer.add_scalar("train/strehl_last", s["strehl_last"], step)
        writer.add_scalar("train/strehl_mean", s["strehl_mean"], step)
        if "coronagraphic_light_last" in s:
            writer.add_scalar("train/coronagraphic_light_last", s["coronagraphic_light_last"], step)
        writer.add_scalar("train/warmup", s["warmup"], step)
        writer.add_scalar("train/timesteps", self.num_timesteps, step)
        if not math.isnan(s["dynamics_loss"]):
            writer.add_scalar("losses/dynamics", s["dynamics_loss"], step)
        if not math.isnan(s["policy_loss"]):
            writer.add_scalar("losses/policy", s["policy_loss"], step)
            writer.add_scalar("train/horizon", s["horizon"], step)
        writer.add_scalar("time/env_s", s["time_env"], step)
        writer.add_scalar("time/dynamics_s", s["time_dynamics"], step)
        writer.add_scalar("time/policy_s", s["time_policy"], step)
        if "eval_strehl_last" in s:
            writer.add_scalar("eval/strehl_last", s["eval_strehl_last"], step)
            writer.add_scalar("eval/episode_reward", s["eval_episode_reward"], step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    # =============================================================================== persistence
    def save(self, path: str | Path, include_replay: bool = True,
             include_optimizers: bool = True, include_dynamics: bool = True,
             half_precision: bool = False) -> Path:
        """Write a checkpoint.

        The default holds everything needed to resume training exactly (networks, optimisers,
        replay data, config, counters, RNG states). ``include_replay=False``,
        ``include_optimizers=False`` (and optionally ``half_precision=True``) give a small file for
        inference and comparisons; it still loads with :meth:`load`.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)

        def sd(module: torch.nn.Module) -> dict[str, torch.Tensor]:
            out = {k: v.detach().cpu() for k, v in module.state_dict().items()}
            if half_precision:
                out = {k: v.half() if v.is_floating_point() else v for k, v in out.items()}
            return out

        data: dict[str, Any] = {
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "config": self.config.to_dict(),
            "image_shape": list(self.image_shape), "action_dim": self.action_dim,
            "action_low": torch.from_numpy(self.action_low.copy()),
            "action_high": torch.from_numpy(self.action_high.copy()),
            "env_id": self.env_id, "env_kwargs": self.env_kwargs,
            "policy": sd(self.policy),
            "dynamics": sd(self.dynamics) if include_dynamics and self.dynamics is not None else None,
            "dynamics_meta": (self.dynamics.meta
                              if isinstance(self.dynamics, OpticsDynamics) else None),
            "counters": {"num_episodes": self.num_episodes, "num_timesteps": self.num_timesteps,
                         "schedule_total": self.schedule_total,
                         "schedule_seconds": self.schedule_seconds,
                         "train_seconds": self.train_seconds,
                         "flatten_option_ok": self._flatten_option_ok},
            "timings": dict(self.timings),
            "history": {k: [row.get(k, float("nan")) for row in self.history]
                        for k in dict.fromkeys(k for row in self.history for k in row)},
            "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state()},
            "optimizers": None, "buffer": None, "imitation": self.imitation,
            "pretrained_dynamics": self.pretrained_dynamics,
        }
        if include_optimizers:
            data["optimizers"] = {"dynamics": self.dynamics_optimizer.state_dict(),
                                  "policy": self.policy_optimizer.state_dict()}
        if include_replay:
            data["buffer"] = self.buffer.state_dict()
        tmp = path.with_name(path.name + ".tmp")
        torch.save(data, tmp)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path, env: gym.Env | str | None = None, *,
             device: str | None = None, tensorboard_log: str | Path | None = None,
             verbose: int = 1, config_overrides: dict[str, Any] | None = None) -> "PO4NCPA":
        """Load a checkpoint written by :meth:`save`.

        Without ``env`` the agent can ``predict`` but not ``learn`` (``set_env`` attaches one;
        the checkpoint's ``env_id``/``env_kwargs`` say which env it was trained on).
        """
        data = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{path} is not a PO4NCPA checkpoint")
        if data.get("version", 0) > CHECKPOINT_VERSION:
            raise ValueError(f"{path}: checkpoint version {data['version']} is newer than this code")
        cfg = PO4NCPAConfig.from_dict(data["config"])
        if device is not None:
            cfg = cfg.replace(device=device)
        if config_overrides:
            cfg = cfg.replace(**config_overrides)
        if isinstance(env, str):
            env_arg: gym.Env | str | None = env
            env_kwargs = data["env_kwargs"] if env == data.get("env_id") else None
        else:
            env_arg, env_kwargs = env, None
        agent = cls(env_arg, cfg, tensorboard_log=tensorboard_log, verbose=verbose,
                    env_kwargs=env_kwargs, image_shape=tuple(data["image_shape"]),
                    action_dim=data["action_dim"])
        if env is None:
            agent.env_id, agent.env_kwargs = data.get("env_id"), dict(data.get("env_kwargs") or {})
            agent.action_low = data["action_low"].numpy().astype(np.float32)
            agent.action_high = data["action_high"].numpy().astype(np.float32)

        def fp32(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
            return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}

        policy_state = fp32(data["policy"])
        # checkpoints from before the probe existed hold none: theirs is zero, the paper's policy
        policy_state.setdefault("probe", torch.zeros(agent.action_dim))
        policy_state.setdefault("gain", torch.ones(()))  # nor a loop gain: theirs is one
        policy_state.setdefault("probe_light", torch.zeros(()))  # nor a scaled probe
        agent.policy.load_state_dict(policy_state)
        if data["dynamics"] is not None:
            state = fp32(data["dynamics"])
            if agent.optics and agent.dynamics is None:
                agent.dynamics = OpticsDynamics.from_state_dict(
                    state, **data["dynamics_meta"],
                    iterations=cfg.optics_fit_iterations,
                    zonal_iterations=cfg.optics_zonal_iterations).to(agent.device)
                agent.dynamics_optimizer = torch.optim.Adam(
                    agent.dynamics.parameters(), lr=cfg.lr_dynamics, weight_decay=cfg.weight_decay)
            agent.dynamics.load_state_dict(state)
        if data["optimizers"] is not None:
            agent.dynamics_optimizer.load_state_dict(data["optimizers"]["dynamics"])
            agent.policy_optimizer.load_state_dict(data["optimizers"]["policy"])
        if data["buffer"] is not None:
            agent.buffer = ReplayBuffer.from_state_dict(data["buffer"])
        c = data["counters"]
        agent.num_episodes, agent.num_timesteps = int(c["num_episodes"]), int(c["num_timesteps"])
        agent.schedule_total = int(c["schedule_total"])
        agent.schedule_seconds = (None if c.get("schedule_seconds") is None
                                  else float(c["schedule_seconds"]))
        agent.train_seconds = float(c.get("train_seconds", 0.0))
        agent._flatten_option_ok = c.get("flatten_option_ok")
        agent.timings = {k: float(v) for k, v in data.get("timings", {}).items()} or agent.timings
        hist = data.get("history") or {}
        if hist:
            keys = list(hist)
            agent.history = [dict(zip(keys, vals)) for vals in zip(*(hist[k] for k in keys))]
        agent.imitation = data.get("imitation")
        agent.pretrained_dynamics = data.get("pretrained_dynamics")
        agent.rng.bit_generator.state = data["rng"]["numpy"]
        torch.set_rng_state(data["rng"]["torch"])
        return agent
