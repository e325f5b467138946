"""Evaluation harness: the paper's two protocols and the metrics of docs/env_contract.md.

The one harness of the project: every agent (the references and classical controllers of
``baselines``, the PO4NCPA agents, SB3 models) is scored by :func:`evaluate`, which needs only the
env contract and SB3's ``predict``.

Protocols (chosen from ``env.unwrapped.dynamic`` unless given):

- **static**: ``n_episodes`` episodes (default 100; the paper uses 500) of ``n_steps`` steps
  (default: the env's ``max_episode_steps``, 20), each from a fresh NCPA screen and a flat DM.
  Episode ``k`` is reset with ``seed + k``, so every agent evaluated with the same seed sees the
  same screens. Summary figures are taken at the last frame of each episode, then averaged (or
  the median taken) over episodes; the long-exposure PSF/image are the mean of the last frames.
  Episodes are ranked by their last-step reward into best / median / worst.
- **dynamic**: one long episode (default 5000 steps) from a flat DM; summary figures and the
  long-exposure PSF/image are over the frames ``discard:`` (default: the first 20 frames
  excluded, frame 0 being the reset frame).

Conventions. A trace of an episode of ``T`` steps has ``T + 1`` frames: frame 0 is the one
observed at ``reset`` (flat DM), frame ``t`` the one observed after step ``t``; ``reward[t-1]`` is
the reward of frame ``t``. Per-frame metrics are read from the env's ``info`` (docs/env_contract.md, "Metrics"):
``strehl``, ``coronagraphic_light`` (PC/VVC only), ``residual_rms_nm``, ``residual_rms_control_nm``,
``ncpa_coeffs - dm_coeffs`` (the modal residual, nm), ``psf`` and ``image`` (normalised by the
ideal non-coronagraphic peak). A summary frame is *at the DM stroke* when the DM command of at
least one mode sits at its limit ``|dm_coeffs_j| = z_max_j`` (``env.unwrapped.z_max``): there even
the fitting oracle leaves a residual; ``metadata["stroke_clipped_frames"]`` counts them (static: the
episodes whose last frame is clipped) and ``metadata["stroke_clipped_modes"]`` counts them per mode. The modal RMS of mode ``j`` is ``sqrt(mean(residual_j**2))`` over
the summary frames. The raw contrast curve is the azimuthal average of a long-exposure image
(already divided by the ideal peak) in annuli one pixel wide around the optical axis, versus the
separation in lambda/D from ``env.unwrapped.focal_grid_lambda_d``; ``contrast_residual`` is the
same for ``|long-exposure image - env.unwrapped.ideal_image|`` (the paper's VVC "raw
residual contrast", the diffraction residual of the coronagraph subtracted).

``EvaluationResult.to_json()`` / ``from_json()`` round-trip exactly (floats are written with
``repr`` precision; no NaN is ever stored: absent metrics are ``None``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Sequence

import numpy as np

__all__ = [
    "EvaluationResult",
    "evaluate",
    "make_eval_env",
    "radial_profile",
    "is_dynamic",
    "SCHEMA_VERSION",
]

SCHEMA_VERSION = 1
DEFAULT_STATIC_EPISODES = 100
DEFAULT_DYNAMIC_STEPS = 5000
DEFAULT_DISCARD = 20


# ---------------------------------------------------------------------------- result object
@dataclass
class EvaluationResult:
    """Everything one evaluation run measured (JSON-serialisable, exact round trip).

    Summary figures follow docs/env_contract.md ("Protocols"): static protocol = last frame of each episode, then
    mean/median over episodes; dynamic protocol = frames ``discard:`` of the long episode.
    Per-frame traces are lists of episodes (one episode under the dynamic protocol), each a list
    of ``n_steps + 1`` frames; ``reward`` has ``n_steps`` entries per episode.
    """

    # -- what was run
    env_id: str
    agent: str
    protocol: str  # "static" | "dynamic"
    n_episodes: int
    n_steps: int
    discard: int  # frames excluded from dynamic summaries (0 under static)
    seed: Optional[int]
    deterministic: bool
    mode_indices: list[int]
    # -- summary figures
    strehl_mean: float
    strehl_median: float
    strehl_long_exposure: float  # peak of the long-exposure PSF / ideal peak
    coronagraphic_light_mean: Optional[float]
    coronagraphic_light_median: Optional[float]
    residual_rms_nm_mean: float
    residual_rms_nm_median: float
    residual_rms_control_nm_mean: float
    residual_rms_control_nm_median: float
    reward_mean: float  # reward of the summary frames (static: last step of each episode)
    return_mean: float  # mean over episodes of the sum of rewards
    modal_rms_nm: list[float]  # per DM mode, over the summary frames
    # -- static ranking (by last-step reward; the dynamic protocol has one episode, index 0)
    best_episode: int
    median_episode: int
    worst_episode: int
    # -- long exposure and raw contrast
    separation_lambda_d: list[float]
    contrast_psf: list[float]  # azimuthal average of the long-exposure PSF
    contrast_image: list[float]  # same, post-coronagraph image (== contrast_psf on SI)
    contrast_residual: Optional[list[float]]  # same, of |image - env ideal_image| (None if absent)
    long_exposure_psf: list[list[float]]
    long_exposure_image: list[list[float]]
    # -- per-step traces [episode][frame]
    reward: list[list[float]]
    strehl: list[list[float]]
    coronagraphic_light: Optional[list[list[float]]]
    residual_rms_nm: list[list[float]]
    residual_rms_control_nm: list[list[float]]
    # -- extras
    metadata: dict[str, Any] = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION

    # ---- serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (lists, floats, ints, str, None)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "EvaluationResult":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown EvaluationResult fields: {sorted(unknown)}")
        version = data.get("schema_version", SCHEMA_VERSION)
        if version != SCHEMA_VERSION:
            raise ValueError(f"EvaluationResult schema {version} is not {SCHEMA_VERSION}")
        return cls(**dict(data))

    def to_json(self, path: Optional[str] = None, indent: Optional[int] = None) -> str:
        """JSON text (written to ``path`` too when given)."""
        text = json.dumps(self.to_dict(), indent=indent, allow_nan=False)
        if path is not None:
            with open(path, "w", encoding="utf-8") as fh:
                fh.write(text)
        return text

    @classmethod
    def from_json(cls, text_or_path: str) -> "EvaluationResult":
        """Parse JSON text, or read it from a file path."""
        text = text_or_path
        if not text_or_path.lstrip().startswith("{"):
            with open(text_or_path, encoding="utf-8") as fh:
                text = fh.read()
        return cls.from_dict(json.loads(text))

    # ---- conveniences
    def trace(self, name: str) -> np.ndarray:
        """A per-step trace as an array ``(n_episodes, n_frames)``."""
        value = getattr(self, name)
        if value is None:
            raise KeyError(f"{name} was not measured on {self.env_id}")
        return np.asarray(value, dtype=np.float64)

    def summary(self) -> dict[str, Any]:
        """The scalar figures only."""
        keys = [
            "env_id", "agent", "protocol", "n_episodes", "n_steps", "strehl_mean", "strehl_median",
            "strehl_long_exposure", "coronagraphic_light_mean", "coronagraphic_light_median",
            "residual_rms_nm_mean", "residual_rms_nm_median", "residual_rms_control_nm_mean",
            "residual_rms_control_nm_median", "reward_mean", "return_mean",
        ]
        return {k: getattr(self, k) for k in keys}

    def best_median_worst(self, name: str = "residual_rms_control_nm") -> tuple[float, float, float]:
        """Last-frame value of ``name`` in the best, median and worst episodes (by reward)."""
        tr = self.trace(name)
        return tuple(float(tr[i, -1]) for i in (self.best_episode, self.median_episode, self.worst_episode))

    def __str__(self) -> str:  # short human-readable summary
        cl = self.coronagraphic_light_mean
        cl_txt = "-" if cl is None else f"{100 * cl:.4g} %"
        return (
            f"{self.agent} on {self.env_id} ({self.protocol}, {self.n_episodes} x {self.n_steps} steps): "
            f"Strehl {100 * self.strehl_mean:.2f} %, coronagraphic light {cl_txt}, "
            f"residual RMS {self.residual_rms_nm_median:.1f} nm (control space "
            f"{self.residual_rms_control_nm_median:.1f} nm), reward {self.reward_mean:.4g}"
        )


# ---------------------------------------------------------------------------- helpers
def is_dynamic(env: Any) -> bool:
    """Whether ``env`` follows the dynamic protocol (``env.unwrapped.dynamic``, else its id)."""
    flag = getattr(env.unwrapped, "dynamic", None)
    if flag is not None:
        return bool(flag)
    spec = getattr(env, "spec", None)
    if spec is not None and "Dynamic" in spec.id:
        return True
    if spec is not None and "Static" in spec.id:
        return False
    raise ValueError("cannot tell static from dynamic: env.unwrapped.dynamic is missing; pass protocol=")


def make_eval_env(env_id: str, n_steps: Optional[int] = None, **kwargs: Any):
    """``gymnasium.make`` an NCPA env with a time limit that fits the protocol.

    Dynamic envs get ``max_episode_steps = n_steps`` (default 5000) so the long episode is one
    episode; static envs keep the paper's 20 steps unless ``n_steps`` is given.
    """
    import gymnasium as gym

    if "max_episode_steps" not in kwargs:
        if n_steps is not None:
            kwargs["max_episode_steps"] = int(n_steps)
        elif "Dynamic" in env_id:
            kwargs["max_episode_steps"] = DEFAULT_DYNAMIC_STEPS
    return gym.make(env_id, **kwargs)


def radial_profile(image: np.ndarray, grid_lambda_d: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Azimuthal average of ``image`` in annuli one pixel wide around the optical axis.

    Args:
        image: (n, n) image, already divided by the ideal peak (so the result is raw contrast).
        grid_lambda_d: (n,) pixel-centre coordinates in lambda/D (both axes).

    Returns:
        ``(separation, profile)``: annulus centres ``k * dx`` for ``k = 0, 1, ...`` up to the
        edge of the field (inscribed circle), and the mean of the pixels whose distance to the
        axis rounds to ``k * dx``.
    """
    x = np.asarray(grid_lambda_d, dtype=np.float64)
    img = np.asarray(image, dtype=np.float64)
    if img.shape != (x.size, x.size):
        raise ValueError(f"image shape {img.shape} does not match grid of {x.size} pixels")
    dx = float(np.mean(np.diff(x)))
    xx, yy = np.meshgrid(x, x)
    r = np.hypot(xx, yy)
    k = np.rint(r / dx).astype(np.int64)
    k_max = int(np.floor(min(abs(x[0]), abs(x[-1])) / dx + 1e-9))
    sums = np.bincount(k.ravel(), weights=img.ravel(), minlength=k_max + 1)[: k_max + 1]
    counts = np.bincount(k.ravel(), minlength=k_max + 1)[: k_max + 1]
    keep = counts > 0
    sep = np.arange(k_max + 1, dtype=np.float64)[keep] * dx
    return sep, sums[keep] / counts[keep]


