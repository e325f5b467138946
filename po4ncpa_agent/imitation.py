"""Beyond the paper: the paper's image policy trained by imitation (DAgger) of a simulation teacher.

The paper trains its policy ``pi(o_t, o_{t-1}, a_{t-1}) -> a_t`` by back-propagating the reward
that its learned dynamics model predicts. Where that model misses the sign of the even modes
(``docs/research_notes.md``), this is a second route to the same network: supervised learning of
the command that a teacher with the simulation's privileged truth gives, on the states the
student itself visits (DAgger, Ross et al. 2011: the teacher labels every state; the teacher or
the student acts, the student ever more often).

- **The teachers** read the env's truth: ``"fitting"`` commands the next frame's residual
  (``peek_next_ncpa_coeffs() - dm``: the fitting oracle, which on a dynamic env includes what
  the screen does next), ``"fitting-delay"`` this frame's residual (``ncpa - dm``, the integrator
  on the true residual at gain 1). On a static env the two are the same.
- **The probe.** From a flat DM one focal-plane image cannot tell the sign of the even modes
  (behind a perfect coronagraph, of any mode), and a student that copies a teacher's mean
  command on ambiguous states learns to command nothing there, so it never makes the diversity
  that would lift the ambiguity. The policy therefore adds a known probe, ``+-probe`` with the
  sign alternating from frame to frame (:class:`~po4ncpa_agent.models.Policy`): the probe's
  modes (the even radial orders on SI, every mode behind a coronagraph) each get
  ``+-probe_amplitude`` action units with a seeded random sign. The network learns the residual
  that remains; the DM oscillates by ``+-probe`` around its correction, which costs the probe's
  phase variance in Strehl.

The student keeps the paper's inputs, network and inference cost; the trained agent is a
:class:`~po4ncpa_agent.agent.PO4NCPA` whose checkpoint loads and predicts as any other, and
the paper's policy update can continue from it (``PO4NCPA.learn``).
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any

import numpy as np
import torch

from .config import ImitationConfig
from .models import frame_light, frozen


def probe_vector(mode_indices: np.ndarray, amplitude: float, modes: str, seed: int) -> np.ndarray:
    """(N,) the probe in action units: ``+-amplitude`` (seeded signs) on the chosen modes."""
    import hcipy

    order = np.array([hcipy.noll_to_zernike(int(j))[0] for j in mode_indices])
    chosen = (order % 2 == 0) if modes == "even" else np.ones(len(order), bool)
    signs = np.random.default_rng(seed).choice([-1.0, 1.0], size=len(order))
    return (amplitude * signs * chosen).astype(np.float32)


class _Labelled:
    """Ring buffer of labelled states: the two images, the previous command, the label."""

    def __init__(self, capacity: int, image_shape: tuple[int, int], action_dim: int):
        self.images = np.zeros((capacity, 2, *image_shape), np.float32)
        self.prev = np.zeros((capacity, action_dim), np.float32)
        self.label = np.zeros((capacity, action_dim), np.float32)
        self.size = self.head = 0

    def add(self, images: np.ndarray, prev: np.ndarray, label: np.ndarray) -> None:
        n, cap = len(images), len(self.images)
        idx = (self.head + np.arange(n)) % cap
        self.images[idx], self.prev[idx], self.label[idx] = images, prev, label
        self.head = int((self.head + n) % cap)
        self.size = min(self.size + n, cap)

    def sample(self, batch: int, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
        idx = rng.integers(0, self.size, batch)
        return (torch.from_numpy(self.images[idx]), torch.from_numpy(self.prev[idx]),
                torch.from_numpy(self.label[idx]))


def fit_heads(policy, data: "_Labelled", ridge: float, light_floor: float | None,
              chunk: int = 4096) -> None:
    """Ridge regression of ``policy``'s linear heads on the labelled states: the target is the
    label less the CNN's command, the heads' inputs are standardised (weighted mean and standard
    deviation over the states) and penalised by ``ridge`` times their variance. With
    ``light_floor`` (behind a coronagraph) each state is weighed by ``1 / max(L, light_floor)``,
    ``L = sum(o_t^3)`` its frame's light; without it, all alike. The solution is written into
    the heads' weights and biases (the standardisation folded in)."""
    heads = policy.heads()
    moments = None
    with torch.no_grad():
        for lo in range(0, data.size, chunk):
            images = torch.from_numpy(data.images[lo:lo + chunk])
            prev = torch.from_numpy(data.prev[lo:lo + chunk])
            x = torch.cat(policy.head_inputs(images, prev), -1).double()
            y = (torch.from_numpy(data.label[lo:lo + chunk]) - policy.cnn(images, prev)).double()
            # each state weighed by its frame's inverse light: the residual's estimate is linear
            # in the frames at any light level where the aberration is small, and the few large
            # ones (a student's run-away) would otherwise set the fit
            if light_floor is None:
                w = torch.ones(len(x), dtype=x.dtype)
            else:
                w = 1.0 / frame_light(images[:, 0].double()).clamp_min(light_floor)
            part = (w.sum(), (w[:, None] * x).sum(0), (w[:, None] * y).sum(0),
                    x.T @ (w[:, None] * x), x.T @ (w[:, None] * y))
            moments = part if moments is None else tuple(a + b for a, b in zip(moments, part))
        n, sx, sy, xx, xy = moments
        mx, my = sx / n, sy / n
        cov = xx / n - torch.outer(mx, mx)
        cross = xy / n - torch.outer(mx, my)
        sd = cov.diagonal().clamp_min(0.0).sqrt()
        sd = torch.where(sd > 0, sd, torch.ones_like(sd))  # a constant input: its weight stays 0
        eye = torch.eye(len(sd), dtype=cov.dtype)
        scaled = torch.linalg.solve(cov / torch.outer(sd, sd) + (ridge + 1e-12) * eye,
                                    cross / sd[:, None])
        weight = scaled / sd[:, None]
        bias = my - mx @ weight
        lo = 0
        for h in heads:
            width = h.in_features
            h.weight.copy_(weight[lo:lo + width].T.to(h.weight.dtype))
            h.bias.zero_()
            lo += width
        heads[0].bias.copy_(bias.to(heads[0].bias.dtype))


