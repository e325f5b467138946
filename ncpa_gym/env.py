"""The single NCPA environment: a Gymnasium view of a physics core with a batch of one."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ._blas import single_blas_thread
from .bench_errors import BenchErrors
from .config import PRESETS, NCPAConfig
from .core import PhysicsCore
from .render import render_frame
from .reward import reward_fn as _reward_fn

#: config fields that the env id names (NCPA-{Static|Dynamic}{SI|PC|VVC}-v0): not changeable by keyword
FIXED_BY_ID = ("dynamic", "focal_plane")
OBSERVATION_BOUND = 2.0  # |o| <= cbrt(max normalised intensity) ~ 1; the bound leaves room for noise


def make_config(preset: str, overrides: dict[str, Any],
                caller: str = "NCPAEnv.__init__") -> tuple[NCPAConfig, BenchErrors]:
    """The preset's config with user keywords applied, and the bench errors among them (unknown
    keywords raise a TypeError, bad values a ValueError)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown NCPA preset {preset!r}; expected one of {sorted(PRESETS)}")
    for key in FIXED_BY_ID:  # the id names them: a keyword may repeat them, never contradict them
        if key in overrides and overrides[key] != getattr(PRESETS[preset], key):
            matching = [name for name, cfg in PRESETS.items()
                        if all(getattr(cfg, k) == overrides.get(k, getattr(PRESETS[preset], k)) for k in FIXED_BY_ID)]
            hint = f"; make NCPA-{matching[0]}-v0 instead" if matching else ""
            raise ValueError(f"{key}={overrides[key]!r} contradicts NCPA-{preset}-v0 (its {key} is "
                             f"{getattr(PRESETS[preset], key)!r}){hint}")
    names = BenchErrors.field_names()
    config = PRESETS[preset].replace(caller, names, **{k: v for k, v in overrides.items() if k not in names})
    return config, BenchErrors(**{k: v for k, v in overrides.items() if k in names})


def make_spaces(config: NCPAConfig, focal_shape) -> tuple[spaces.Dict, spaces.Box]:
    n = config.num_modes
    observation_space = spaces.Dict({
        "images": spaces.Box(-OBSERVATION_BOUND, OBSERVATION_BOUND, (2, *focal_shape), np.float32),
        "prev_action": spaces.Box(-1.0, 1.0, (n,), np.float32),
    })
    return observation_space, spaces.Box(-1.0, 1.0, (n,), np.float32)


def validate_actions(actions, shape: tuple[int, ...]) -> np.ndarray:
    """Checked float32 copy of ``actions`` clipped to [-1, 1]; raises ValueError, changing nothing.

    Accepts real numeric arrays (any integer or float dtype, lists of numbers, CPU tensors). Rejects
    ``None``, bool, complex, strings and objects instead of casting them, and NaN or inf. Finite
    values beyond float32's range are clipped like any other out-of-range action (the clip is done
    in the input's precision, before the cast).
    """
    if actions is None:
        raise ValueError(f"action is None; expected a real numeric array of shape {shape}")
    try:
        array = np.asarray(actions)
    except (TypeError, ValueError) as error:
        raise ValueError(f"action must be a real numeric array of shape {shape}: {error}") from None
    if array.dtype.kind not in "iuf":
        kind = {"b": "bool", "c": "complex", "O": "object (None or non-numbers)", "U": "string",
                "S": "bytes"}.get(array.dtype.kind, str(array.dtype))
        raise ValueError(f"action must be a real numeric array of shape {shape}, got dtype {array.dtype} "
                         f"({kind}); it is not cast")
    if array.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {array.shape}")
    if array.dtype.kind == "f":
        if array.size and np.minimum.reduce(array, axis=None) >= -1.0 \
                and np.maximum.reduce(array, axis=None) <= 1.0:  # in range (NaN fails both)
            return array.astype(np.float32, copy=True)
        if not np.isfinite(array).all():
            raise ValueError("action contains NaN or inf")
    return np.clip(array, -1.0, 1.0).astype(np.float32)


def parse_reset_options(options: dict | None, dynamic: bool, vector: bool = False) -> bool:
    """``flatten_dm`` from reset options (default True); options that are not a dict raise a
    TypeError, unknown options a ValueError (``reset_mask`` is known to the vector env only)."""
    supported = "'flatten_dm', 'reset_mask'" if vector else "'flatten_dm'"
    if options is not None and not isinstance(options, Mapping):
        raise TypeError(f"reset options must be a dict (supported keys: {supported}), e.g. "
                        f"options={{'flatten_dm': False}}; got {type(options).__name__} {options!r}")
    options = dict(options or {})
    flatten = options.pop("flatten_dm", True)
    if vector:
        options.pop("reset_mask", None)  # Gymnasium's vector-env partial reset, handled by the caller
    elif "reset_mask" in options:
        raise ValueError("reset_mask is an option of the vector env (gymnasium.make_vec); a single env "
                         "resets its one episode: supported option: 'flatten_dm'")
    if options:
        raise ValueError(f"unknown reset option(s) {sorted(options)}; supported: {supported}")
    if not isinstance(flatten, (bool, np.bool_)):
        raise ValueError(f"flatten_dm must be a bool, got {flatten!r}")
    if not flatten and not dynamic:
        raise ValueError("flatten_dm=False continues an evolving screen; it needs a dynamic env")
    return bool(flatten)


