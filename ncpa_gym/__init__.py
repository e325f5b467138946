"""Gymnasium environments for focal-plane control of non-common-path aberrations (NCPA).

``import ncpa_gym`` registers ``NCPA-{Static,Dynamic}{SI,PC,VVC}-v0``::

    env = gymnasium.make("NCPA-DynamicPC-v0", r0=30.0)
    envs = gymnasium.make_vec("NCPA-StaticSI-v0", num_envs=64)
    envs = gymnasium.make_vec("NCPA-StaticSI-v0", num_envs=64, autoreset_mode="SAME_STEP")
    env = gymnasium.make("NCPA-StaticSI-v0", dm_gain_error=0.05, bandwidth=0.1)  # bench errors

Adapters for Stable-Baselines3, Tianshou and TorchRL on the same batched core are in
:mod:`ncpa_gym.integrations`. What a bench has calibrated (the optics a controller may know, never
the aberration) is :class:`BenchCalibration` (:mod:`ncpa_gym.calibration`); the paper's evaluation
protocols, which score any agent with SB3's ``predict``, are :mod:`ncpa_gym.evaluation`.
"""

from .bench_errors import BenchErrors
from .calibration import BenchCalibration
from .config import PRESETS, NCPAConfig
from .env import NCPAEnv
from .registration import ENV_IDS, register_envs
from .reward import reward_fn
from .vector import NCPAVectorEnv, make_vec

register_envs()

__all__ = ["ENV_IDS", "PRESETS", "BenchCalibration", "BenchErrors", "NCPAConfig", "NCPAEnv", "NCPAVectorEnv", "make_vec", "reward_fn", "register_envs"]
__version__ = "0.1.0"