def teacher_command(vec, info: dict[str, Any], teacher: str, z_max: np.ndarray) -> np.ndarray:
    """(B, N) the teacher's command in action units, clipped to the action space."""
    target = vec.peek_next_ncpa_coeffs() if teacher == "fitting" else info["ncpa_coeffs"]
    return np.clip((np.asarray(target) - info["dm_coeffs"]) / z_max, -1.0, 1.0).astype(np.float32)


def train_imitation(agent, config: ImitationConfig, time_limit: float | None = None,
                    progress: bool = True, log=None) -> list[dict[str, float]]:
    """DAgger on ``agent.policy`` (a :class:`~po4ncpa_agent.agent.PO4NCPA` bound to an env):
    ``config.rounds`` rounds of recording (the native vector env of the agent's env id and
    kwargs, the teacher acting with probability ``beta_decay ** round``), labelling with the
    teacher and training on everything labelled so far. The probe is set on the policy first.
    Stops early at ``time_limit`` seconds (after a round's updates). Returns one row per round:
    the teacher's share, the loss, the recorded episodes' mean Strehl (or coronagraphic light)
    over their last five steps, and the seconds."""
    from tqdm.auto import tqdm

    import ncpa_gym

    if agent.env is None or agent.env_id is None:
        raise ValueError("train_imitation needs an agent bound to a registered env "
                         "(PO4NCPA(env_id, ...))")
    cfg = config
    if cfg.heads_ridge > 0 and not agent.policy.heads():
        raise ValueError("heads_ridge needs a linear head (--intensity-head or --demodulated-head)")
    if cfg.heads_ridge > 0 and agent.policy.twin_odd:
        raise ValueError("heads_ridge fits the heads of a plain policy, not a twin-odd one")
    vec = ncpa_gym.make_vec(agent.env_id, num_envs=cfg.num_envs,
                            max_episode_steps=cfg.episode_steps, **agent.env_kwargs)
    try:
        return _dagger(agent, vec, cfg, time_limit, progress, log, tqdm)
    finally:
        vec.close()


