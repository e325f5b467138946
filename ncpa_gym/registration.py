"""Registration of the six NCPA presets with Gymnasium (idempotent, run at import)."""

from __future__ import annotations

import gymnasium

from .config import PRESETS

ENV_IDS = tuple(f"NCPA-{name}-v0" for name in PRESETS)
DEFAULT_EPISODE_STEPS = 20


def register_envs() -> None:
    for name in PRESETS:
        env_id = f"NCPA-{name}-v0"
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point="ncpa_gym.env:NCPAEnv",
            vector_entry_point="ncpa_gym.vector:NCPAVectorEnv",
            max_episode_steps=DEFAULT_EPISODE_STEPS,
            kwargs={"preset": name},
        )
