"""The reward of every NCPA env, as a differentiable torch function of predicted images."""

from __future__ import annotations


def reward_fn(images):
    """Reward ``-sum(o**2)`` over the last two (image) axes of ``images``, ``(..., H, W) -> (...)``.

    ``images`` are observations ``o = cbrt(PSF - PSF_ideal)`` (or a model's prediction of them).
    Works on torch tensors (differentiable) and on numpy arrays; it is the exact reward the envs
    return, so a model-based agent can optimise it without knowing which env it is on.
    """
    return -(images**2).sum((-2, -1))