def _dagger(agent, vec, cfg: ImitationConfig, time_limit, progress, log, tqdm):
    u = vec.unwrapped
    z_max = np.asarray(u.core.z_max, np.float64)
    policy = agent.policy
    probe = probe_vector(np.asarray(u.core.mode_indices), cfg.probe_amplitude, cfg.probe_modes,
                         cfg.seed)
    light = "coronagraphic_light" if "coronagraphic_light" in u.core.metrics else "strehl"
    start, rows, seed = time.perf_counter(), [], 10_000_000 * (cfg.seed + 1)
    if cfg.probe_scaling == "light" and light != "coronagraphic_light":
        raise ValueError("probe_scaling='light' needs a coronagraphic env: on standard "
                         "imaging the frame's light sum(o^3) is about zero at any aberration")
    open_light = None  # behind a coronagraph: the median light of round 0's first frames
    if light == "coronagraphic_light":
        first, _ = vec.reset(seed=[seed + i for i in range(cfg.num_envs)])
        frames = torch.from_numpy(first["images"][:, 0].astype(np.float64))
        open_light = float(np.median(frame_light(frames).numpy()))
    probe_light = open_light if cfg.probe_scaling == "light" else 0.0
    with torch.no_grad():
        policy.probe.copy_(torch.from_numpy(probe))
        policy.gain.fill_(cfg.loop_gain)
        policy.probe_light.fill_(probe_light)
    kept = (probe == 0).astype(np.float32)  # the modes a deferring teacher corrects
    # the loss weighs each mode by its stroke, so that it is the phase error in nm^2 (relative)
    weight = torch.as_tensor((z_max / z_max.mean()) ** 2, dtype=torch.float32)
    data = _Labelled(cfg.capacity, agent.image_shape, agent.action_dim)
    rng = np.random.default_rng(cfg.seed)
    if cfg.heads_ridge > 0:
        head_params = {id(p) for h in policy.heads() for p in h.parameters()}
        trained = [p for p in policy.parameters() if id(p) not in head_params]  # the CNN alone
    else:
        trained = list(policy.parameters())
    optimizer = torch.optim.Adam(trained, lr=cfg.lr)
    total_updates = cfg.rounds * cfg.updates_per_round
    bar = tqdm(total=cfg.rounds, desc="DAgger", unit="round", disable=None if progress else True)
    for rnd in range(cfg.rounds):
        beta = cfg.beta_decay ** rnd
        scores = []
        policy.eval()
        for _ in range(math.ceil(cfg.episodes_per_round / cfg.num_envs)):
            obs, info = vec.reset(seed=[seed + i for i in range(cfg.num_envs)])
            seed += cfg.num_envs
            for t in range(cfg.episode_steps):
                label = teacher_command(vec, info, cfg.teacher, z_max)
                if t < cfg.teacher_defer_steps:
                    label = label * kept
                data.add(obs["images"], obs["prev_action"], label)
                images = torch.from_numpy(obs["images"])
                prev = torch.from_numpy(obs["prev_action"])
                with torch.inference_mode():
                    student = policy.executed(images, prev).numpy()
                    probe_now = policy.probe_term(images, prev).numpy()
                acting = np.where(rng.random((cfg.num_envs, 1)) < beta, label, student)
                action = np.clip(acting + probe_now, -1.0, 1.0)
                obs, _, _, _, info = vec.step(action.astype(np.float32))
                if t >= cfg.episode_steps - 5:
                    scores.append(info[light].mean())
        if cfg.heads_ridge > 0:
            fit_heads(policy, data, cfg.heads_ridge,
                      None if open_light is None else 1e-3 * open_light)
        policy.train()
        losses = []
        with contextlib.ExitStack() as fixed:  # least-squares heads: no gradients of their own
            for head in policy.heads() if cfg.heads_ridge > 0 else ():
                fixed.enter_context(frozen(head))
            for i in range(cfg.updates_per_round):
                done = rnd * cfg.updates_per_round + i
                cosine = 1 + math.cos(math.pi * done / total_updates)
                lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * cosine
                for group in optimizer.param_groups:
                    group["lr"] = lr
                images, prev, label = data.sample(cfg.batch_size, rng)
                loss = ((policy.command(images, prev) - label).square() * weight).mean()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                losses.append(float(loss.detach()))
        policy.eval()
        row = {"round": rnd, "teacher_share": beta, "loss": float(np.mean(losses[-100:])),
               light: float(np.mean(scores)), "labelled": data.size,
               "seconds": time.perf_counter() - start}
        rows.append(row)
        agent.imitation = {"config": cfg.to_dict(), "rounds": list(rows)}
        bar.update(1)
        bar.set_postfix(loss=f"{row['loss']:.2e}", **{light: f"{row[light]:.4f}"})
        if log is not None:
            log(row)
        if time_limit is not None and row["seconds"] > time_limit:
            break
    bar.close()
    return rows
