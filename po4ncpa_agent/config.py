"""Hyper-parameters of PO4NCPA as one typed, frozen dataclass.

The defaults are the paper's values (Nousiainen et al., Table 1 and Sect. 5.2) wherever the paper
gives one; the remaining values (network widths, learning rates, ...) are this implementation's
choices, sized for fast training on a small CPU. Every field has a docstring (the string literal
under it) that ``PO4NCPAConfig.describe()`` and the CLI ``--help`` reuse.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class PO4NCPAConfig:
    """All knobs of the PO4NCPA agent (dynamics ensemble, policy, training loop)."""

    # ------------------------------------------------------------------ training loop (Alg. 1)
    ensemble_size: int = 5
    """Number of dynamics models in the ensemble (paper: 5)."""

    dynamics_iterations: int = 8
    """Gradient steps on the dynamics ensemble after every training episode (paper: 8)."""

    policy_iterations: int = 5
    """Gradient steps on the policy after every training episode (paper: 5)."""

    batch_size: int = 64
    """Minibatch size of both the dynamics and the policy updates (paper: 64)."""

    horizon_min: int = 2
    """Smallest planning horizon H of the imagined roll-outs (paper: 2)."""

    horizon_max: int = 7
    """Largest planning horizon H (inclusive; paper: 7). H is drawn uniformly per policy step."""

    warmup_episodes: int = 4000
    """Episodes played with random commands before the policy takes over (paper: 4000)."""

    warmup_action_std: float = 0.2
    """Standard deviation of the Gaussian random warm-up commands, in units of the full action
    range [-1, 1] (paper: 0.2); the draws are clipped to [-1, 1]."""

    train_during_warmup: bool = False
    """Also run the dynamics/policy updates after warm-up episodes (the paper trains only after
    the warm-up). Turning it on helps short CPU budgets."""

    dynamics_pretrain_iterations: int = 0
    """Extra dynamics gradient steps run once, right after the warm-up (0 = none, as the paper)."""

    pretrain_episodes: int = 0
    """Beyond the paper (its conclusion proposes pre-training in simulation): before the first
    episode, record this many random-command episodes (std ``warmup_action_std``) with the env's
    native vector env, store them in D and fit the model to them (``dynamics_pretrain_iterations``
    ensemble steps; the optics model's state fits and refinement). 0 = the paper."""

    flatten_dm_fraction: float = 0.8
    """Fraction of the training episodes that start with a flattened DM; afterwards episodes are
    started with ``reset(options={"flatten_dm": False})`` (continue where the last one ended).
    The paper flattens for the first 40k of ~50k episodes. Only used on envs whose ``reset``
    understands ``flatten_dm`` (the dynamic ones); static envs always start flat."""

    rollout: str = "mean"
    """Imagined roll-outs: "mean" continues from the ensemble-averaged next state (Alg. 1,
    line 15, the paper); "member" lets every member continue its own prediction (PETS-style
    trajectory sampling), which stops the policy from exploiting the blur of averaging members
    that disagree (useful with a young model); "split" (beyond the paper) gives every start state
    to one member (round robin), a roll-out at the cost of one member instead of the ensemble
    (no disagreement penalty: one member per trajectory)."""

    disagreement_penalty: float = 0.0
    """Weight lambda of an ensemble-disagreement penalty in the imagined reward: every imagined
    step scores ``mean_i r(o^i_{t+1}) - lambda * sum_pixels var_i(o^i_{t+1})`` (0 = the paper).
    It keeps the policy where the members agree, i.e. where the model has data, and stops a
    young model from being exploited (measured on StaticSI: see the package README)."""

    action_penalty: float = 0.0
    """Weight c of an L1 control-effort penalty in the imagined reward, ``- c * sum_k |a_t,k|``
    per imagined step (0 = the paper). It acts as a dead band: a mode is only commanded where the
    model's reward gradient exceeds c, so weak, spurious model gradients on modes that barely
    change the image no longer accumulate on the DM (the commands are increments)."""

    policy_start_recent: int | None = None
    """Draw the start states of the imagined roll-outs from the newest this many transitions
    (None: from the whole replay, as the paper). The newest transitions are the states the current
    policy visits; the warm-up's random-command states are far from them."""

    exploration_std: float = 0.0
    """Std of Gaussian noise added to the policy's actions while collecting training episodes
    (the paper runs the deterministic policy: 0)."""

    # ------------------------------------------------------------------ optimisation
    lr_dynamics: float = 1e-3
    """Adam learning rate of the dynamics ensemble (not given in the paper)."""

    lr_policy: float = 3e-4
    """Adam learning rate of the policy (not given in the paper)."""

    weight_decay: float = 0.0
    """Adam weight decay of both optimisers."""

    grad_clip_dynamics: float | None = None
    """Clip the global gradient norm of each dynamics step to this value (None: no clipping)."""

    grad_clip_policy: float | None = 1.0
    """Clip the global gradient norm of each policy step to this value (None: no clipping)."""

    relative_loss_eps: float = 1e-7
    """The epsilon of the relative dynamics loss (paper eq. 11)."""

    bootstrap: bool = True
    """Give every ensemble member its own bootstrap resample (with replacement, Poisson(1)
    multiplicities) of the collected transitions, as in the paper."""

    # ------------------------------------------------------------------ networks
    dynamics_model: str = "ensemble"
    """"ensemble": the paper's CNN ensemble (the fields ``dyn_*``, ``ensemble_size``).
    "optics" (beyond the paper; SI, PC and VVC envs, VVC not trained here; dynamic ones with
    ``optics_fit_window``):
    ``optics_model.OpticsDynamics``, images from a latent modal phase through Fourier optics
    started at the bench calibration, the state of every stored episode fitted to its frames
    (sequential phase diversity), the calibration refined by ``dynamics_iterations`` Adam steps
    per episode at ``lr_dynamics``."""

    optics_extra_modes: int = 50
    """``dynamics_model="optics"``: latent Zernike modes beyond the DM's (the uncorrectable
    aberration the images still show)."""

    optics_fit_iterations: int = 10
    """``dynamics_model="optics"``: Gauss-Newton iterations per state fit (run twice: from zero
    and from the twin of the first solution, the lower cost wins)."""

    optics_zonal_iterations: int = 0
    """``dynamics_model="optics"``: L-BFGS iterations of a second fit stage that adds a zonal
    pupil phase map to the latent (the high-order speckle no mode holds, which the cube-root
    observation magnifies); 0 = modal latent only."""

    optics_clip_leak: float = 0.0
    """``dynamics_model="optics"``: gradient passed through the DM stroke clip of the imagined
    roll-outs where a mode is saturated (0: the clip's own zero gradient, as the env; 1:
    straight-through). With 0 a policy gets no signal to pull a saturated mode back, and some
    episodes drift into saturation."""

    optics_fit_frames: int = 12
    """``dynamics_model="optics"``, ``optics_fit_window=0``: frames o_0.. of an episode its
    state is fitted to."""

    optics_fit_window: int = 0
    """``dynamics_model="optics"``: 0 fits one state per episode (static envs: the aberration
    does not move); W >= 2 fits every W consecutive frames of an episode on their own, each step
    taking the state of its window (dynamic envs, where the screen moves between frames; beyond
    the paper, as the optics model is). Dynamic envs need W >= 2."""

    optics_track_weight: float = 0.0
    """``dynamics_model="optics"``, dynamic envs (beyond the paper): > 0 tracks the state frame
    by frame instead of fitting windows (``optics_model.track_episode``): each frame's state is
    fitted to its last ``optics_track_frames`` frames, pulled towards the previous state moved by
    the DM change with this weight (relative to the fit's curvature), and carried over when an
    episode continues the previous one; the first state of a fresh episode is a fit of its first
    ``optics_fit_window`` frames. 0 = the windows of ``optics_fit_window``."""

    optics_track_frames: int = 2
    """``optics_track_weight > 0``: frames per tracked fit (the newest one and its past)."""

    optics_track_iterations: int = 6
    """``optics_track_weight > 0``: Gauss-Newton iterations per tracked fit (from the moved
    previous state, no twin restart: the past picks the sign)."""

    dyn_channels: tuple[int, ...] = (8, 16)
    """Channels of the dynamics encoder convolutions (a ``patch`` x ``patch`` stride-``patch``
    convolution, then 3x3 stride-2 ones); the decoder mirrors them with additive skips."""

    dyn_hidden: int = 128
    """Width of the dynamics fully connected bottleneck (where a_{t-1} and a_t join)."""

    dyn_joint_layers: int = 1
    """Fully connected layers after a_{t-1} and a_t join the image features (paper: 1, linear,
    then the decoder; 2 adds a hidden layer so that the commands can interact non-linearly with
    the state before decoding)."""

    dyn_multiplicative: bool = False
    """Also join the commands multiplicatively (Oh et al. 2015): ``fc(z) * fc(a_{t-1}, a_t)`` is
    added to the joint layer, so that a command's effect can scale with the state (False: the
    concatenation alone). Measured on recorded StaticSI data: see the package README."""

    dyn_gate_channels: int = 0
    """K > 0: the decoder emits K maps that are summed with per-pixel weights computed by a
    1x1-conv net from (o_t, o_{t-1}), so that a command's effect on a pixel depends on that
    pixel's value; 0: the decoder emits the output map directly."""

    dyn_gate_hidden: int = 16
    """Width of the hidden 1x1-conv layer of the output gate (shared by the members)."""

    policy_channels: tuple[int, ...] = (8, 16)
    """Channels of the policy convolutions (same geometry as the dynamics encoder)."""

    policy_hidden: tuple[int, ...] = (256,)
    """Widths of the policy fully connected layers; a_{t-1} is concatenated at the first one."""

    action_scale: float = 1.0
    """The policy outputs ``action_scale * tanh(.)``, clipped to the action space."""

    policy_intensity_head: bool = False
    """Beyond the paper: add to the policy's command a linear map of the two frames'
    intensities ``o^3`` (the observation is ``cbrt(I - I_ideal)``) and the previous command,
    started at zero. The odd modes' signal is linear in the intensity to first order; through
    the cube root a small CNN learns it ~10x less precisely (po4ncpa_agent.imitation)."""

    policy_demodulated_head: bool = False
    """Beyond the paper: add to the policy's command a linear map of the probe-demodulated frame
    difference ``s (o_t^3 - o_{t-1}^3) / k``, ``s`` the sign of the last probe in ``a_{t-1}``
    and ``k`` its light scale (``Policy.probe_light``; 1 for a constant probe), started at zero
    and zero without a probe. Behind a coronagraph the pair-wise difference is linear in the
    focal-plane field, the field linear in the phase: a linear estimator of the residual from
    it is what pair-wise probing computes (po4ncpa_agent.imitation)."""

    policy_twin_odd: bool = False
    """Beyond the paper: make the policy's command odd under the sign twin of the optics. With a
    centro-symmetric pupil the aberration -phi gives the frames of phi rotated by 180 degrees,
    so the twin of a state (o_t, o_{t-1}, a_{t-1}) is (rot o_t, rot o_{t-1}, -a_{t-1}) and its
    best command is minus this one's; the policy commands ``(f(s) - f(twin s)) / 2``, which
    has no constant part. Behind the perfect coronagraph every frame is sign-blind to first
    order, the constant part's gradient is zero in expectation but dominates every sampled
    one, and the DM integrates it into a drift: the paper's update then raises the light
    (research notes). Needs the optical axis on the central pixel (odd image size) and a
    centro-symmetric pupil (circular SI and PC, not the ELT pupil); twice the policy's cost."""

    activation: str = "relu"
    """Hidden activation of both networks ("relu", "elu", "silu", "leaky_relu", "tanh")."""

    patch: int = 3
    """Kernel and stride of the first convolution of both networks (3 = one lambda/D cell at
    ncpa_gym's 3 pixels per lambda/D; 33 x 33 images become 11 x 11 feature maps)."""

    # ------------------------------------------------------------------ data
    buffer_capacity: int | None = None
    """Maximum number of stored transitions (None: keep everything, as in the paper)."""

    # ------------------------------------------------------------------ runtime
    device: str = "auto"
    """"cpu", "cuda", "cuda:N" or "auto" (CUDA when available, else CPU)."""

    num_threads: int | None = None
    """torch intra-op threads (None: leave torch's default). 1-2 is best for these small nets."""

    seed: int = 0
    """Seed of torch, numpy and the environment resets."""

    log_every: int = 1
    """Write TensorBoard scalars every this many episodes."""

    eval_every: int = 0
    """Run ``eval_episodes`` deterministic evaluation episodes on the eval env every this many
    training episodes (0: never)."""

    eval_episodes: int = 10
    """Episodes per periodic evaluation."""

    checkpoint_every: int = 0
    """Write the checkpoint every this many episodes while learning (0: only at the end)."""

    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form metadata stored with the config (not used by the algorithm)."""

    def __post_init__(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ValueError(f"PO4NCPAConfig: {msg}")

        need(self.ensemble_size >= 1, "ensemble_size must be >= 1")
        need(self.dynamics_iterations >= 0, "dynamics_iterations must be >= 0")
        need(self.policy_iterations >= 0, "policy_iterations must be >= 0")
        need(self.batch_size >= 1, "batch_size must be >= 1")
        need(1 <= self.horizon_min <= self.horizon_max, "need 1 <= horizon_min <= horizon_max")
        need(self.warmup_episodes >= 0, "warmup_episodes must be >= 0")
        need(self.pretrain_episodes >= 0, "pretrain_episodes must be >= 0")
        need(self.warmup_action_std >= 0, "warmup_action_std must be >= 0")
        need(0.0 <= self.flatten_dm_fraction <= 1.0, "flatten_dm_fraction must be in [0, 1]")
        need(self.disagreement_penalty >= 0, "disagreement_penalty must be >= 0")
        need(self.action_penalty >= 0, "action_penalty must be >= 0")
        need(self.policy_start_recent is None or self.policy_start_recent >= 1,
             "policy_start_recent must be None or >= 1")
        need(self.lr_dynamics > 0 and self.lr_policy > 0, "learning rates must be > 0")
        need(len(self.dyn_channels) >= 1, "dyn_channels must not be empty")
        need(len(self.policy_channels) >= 1, "policy_channels must not be empty")
        need(len(self.policy_hidden) >= 1, "policy_hidden must not be empty")
        need(self.action_scale > 0, "action_scale must be > 0")
        need(self.activation in ("relu", "elu", "silu", "leaky_relu", "tanh"),
             f"unknown activation {self.activation!r}")
        need(self.patch >= 1, "patch must be >= 1")
        need(self.dynamics_model in ("ensemble", "optics"),
             f"dynamics_model must be 'ensemble' or 'optics', got {self.dynamics_model!r}")
        need(self.optics_extra_modes >= 0, "optics_extra_modes must be >= 0")
        need(self.optics_fit_iterations >= 1, "optics_fit_iterations must be >= 1")
        need(self.optics_fit_frames >= 2, "optics_fit_frames must be >= 2")
        need(self.optics_fit_window == 0 or self.optics_fit_window >= 2,
             "optics_fit_window must be 0 (one fit per episode) or >= 2 frames")
        need(self.optics_zonal_iterations >= 0, "optics_zonal_iterations must be >= 0")
        need(self.optics_track_weight >= 0, "optics_track_weight must be >= 0")
        need(self.optics_track_frames >= 1, "optics_track_frames must be >= 1")
        need(self.optics_track_iterations >= 1, "optics_track_iterations must be >= 1")
        need(not self.optics_track_weight or (self.optics_fit_window >= 2
                                              and not self.optics_zonal_iterations),
             "optics_track_weight > 0 needs optics_fit_window >= 2 (the first fit of an "
             "episode) and optics_zonal_iterations = 0 (the tracked state is modal)")
        need(0.0 <= self.optics_clip_leak <= 1.0, "optics_clip_leak must be in [0, 1]")
        need(self.dyn_joint_layers in (1, 2), "dyn_joint_layers must be 1 or 2")
        need(self.dyn_gate_channels >= 0, "dyn_gate_channels must be >= 0")
        need(self.dyn_gate_hidden >= 1, "dyn_gate_hidden must be >= 1")
        need(self.rollout in ("mean", "member", "split"),
             f"rollout must be 'mean', 'member' or 'split', got {self.rollout!r}")
        need(self.buffer_capacity is None or self.buffer_capacity >= self.batch_size,
             "buffer_capacity must be None or >= batch_size")
        need(self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
             f"device must be 'auto', 'cpu' or 'cuda[:N]', got {self.device!r}")
        need(self.num_threads is None or self.num_threads >= 1, "num_threads must be >= 1")
        # tuples, so that the frozen config stays hashable after a round trip through JSON/lists
        for name in ("dyn_channels", "policy_channels", "policy_hidden"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))

    # ------------------------------------------------------------------ helpers
    def replace(self, **changes: Any) -> "PO4NCPAConfig":
        """``dataclasses.replace`` that rejects unknown field names (typos raise)."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise TypeError(f"PO4NCPAConfig has no field(s) {unknown}; known: {sorted(names)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PO4NCPAConfig":
        data = dict(data)
        for name, default in _RETIRED_FIELDS.items():  # fields of earlier versions
            if name in data and data.pop(name) != default:
                raise ValueError(f"checkpoint config uses the retired option {name}; "
                                 f"only {default!r} is supported by this version")
        return cls().replace(**data)

    @classmethod
    def field_docs(cls) -> dict[str, str]:
        """Field name -> its docstring (parsed from the source)."""
        return _FIELD_DOCS

    def describe(self) -> str:
        """Markdown table of the values (written once to TensorBoard as text)."""
        rows = ["| field | value | meaning |", "|---|---|---|"]
        for f in dataclasses.fields(self):
            doc = _FIELD_DOCS.get(f.name, "").replace("\n", " ").replace("|", "/")
            rows.append(f"| {f.name} | {getattr(self, f.name)!r} | {doc} |")
        return "\n".join(rows)


#: options that existed in earlier development versions, with the only value still supported
_RETIRED_FIELDS: dict[str, Any] = {"dyn_output": "direct"}


PRESETS: dict[str, PO4NCPAConfig] = {
    "paper": PO4NCPAConfig(),
    # measured on NCPA-StaticSI-v0 with 30 minutes on one core of this project's 2-core CPU
    # (package README): a short warm-up and a dynamics pre-fit replace the paper's 4000
    # warm-up episodes; the three penalties/samplers keep the policy where the young model is
    # right (disagreement), stop weak spurious gradients from accumulating on the DM (effort)
    # and train it on the states it visits (recent starts).
    "cpu-30min": PO4NCPAConfig(warmup_episodes=500, dynamics_pretrain_iterations=1500,
                               dynamics_iterations=12, lr_dynamics=2e-3, lr_policy=3e-4,
                               dyn_joint_layers=2, disagreement_penalty=30.0,
                               action_penalty=0.2, policy_start_recent=2000),
    # beyond the paper, measured on NCPA-StaticSI-v0 with up to 2 hours of one core of this
    # project's 2-core CPU (package README): the optics-structured model (one model, no
    # bootstrap), a short random warm-up for diversity, more policy steps at the exact-model
    # benchmark's lr, a gentle refinement of the calibration. "optics-si-2h" is the shipped
    # agent's configuration (99.18 % after 115 min); "optics" adds the zonal map and the
    # straight-through stroke clip (fewer drifting episodes, 1.5x the cost of an episode).
    "optics-si-2h": PO4NCPAConfig(dynamics_model="optics", ensemble_size=1, bootstrap=False,
                                  warmup_episodes=20, dynamics_iterations=1, lr_dynamics=3e-5,
                                  policy_iterations=10, lr_policy=1e-3, policy_start_recent=2000),
}
"""Named configurations: ``"paper"`` (Table 1, the defaults), ``"cpu-30min"`` (a short CPU
budget), ``"optics-si-2h"`` and ``"optics"`` (the optics-structured model, beyond the paper);
``PRESETS[name].replace(...)`` changes single values."""
PRESETS["optics"] = PRESETS["optics-si-2h"].replace(optics_zonal_iterations=100,
                                                    optics_clip_leak=1.0)
# beyond the paper: the optics model on the dynamic envs, its state fitted per 7-frame window
# (at 10 m/s and 10 frames/s the screen moves 1 m, 2.5 % of the pupil, between frames)
PRESETS["optics-dynamic"] = PRESETS["optics-si-2h"].replace(optics_fit_window=7)
# beyond the paper: the same, the state tracked frame by frame (2-frame fits pulled towards the
# previous state). Even / odd state errors (benchmarks/research/state_fit_quality.py, shipped dynamic-SI
# model): 70 / 67 nm against 166 / 100 nm for the 7-frame windows on 20-step episodes from a flat
# DM, 49 / 38 against 209 / 100 nm in closed loop (lam 0.001: 72 / 60 and 54 / 41; 0.01: 78 / 77
# and 49 / 37)
PRESETS["optics-dynamic-tracked"] = PRESETS["optics-dynamic"].replace(optics_track_weight=0.003)


@dataclass(frozen=True)
class LatentPolicyConfig:
    """Training configuration of :class:`LatentPolicyAgent` (paper values where the paper has one)."""

    hidden: int = 256
    """Width of the actor's hidden layer (beside its linear part)."""
    actor_inputs: str = "all"
    """The state the actor sees: ``"all"`` (every modal coefficient, the extra modes beyond the
    DM's included) or ``"dm"`` (the DM modes' part only), beside the DM position."""
    lr: float = 1e-3
    """Adam learning rate of the actor at the start."""
    lr_final: float = 1e-5
    """Its value at the end of training: a cosine decay over the progress of ``learn`` (the larger
    of its episode and time fractions). The reward's cube root makes it V-shaped in the odd
    modes' error, so a constant rate leaves the command jittering by about the rate."""
    policy_iterations: int = 10
    """Actor steps per live episode."""
    batch_size: int = 256
    """Imagined roll-outs per actor step (the paper's minibatch is 64; 256 averages the cube
    root's rough gradient)."""
    horizon: tuple[int, int] = (2, 7)
    """Imagined horizon H, drawn uniformly in [low, high] per step (the paper's)."""
    grad_clip: float = 1.0
    """Gradient-norm clip of the actor steps."""
    buffer_size: int = 50_000
    """Stored (state, position) pairs, the newest kept."""
    flatten_dm_fraction: float = 0.8
    """Dynamic envs: flat DM at reset for this fraction of the episodes (or of the time limit),
    then each episode continues where the last ended (the paper's schedule)."""
    seed: int = 0
    """Seed of the actor's initialisation, the minibatches and the env resets."""

    def __post_init__(self):
        lo, hi = self.horizon
        if not 1 <= lo <= hi:
            raise ValueError(f"horizon must be (low, high) with 1 <= low <= high, got {self.horizon}")
        if self.policy_iterations < 0 or self.batch_size < 1 or self.buffer_size < 1:
            raise ValueError("policy_iterations >= 0, batch_size >= 1 and buffer_size >= 1 expected")
        if not self.lr > 0 or not self.lr_final > 0 or not self.grad_clip > 0:
            raise ValueError("lr, lr_final and grad_clip must be > 0")
        if not 0.0 <= self.flatten_dm_fraction <= 1.0:
            raise ValueError("flatten_dm_fraction must be in [0, 1]")
        if self.actor_inputs not in ("all", "dm"):
            raise ValueError(f"actor_inputs must be 'all' or 'dm', got {self.actor_inputs!r}")


def resolve_device(device: str) -> str:
    """Turn "auto" into "cuda" when available, else "cpu"."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device {device!r} requested but CUDA is not available")
    return device


def _parse_field_docs(cls: type | None = None) -> dict[str, str]:
    try:
        src = textwrap.dedent(inspect.getsource(cls or PO4NCPAConfig))
    except (OSError, TypeError):  # pragma: no cover - source not available (frozen app)
        return {}
    body = ast.parse(src).body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            if isinstance(nxt, ast.Expr) and isinstance(getattr(nxt, "value", None), ast.Constant):
                docs[node.target.id] = " ".join(str(nxt.value.value).split())
    return docs


IMITATION_TEACHERS = ("fitting", "fitting-delay")
PROBE_MODES = ("even", "all")
PROBE_SCALINGS = ("constant", "light")


@dataclass(frozen=True)
class ImitationConfig:
    """Beyond the paper: the paper's image policy trained by imitation (DAgger) of a simulation
    teacher (:mod:`po4ncpa_agent.imitation`)."""

    teacher: str = "fitting"
    """``"fitting"`` (the next frame's true residual) or ``"fitting-delay"`` (this frame's)."""
    probe_amplitude: float = 0.05
    """Action units per probe mode (0: no probe, the paper's policy)."""
    probe_modes: str = "even"
    """``"even"`` (the even radial orders: on SI the odd ones have no sign ambiguity) or
    ``"all"`` (behind a coronagraph every mode's sign is ambiguous)."""
    probe_scaling: str = "constant"
    """``"constant"`` (``+-probe_amplitude`` on every frame) or ``"light"`` (behind a
    coronagraph only): the amplitude times ``min(1, sqrt(L / L_open))``, ``L = sum(o_t^3)`` the
    newest frame's light and ``L_open`` the median light of the first recorded frames (the open
    loop), so that the probe's light follows the residual's as the loop closes (saved with the
    policy: ``Policy.probe_light``)."""
    num_envs: int = 64
    """Sub-envs of the native vector env that record the states."""
    episode_steps: int = 20
    """Steps per recorded episode (from a flat DM)."""
    rounds: int = 20
    """DAgger rounds: record, aggregate, train."""
    episodes_per_round: int = 128
    """Episodes recorded per round (in batches of ``num_envs``)."""
    beta_decay: float = 0.5
    """The teacher acts in round ``k`` with probability ``beta_decay ** k`` per step (round 0:
    the teacher alone), the student otherwise."""
    capacity: int = 200_000
    """Largest number of labelled states kept (the oldest go first)."""
    updates_per_round: int = 1000
    """Adam steps on the aggregated data after each round."""
    batch_size: int = 256
    """Labelled states per Adam step."""
    lr: float = 1e-3
    """Adam learning rate at the start; a cosine decay to ``lr_final`` over the rounds."""
    lr_final: float = 1e-5
    """Adam learning rate at the end."""
    loop_gain: float = 1.0
    """Beyond the paper (1: none): the student's command, an estimate of the residual, is
    executed times this integrator gain, in recording and in the trained policy (saved with it):
    ``dm_{t+1} = dm_t + g * pi(o_t, o_{t-1}, a_{t-1})``; the labels stay the teacher's whole
    residual. In (0, 1]."""
    teacher_defer_steps: int = 0
    """Beyond the paper (0: none): for this many first steps of each episode the teacher leaves
    the probe's modes uncorrected (what one frame from a flat DM cannot tell), in its acting
    command and its label, so that its trajectories visit the states a student makes there."""
    heads_ridge: float = 0.0
    """Beyond the paper (0: the linear heads train with the network by Adam): after each round
    the policy's linear heads (``--intensity-head``, ``--demodulated-head``) are fitted by ridge
    regression on everything labelled so far, their inputs standardised and this penalty times
    each input's variance, the target the label less the CNN's command; Adam then trains the CNN
    alone on what they leave. Adam moves a weight by about its rate per step, and behind a
    coronagraph the frames' intensities are ~1e-4, so the heads' weights need ~1e6 steps to
    reach their scale by Adam; least squares reaches it at once."""
    seed: int = 0
    """Seed of the probe's signs, the recorded episodes (reset seeds from
    ``10_000_000 * (seed + 1)``, clear of the evaluation seeds), the teacher/student draws and
    the minibatches."""

    def __post_init__(self) -> None:
        if self.teacher not in IMITATION_TEACHERS:
            raise ValueError(f"teacher must be one of {IMITATION_TEACHERS}, got {self.teacher!r}")
        if self.probe_modes not in PROBE_MODES:
            raise ValueError(f"probe_modes must be one of {PROBE_MODES}, got {self.probe_modes!r}")
        if self.probe_scaling not in PROBE_SCALINGS:
            raise ValueError(f"probe_scaling must be one of {PROBE_SCALINGS}, "
                             f"got {self.probe_scaling!r}")
        if not 0.0 <= self.probe_amplitude <= 0.5:
            raise ValueError(f"probe_amplitude must be in [0, 0.5], got {self.probe_amplitude}")
        if not 0.0 <= self.beta_decay <= 1.0:
            raise ValueError(f"beta_decay must be in [0, 1], got {self.beta_decay}")
        for name in ("num_envs", "episode_steps", "rounds", "episodes_per_round", "capacity",
                     "updates_per_round", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.heads_ridge < 0:
            raise ValueError(f"heads_ridge must be >= 0, got {self.heads_ridge}")
        if not 0 < self.lr_final <= self.lr:
            raise ValueError(f"need 0 < lr_final <= lr, got lr {self.lr}, lr_final {self.lr_final}")
        if not 0.0 < self.loop_gain <= 1.0:
            raise ValueError(f"loop_gain must be in (0, 1], got {self.loop_gain}")
        if not 0 <= self.teacher_defer_steps < self.episode_steps:
            raise ValueError(f"teacher_defer_steps must be in [0, episode_steps), got "
                             f"{self.teacher_defer_steps}")
        if self.teacher_defer_steps and not self.probe_amplitude:
            raise ValueError("teacher_defer_steps needs a probe (probe_amplitude > 0): it defers the probe's modes")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_FIELD_DOCS = _parse_field_docs()
LATENT_FIELD_DOCS = _parse_field_docs(LatentPolicyConfig)
IMITATION_FIELD_DOCS = _parse_field_docs(ImitationConfig)
"""Field name -> docstring of :class:`LatentPolicyConfig` (the ``po4ncpa train-latent`` help)."""