def _env_id(env: Any) -> str:
    spec = getattr(env, "spec", None)
    return spec.id if spec is not None else type(env.unwrapped).__name__


def _max_steps(env: Any) -> Optional[int]:
    spec = getattr(env, "spec", None)
    return getattr(spec, "max_episode_steps", None) if spec is not None else None


def _jsonable(value: Any) -> Any:
    try:
        json.dumps(value, allow_nan=False)
        return value
    except (TypeError, ValueError):
        return repr(value)


def _floats(a: np.ndarray) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


class _FrameRecorder:
    """Accumulates per-frame metrics of one episode."""

    def __init__(self, has_cl: bool, z_max: Optional[np.ndarray]):
        self.has_cl = has_cl
        self.z_max = z_max
        self.strehl: list[float] = []
        self.cl: list[float] = []
        self.rms: list[float] = []
        self.rms_c: list[float] = []
        self.modal: list[np.ndarray] = []
        self.reward: list[float] = []
        self.at_stroke: list[np.ndarray] = []  # per frame, per mode: |dm_j| at z_max_j

    def frame(self, info: Mapping[str, Any]) -> None:
        self.strehl.append(float(info["strehl"]))
        if self.has_cl:
            self.cl.append(float(info["coronagraphic_light"]))
        self.rms.append(float(info["residual_rms_nm"]))
        self.rms_c.append(float(info["residual_rms_control_nm"]))
        dm = np.asarray(info["dm_coeffs"], dtype=np.float64)
        self.modal.append(np.asarray(info["ncpa_coeffs"], dtype=np.float64) - dm)
        if self.z_max is not None:  # the DM clips its command at exactly z_max
            self.at_stroke.append(np.abs(dm) >= self.z_max * (1.0 - 1e-9))