class PhysicsFacts:
    """Read-only facts of the physics core that agents, references and metrics use."""

    core: PhysicsCore

    @property
    def dynamic(self) -> bool:
        return self.core.config.dynamic

    @property
    def z_max(self) -> np.ndarray:
        return self.core.z_max

    @property
    def mode_indices(self) -> np.ndarray:
        return self.core.mode_indices

    @property
    def focal_grid_lambda_d(self) -> np.ndarray:
        return self.core.optics.focal_coords

    @property
    def ideal_image(self) -> np.ndarray:
        return self.core.ideal_image


class NCPAEnv(PhysicsFacts, gym.Env):
    """Focal-plane control of non-common-path aberrations (NCPA) with a modal deformable mirror.

    ## Description
    A telescope (D = 39.3 m, or the ELT pupil for the vortex envs) images a star at 11 um
    through NCPA: von Karman phase screens (r0 = 95 m, L0 = 500 m) that are static (a fresh
    screen per episode) or move in frozen flow (10 m/s, 10 Hz frames). A modal DM of 55 Zernike
    modes corrects them from the focal-plane images alone (the paper's PO4NCPA setting).
    Optics are built with HCIPy; see ``ncpa_gym.optics`` and ``ncpa_gym.core`` for the physics.

    ## Action Space
    ``Box(-1, 1, (num_modes,), float32)``: a residual command in units of z_max, 3 standard
    deviations of each mode's NCPA coefficient. The DM command becomes
    ``c <- clip(c + a * z_max, -z_max, z_max)``. Actions outside [-1, 1] are clipped; an action of
    the wrong shape, with NaN/inf, ``None``, or of a bool or complex dtype raises ``ValueError``
    and leaves the env unchanged.

    ## Observation Space
    ``Dict(images=Box(-2, 2, (2, 33, 33)), prev_action=Box(-1, 1, (num_modes,)))``: the images
    ``(o_t, o_{t-1})`` with ``o = cbrt(PSF - PSF_ideal)``, normalised by the peak of the ideal
    non-coronagraphic PSF (``PSF_ideal``: the Airy pattern for SI, zero for PC, the unaberrated
    vortex residual for VVC), and the previous action.

    ## Rewards
    ``-sum(o_{t+1}**2)`` over the image; ``reward_fn`` is the same function on torch tensors.

    ## Starting State
    A flat DM and a fresh screen; ``o_{t-1} = o_t`` and ``prev_action = 0``. Dynamic envs accept
    ``reset(options={"flatten_dm": False})``: DM, screen and last images carry over.

    ## Episode End
    Never terminates; truncation at ``max_episode_steps`` (20 by default) by the TimeLimit wrapper.

    ## Arguments
    Every field of :class:`ncpa_gym.config.NCPAConfig` is a keyword of ``gymnasium.make``:
    ``r0``, ``outer_scale``, ``wind_speed``, ``num_modes``, ``noise``, ``remove_tip_tilt``,
    ``pupil_pixels``, ... ; plus ``render_mode="rgb_array"``. The id fixes ``dynamic`` and
    ``focal_plane`` (``FIXED_BY_ID``): a value that contradicts it raises ``ValueError``
    (``gymnasium.make("NCPA-StaticSI-v0", dynamic=True)``: make ``NCPA-DynamicSI-v0`` instead). So is every field of
    :class:`ncpa_gym.bench_errors.BenchErrors` (``dm_gain_error``, ``dm_shift``, ``bandwidth``,
    ``extra_delay``, ...: an instrument that differs from its design, all off by default; the
    env's ``config``, ``core.optics`` and ``core.dm_modes_rad`` stay the design, the errors are
    ``bench_errors``).

    ## Info
    ``strehl``, ``coronagraphic_light`` (PC, VVC), ``residual_rms_nm``,
    ``residual_rms_control_nm``, ``ncpa_coeffs`` and ``dm_coeffs`` (nm, Noll-normalised), and the
    noiseless ``image`` and ``psf``, all for the frame just observed.

    ## Version History
    * v0: initial release.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    reward_fn = staticmethod(_reward_fn)

    def __init__(self, preset: str = "StaticSI", render_mode: str | None = None, **overrides):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.config, self.bench_errors = make_config(preset, overrides)
        self.preset = preset
        self.render_mode = render_mode
        self.core = PhysicsCore(self.config, batch_size=1, bench_errors=self.bench_errors)
        self.metadata = {**self.metadata, "render_fps": self.config.frame_rate}
        self.observation_space, self.action_space = make_spaces(self.config, self.core.focal_shape)
        self._has_reset = False

    def peek_next_ncpa_coeffs(self) -> np.ndarray:
        """NCPA coefficients (nm) of the frame the next ``step`` observes (an oracle for references)."""
        return self.core.peek_next_ncpa_coeffs()[0]

    def _observation(self) -> dict[str, np.ndarray]:
        return {"images": self.core.images[0].copy(), "prev_action": self.core.prev_action[0].copy()}

    def _info(self) -> dict[str, Any]:
        return {key: value[0].copy() if value.ndim > 1 else value.item(0)
                for key, value in self.core.metrics.items()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        flatten = parse_reset_options(options, self.config.dynamic)
        if not flatten and not self._has_reset:
            raise ValueError("flatten_dm=False continues the previous episode; call reset() first")
        super().reset(seed=seed)
        with single_blas_thread():
            self.core.reset(None, [self.np_random], flatten_dm=flatten)
        self._has_reset = True
        return self._observation(), self._info()

    def step(self, action):
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        action = validate_actions(action, self.action_space.shape)
        with single_blas_thread():
            reward = self.core.step(action[None], [self.np_random])
        return self._observation(), float(reward[0]), False, False, self._info()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if not self._has_reset:
            raise RuntimeError("call reset() before render()")
        return render_frame(self.core.metrics["image"][0], self.core.residual_phase_nm(0))
