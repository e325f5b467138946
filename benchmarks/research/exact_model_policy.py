"""The policy half of PO4NCPA with a perfect model: back-propagate through the exact optics.

    python -m benchmarks.research.exact_model_policy --preset paper --set lr_policy=1e-3 --steps 6000

PO4NCPA trains its policy by back-propagating the reward through a *learned* dynamics ensemble.
This script replaces the ensemble by a differentiable torch copy of the env's optics (same
pupil, DM modes, Fourier matrices, coronagraph and observation transform; checked against the
env in the tests) and keeps everything else of the policy update: the same policy network,
Adam, gradient clipping, batch, horizons H in [horizon_min, horizon_max] and effort penalty of the
config, start states from live closed-loop episodes of the current policy. What it reaches, and
how fast, is what the policy optimisation can do when the model is right, so it separates the
two halves of the method: a gap between this and the full agent is the model's.

Static, noiseless envs only (the screen is frozen within an episode and the noise is not
differentiable). The cube root of the observation is ``sign(x) (|x| + 1e-9)^(1/3)`` here, which
keeps its gradient finite at 0 and changes no pixel by more than 1e-3.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from benchmarks.config_args import add_config_arguments, config_from_args

EVAL_SEED = 1_000_000


class ExactOptics:
    """Differentiable copy of a static ncpa_gym env's optics on torch tensors."""

    def __init__(self, env):
        core = env.unwrapped.core
        cfg = core.config
        if cfg.dynamic or cfg.noise:
            raise ValueError("ExactOptics supports static, noiseless envs only "
                             f"(got dynamic={cfg.dynamic}, noise={cfg.noise})")
        self.env, self.core = env, core
        optics = core.optics
        self.kind = optics.focal_type
        self.n = cfg.pupil_pixels
        self.z_max = torch.as_tensor(np.array(core.z_max), dtype=torch.float32)
        self.modes = torch.as_tensor(np.array(core.dm_modes_rad))  # (K, N*N)
        self.aperture = torch.as_tensor(optics.aperture.astype(np.float32))
        self.aperture_norm = float((self.aperture ** 2).sum())
        self.m1, self.m2 = torch.as_tensor(optics.m1), torch.as_tensor(optics.m2)
        self.peak = float(optics.ideal_peak)
        self.ideal_image = torch.as_tensor(np.array(core.ideal_image))
        self.ideal_field = torch.as_tensor(optics.ideal_field)
        if self.kind == "VVC":
            self.vortex = torch.as_tensor(optics.vortex_operator)  # (2, n*n, P)
            self.vortex_pixels = torch.as_tensor(optics.vortex_pixels)

    def screens(self, seeds) -> torch.Tensor:
        """NCPA phase screens (S, N*N) in rad, those the env draws at ``reset(seed=s)``."""
        out = []
        for seed in seeds:
            self.env.reset(seed=int(seed))
            out.append(np.array(self.core.screen_rad[0]))
        return torch.as_tensor(np.stack(out))

    def observe(self, screen: torch.Tensor, dm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Observation o = cbrt(image - ideal) (B, n, n) and Strehl (B,) of DM commands (B, K) nm."""
        phase = screen - dm @ self.modes
        field = torch.polar(self.aperture.expand_as(phase), phase)
        focal = self.m1 @ field.reshape(-1, self.n, self.n) @ self.m2
        psf = (focal.real ** 2 + focal.imag ** 2) / self.peak
        if self.kind == "SI":
            image = psf
        elif self.kind == "PC":
            alpha = (field @ self.aperture.to(field.dtype)) / self.aperture_norm
            coro = focal - alpha[:, None, None] * self.ideal_field
            image = (coro.real ** 2 + coro.imag ** 2) / self.peak
        else:
            pupil = field[:, self.vortex_pixels]
            plus, minus = pupil @ self.vortex[0].T, pupil @ self.vortex[1].T
            image = 0.5 * (plus.abs() ** 2 + minus.abs() ** 2).reshape(psf.shape) / self.peak
        x = image - self.ideal_image
        return torch.sign(x) * (x.abs() + 1e-9) ** (1 / 3), psf.flatten(1).max(dim=1).values

    def step_dm(self, dm: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The env's DM update: c + a * z_max, clipped to +-z_max."""
        return torch.clamp(dm + action * self.z_max, -self.z_max, self.z_max)


class ExactModelTrainer:
    """Policy updates of Algorithm 1 with :class:`ExactOptics` as the model."""

    def __init__(self, env, config, bank_size: int = 4000, probe: float = 0.0,
                 probe_modes: str = "all"):
        from po4ncpa_agent.imitation import probe_vector
        from po4ncpa_agent.models import Policy

        self.cfg = cfg = config
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.optics = ExactOptics(env)
        self.reward_fn = env.unwrapped.reward_fn
        self.episode_steps = env.spec.max_episode_steps or 20
        k, size = self.optics.z_max.numel(), self.optics.ideal_image.shape[0]
        self.policy = Policy(size, k, cfg.policy_channels, cfg.policy_hidden, cfg.activation,
                             cfg.action_scale, cfg.patch, twin_odd=cfg.policy_twin_odd)
        if probe:  # beyond the paper: a known alternating probe in the roll-outs and episodes
            with torch.no_grad():
                self.policy.probe.copy_(torch.from_numpy(probe_vector(
                    env.unwrapped.mode_indices, probe, probe_modes, cfg.seed)))
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=cfg.lr_policy,
                                          weight_decay=cfg.weight_decay)
        self.bank = self.optics.screens(self.rng.integers(0, EVAL_SEED, bank_size))
        self.live = self._new_episodes(cfg.batch_size)
        self.live["step"] = torch.as_tensor(self.rng.integers(0, self.episode_steps, cfg.batch_size))

    def _new_episodes(self, count: int) -> dict[str, torch.Tensor]:
        screen = self.bank[self.rng.integers(0, len(self.bank), count)]
        dm = torch.zeros(count, self.optics.z_max.numel())
        o, _ = self.optics.observe(screen, dm)
        return {"screen": screen, "dm": dm, "o": o, "o_prev": o.clone(),
                "a_prev": torch.zeros_like(dm), "step": torch.zeros(count, dtype=torch.long)}

    def _act(self, o, o_prev, a_prev) -> torch.Tensor:
        return self.policy(torch.stack([o, o_prev], dim=1), a_prev)

    def update(self) -> float:
        """One policy Adam step on the exact return of H imagined steps from the live states;
        then the live episodes advance one real step. Returns the loss per imagined step."""
        cfg, live, optics = self.cfg, self.live, self.optics
        horizon = int(self.rng.integers(cfg.horizon_min, cfg.horizon_max + 1))
        dm, o, o_prev, a_prev = live["dm"], live["o"], live["o_prev"], live["a_prev"]
        ret = torch.zeros(dm.shape[0])
        for _ in range(horizon):
            action = self._act(o, o_prev, a_prev)
            dm = optics.step_dm(dm, action)
            o_prev, (o, _), a_prev = o, optics.observe(live["screen"], dm), action
            ret = ret + self.reward_fn(o) - cfg.action_penalty * action.abs().sum(dim=-1)
        loss = -ret.mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip_policy is not None:
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip_policy)
        self.optimizer.step()
        with torch.no_grad():
            action = self._act(live["o"], live["o_prev"], live["a_prev"])
            if cfg.exploration_std:  # as the agent explores while collecting its episodes
                noise = torch.as_tensor(self.rng.normal(0.0, cfg.exploration_std, action.shape),
                                        dtype=action.dtype)
                action = (action + noise).clamp(-1.0, 1.0)
            live["dm"] = optics.step_dm(live["dm"], action)
            live["o_prev"], live["a_prev"] = live["o"], action
            live["o"], _ = optics.observe(live["screen"], live["dm"])
            live["step"] = live["step"] + 1
            done = live["step"] >= self.episode_steps
            if done.any():
                fresh = self._new_episodes(int(done.sum()))
                for key, value in fresh.items():
                    live[key][done] = value
        return float(loss.detach()) / horizon

    @torch.no_grad()
    def evaluate(self, screens: torch.Tensor) -> tuple[float, float]:
        """Mean last-step Strehl and reward of deterministic episodes on ``screens``."""
        dm = torch.zeros(len(screens), self.optics.z_max.numel())
        o, strehl = self.optics.observe(screens, dm)
        o_prev, a_prev = o.clone(), torch.zeros_like(dm)
        for _ in range(self.episode_steps):
            action = self._act(o, o_prev, a_prev)
            dm = self.optics.step_dm(dm, action)
            o_prev, (o, strehl), a_prev = o, self.optics.observe(screens, dm), action
        return float(strehl.mean()), float(self.reward_fn(o).mean())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="NCPA-StaticSI-v0")
    add_config_arguments(parser)
    parser.add_argument("--steps", type=int, default=6000, help="policy Adam steps")
    parser.add_argument("--eval-every", type=int, default=1000, help="steps between evaluations")
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    parser.add_argument("--probe", type=float, default=0.0, metavar="A",
                        help="beyond the paper: the policy adds a known probe of +-A action "
                             "units per mode, its sign alternating from frame to frame "
                             "(po4ncpa_agent.models.Policy; 0: the paper's policy)")
    parser.add_argument("--probe-modes", choices=("even", "all"), default="all",
                        help="the probe's modes (the even radial orders, or all)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if min(args.steps, args.eval_every, args.episodes) < 1:
        parser.error("--steps, --eval-every and --episodes must be >= 1")
    if not 0.0 <= args.probe <= 0.5:
        parser.error("--probe must be in [0, 0.5]")
    cfg = config_from_args(parser, args, device="cpu")

    import gymnasium as gym
    import ncpa_gym  # noqa: F401
    from tqdm.auto import tqdm

    torch.set_num_threads(args.threads)
    env = gym.make(args.env)
    try:
        trainer = ExactModelTrainer(env, cfg, probe=args.probe, probe_modes=args.probe_modes)
    except ValueError as exc:
        parser.error(str(exc))
    screens = trainer.optics.screens(EVAL_SEED + np.arange(args.episodes))
    with torch.no_grad():
        open_strehl = float(trainer.optics.observe(screens, torch.zeros(
            args.episodes, trainer.optics.z_max.numel()))[1].mean())
    print(f"{args.env}: policy trained through the exact optics, preset {args.preset} "
          f"{' '.join(args.set)}, lr {cfg.lr_policy:g}, action_penalty {cfg.action_penalty:g}, "
          f"probe {args.probe:g} ({args.probe_modes}); "
          f"{args.episodes} evaluation episodes (seeds {EVAL_SEED}..), open loop "
          f"{100 * open_strehl:.2f} %\n")
    print("| policy steps | wall time | loss per step | last-step Strehl | last-step reward |")
    print("|---|---|---|---|---|")
    start, losses = time.perf_counter(), []
    for k in tqdm(range(1, args.steps + 1), disable=True if args.no_progress else None, unit="step"):
        losses.append(trainer.update())
        if k % args.eval_every == 0 or k == args.steps:
            strehl, reward = trainer.evaluate(screens)
            tqdm.write(f"| {k} | {time.perf_counter() - start:.0f} s | {np.mean(losses):.2f} "
                       f"| {100 * strehl:.2f} % | {reward:.2f} |")
            losses = []
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