# ---------------------------------------------------------------------------- the harness
def evaluate(
    agent: Any,
    env: Any,
    *,
    protocol: Optional[str] = None,
    n_episodes: Optional[int] = None,
    n_steps: Optional[int] = None,
    discard: int = DEFAULT_DISCARD,
    seed: Optional[int] = 0,
    deterministic: bool = True,
    progress: Optional[bool] = None,
    agent_name: Optional[str] = None,
) -> EvaluationResult:
    """Run ``agent`` on ``env`` under the paper's protocol and measure the metrics of docs/env_contract.md.

    Args:
        agent: anything with SB3's ``predict(observation, state, episode_start, deterministic)``; agents with
            ``observe_info`` (the env-bound references) get every ``info`` too.
        env: a single (non-vector) NCPA env, or an env id (made with :func:`make_eval_env`;
            only for agents that are not bound to an env).
        protocol: ``"static"`` or ``"dynamic"``; default from ``env.unwrapped.dynamic``.
        n_episodes: static: number of episodes (default 100). Dynamic: must be 1 (default).
        n_steps: steps per episode (static default: the env's ``max_episode_steps``, else 20;
            dynamic default 5000).
        discard: dynamic protocol: frames excluded from the summaries (default 20).
        seed: episode ``k`` is reset with ``seed + k`` (``None``: unseeded).
        deterministic: passed to ``predict``.
        progress: tqdm progress bar; default on when the run has 1000 steps or more (never
            when stderr is not a terminal).
        agent_name: label stored in the result (default: the agent's ``name`` or class name).
    """
    if isinstance(env, str):
        env = make_eval_env(env, n_steps=n_steps)
    if hasattr(env, "num_envs"):
        raise TypeError("evaluate runs one (non-vector) env; make it with gymnasium.make or make_eval_env")
    if not callable(getattr(agent, "predict", None)):
        raise TypeError(f"{agent!r} has no predict(observation, state, episode_start, deterministic)")
    dynamic = is_dynamic(env) if protocol is None else protocol == "dynamic"
    if protocol not in (None, "static", "dynamic"):
        raise ValueError(f"protocol must be 'static' or 'dynamic', got {protocol!r}")
    limit = _max_steps(env)
    if dynamic:
        n_episodes = 1 if n_episodes is None else int(n_episodes)
        if n_episodes != 1:
            raise ValueError("the dynamic protocol runs one long episode (n_episodes=1)")
        n_steps = DEFAULT_DYNAMIC_STEPS if n_steps is None else int(n_steps)
        if discard < 0 or discard > n_steps:
            raise ValueError(f"discard must be in [0, n_steps], got {discard}")
    else:
        n_episodes = DEFAULT_STATIC_EPISODES if n_episodes is None else int(n_episodes)
        n_steps = (limit or 20) if n_steps is None else int(n_steps)
        discard = 0
    if n_episodes < 1 or n_steps < 1:
        raise ValueError("n_episodes and n_steps must be >= 1")
    if limit is not None and limit < n_steps:
        warnings.warn(
            f"{_env_id(env)} truncates episodes at {limit} steps < n_steps={n_steps}: the harness "
            "continues with reset(options={'flatten_dm': False}) (make the env with "
            "max_episode_steps >= n_steps, e.g. ncpa_gym.evaluation.make_eval_env, to avoid it)",
            stacklevel=2,
        )
    name = agent_name or getattr(agent, "name", None) or type(agent).__name__
    observe = getattr(agent, "observe_info", None)
    action_shape = tuple(env.action_space.shape)
    grid = np.asarray(env.unwrapped.focal_grid_lambda_d, dtype=np.float64)
    z_max = getattr(env.unwrapped, "z_max", None)
    z_max = None if z_max is None else np.asarray(z_max, dtype=np.float64)

    total = n_episodes * n_steps
    show = (total >= 1000) if progress is None else bool(progress)
    bar = None
    if show:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc=f"{name} on {_env_id(env)}", unit="step", leave=False,
                   disable=None)  # None: no bar when stderr is not a terminal (a log)

    episodes: list[_FrameRecorder] = []
    sum_psf = None
    sum_img = None
    n_summed = 0
    predict_time = 0.0
    n_predict = 0
    n_continued = 0
    has_cl = None
    t0 = time.perf_counter()
    try:
        for ep in range(n_episodes):
            ep_seed = None if seed is None else int(seed) + ep
            obs, info = env.reset(seed=ep_seed)
            if has_cl is None:
                has_cl = "coronagraphic_light" in info
            rec = _FrameRecorder(has_cl, z_max)
            rec.frame(info)
            if observe is not None:
                observe(info)
            state = None
            episode_start = np.ones((1,), dtype=bool)
            for t in range(1, n_steps + 1):
                tp = time.perf_counter()
                action, state = agent.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)
                predict_time += time.perf_counter() - tp
                n_predict += 1
                episode_start = np.zeros((1,), dtype=bool)
                action = np.asarray(action, dtype=np.float32).reshape(action_shape)
                obs, reward, terminated, truncated, info = env.step(action)
                rec.frame(info)
                rec.reward.append(float(reward))
                if observe is not None:
                    observe(info)
                frame_counts = (t == n_steps) if not dynamic else (t >= discard)
                if frame_counts:
                    psf = np.asarray(info["psf"], dtype=np.float64)
                    img = np.asarray(info["image"], dtype=np.float64)
                    sum_psf = psf.copy() if sum_psf is None else sum_psf + psf
                    sum_img = img.copy() if sum_img is None else sum_img + img
                    n_summed += 1
                if bar is not None:
                    bar.update(1)
                if (terminated or truncated) and t < n_steps:
                    if terminated or not dynamic:
                        raise RuntimeError(
                            f"{_env_id(env)} ended the episode after {t} < n_steps={n_steps} steps"
                        )
                    # dynamic env with a short time limit: keep the DM and the screen going
                    obs, info = env.reset(options={"flatten_dm": False})
                    if observe is not None:
                        observe(info)
                    n_continued += 1
            episodes.append(rec)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0

    # ---- traces
    strehl = np.array([e.strehl for e in episodes])
    rms = np.array([e.rms for e in episodes])
    rms_c = np.array([e.rms_c for e in episodes])
    cl = np.array([e.cl for e in episodes]) if has_cl else None
    reward = np.array([e.reward for e in episodes])
    modal = np.array([np.stack(e.modal) for e in episodes])  # (episodes, frames, modes)

    # ---- summary frames
    if dynamic:
        sel = (slice(None), slice(discard, None))
        rew_sel = reward[:, max(discard - 1, 0):]  # rewards of frames discard..n_steps
    else:
        sel = (slice(None), slice(-1, None))
        rew_sel = reward[:, -1:]

    def _sel(a):
        return a[sel].ravel()

    final_reward = reward[:, -1]
    order = np.argsort(-final_reward, kind="stable")  # best first
    le_psf = sum_psf / n_summed
    le_img = sum_img / n_summed
    sep, prof_psf = radial_profile(le_psf, grid)
    _, prof_img = radial_profile(le_img, grid)
    ideal = getattr(env.unwrapped, "ideal_image", None)
    prof_res = None
    if ideal is not None:
        _, prof_res = radial_profile(np.abs(le_img - np.asarray(ideal, dtype=np.float64)), grid)
    modal_sel = modal[sel[0], sel[1], :].reshape(-1, modal.shape[-1])
    stroke_sel = None
    if z_max is not None:
        stroke = np.array([np.stack(e.at_stroke) for e in episodes])  # (episodes, frames, modes)
        stroke_sel = stroke[sel[0], sel[1], :].reshape(-1, stroke.shape[-1])
    mode_indices = [int(i) for i in np.asarray(getattr(env.unwrapped, "mode_indices", range(modal.shape[-1])))]

    spec = getattr(env, "spec", None)
    env_kwargs = _jsonable(dict(spec.kwargs)) if spec is not None else {}
    metadata = {
        "env_kwargs": env_kwargs,
        "max_episode_steps": limit,
        "wall_time_s": wall,
        "predict_time_ms_mean": 1e3 * predict_time / max(n_predict, 1),
        "n_summary_frames": int(n_summed),
        "continued_after_truncation": int(n_continued),
    }
    if stroke_sel is not None:
        metadata["stroke_clipped_frames"] = int(np.count_nonzero(stroke_sel.any(axis=1)))
        metadata["stroke_clipped_modes"] = [int(v) for v in np.count_nonzero(stroke_sel, axis=0)]

    return EvaluationResult(
        env_id=_env_id(env),
        agent=str(name),
        protocol="dynamic" if dynamic else "static",
        n_episodes=int(n_episodes),
        n_steps=int(n_steps),
        discard=int(discard),
        seed=None if seed is None else int(seed),
        deterministic=bool(deterministic),
        mode_indices=mode_indices,
        strehl_mean=float(np.mean(_sel(strehl))),
        strehl_median=float(np.median(_sel(strehl))),
        strehl_long_exposure=float(np.max(le_psf)),
        coronagraphic_light_mean=float(np.mean(_sel(cl))) if has_cl else None,
        coronagraphic_light_median=float(np.median(_sel(cl))) if has_cl else None,
        residual_rms_nm_mean=float(np.mean(_sel(rms))),
        residual_rms_nm_median=float(np.median(_sel(rms))),
        residual_rms_control_nm_mean=float(np.mean(_sel(rms_c))),
        residual_rms_control_nm_median=float(np.median(_sel(rms_c))),
        reward_mean=float(np.mean(rew_sel)),
        return_mean=float(np.mean(reward.sum(axis=1))),
        modal_rms_nm=_floats(np.sqrt(np.mean(modal_sel**2, axis=0))),
        best_episode=int(order[0]),
        median_episode=int(order[len(order) // 2]),
        worst_episode=int(order[-1]),
        separation_lambda_d=_floats(sep),
        contrast_psf=_floats(prof_psf),
        contrast_image=_floats(prof_img),
        contrast_residual=None if prof_res is None else _floats(prof_res),
        long_exposure_psf=_floats(le_psf),
        long_exposure_image=_floats(le_img),
        reward=_floats(reward),
        strehl=_floats(strehl),
        coronagraphic_light=_floats(cl) if has_cl else None,
        residual_rms_nm=_floats(rms),
        residual_rms_control_nm=_floats(rms_c),
        metadata=metadata,
    )


