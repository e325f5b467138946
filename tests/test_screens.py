"""NCPA phase screens: moving screens keep the static screens' statistics, and move by frozen flow.

Small pupils (24 px) and fast winds keep these to seconds; ``benchmarks/research/screen_statistics.py``
measures the same on the default envs (500 static screens, 5000 frames).
"""

import gymnasium as gym
import numpy as np
import pytest
from scipy import ndimage

import ncpa_gym  # noqa: F401  (registers the envs)
from ncpa_gym.optics import TELESCOPE_DIAMETER

N = 24  # pupil pixels
DX = TELESCOPE_DIAMETER / N
FRAME_RATE = 10.0


def fitting_error_nm(info):
    """RMS beyond the DM modes with a flat DM: the total and control-space residuals add in quadrature."""
    return np.sqrt(np.maximum(info["residual_rms_nm"] ** 2 - info["residual_rms_control_nm"] ** 2, 0.0))


@pytest.mark.slow
def test_moving_screens_have_the_static_screens_statistics():
    """The contract (docs/env_contract.md): median RMS and fitting error of a moving screen equal the static screens', at every
    stage of a long episode (no drift once the initial screen has blown past). Before the fix the
    moving fitting error was 70-130 % too high at this pupil size (36-56 % at 48 px)."""
    envs = gym.make_vec("NCPA-StaticSI-v0", num_envs=400, pupil_pixels=N)
    _, info = envs.reset(seed=0)
    static_rms, static_fit = np.median(info["residual_rms_nm"]), np.median(fitting_error_nm(info))

    # 40 m/s at 1.64 m per pixel: 2.4 pixels per frame, a new pupil every 10 frames.
    rms, fit = [], []
    action = np.zeros(55, np.float32)
    for seed in range(2):
        env = gym.make("NCPA-DynamicSI-v0", pupil_pixels=N, wind_speed=40.0, max_episode_steps=10**6)
        env.reset(seed=seed)
        for t in range(820):
            _, _, _, _, info = env.step(action)
            if t >= 20:
                rms.append(info["residual_rms_nm"])
                fit.append(fitting_error_nm(info))
    rms, fit = np.array(rms), np.array(fit)
    # Tolerances: the spread of these figures over seeds at this size is about 3 % (pooled) and
    # 10 % (blocks of 200 frames, 780 m of flow).
    assert np.median(rms) == pytest.approx(static_rms, rel=0.08)
    assert np.median(fit) == pytest.approx(static_fit, rel=0.08)
    for block in np.split(fit, 8):
        assert np.median(block) == pytest.approx(static_fit, rel=0.25)


def flow_views(wind_speed, frames, seed=0):
    """The raw screens (before the env's piston/tip/tilt removal) of frames 1..frames."""
    env = gym.make("NCPA-DynamicSI-v0", pupil_pixels=N, wind_speed=wind_speed, max_episode_steps=10**6)
    env.reset(seed=seed)
    flow = env.unwrapped.core.flow
    action = np.zeros(55, np.float32)
    views = []
    for _ in range(frames):
        views.append(flow.pupil_view(np.array([0]))[0].astype(np.float64))
        env.step(action)
    return np.array(views)


def test_frozen_flow_shifts_the_screen_along_x_by_whole_pixels():
    """One pixel per frame: the screen k frames later is the screen now moved by k pixels along +x,
    up to a piston (the view's mean is removed)."""
    views = flow_views(DX * FRAME_RATE, 60)
    for k in (1, 3, 10):
        for t in (5, 30, 45):
            difference = views[t + k][:, k:] - views[t][:, : N - k]
            assert np.ptp(difference) < 1e-4 * np.ptp(views[t])
    # Not along -x, and the column entering at x = 0 is new (not the one that left at the far side).
    assert np.ptp(views[31][:, :-1] - views[30][:, 1:]) > 1e-2 * np.ptp(views[30])
    assert np.ptp(views[31][:, 0] - views[30][:, -1]) > 1e-2 * np.ptp(views[30])


def small_scales(screens):
    return screens[..., 2:, :] - 2 * screens[..., 1:-1, :] + screens[..., :-2, :]


def correlation(a, b):
    a, b = a - a.mean(), b - b.mean()
    return float(np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b)))


def test_frozen_flow_at_a_fractional_speed():
    """10 m/s = 0.61 pixel per frame: frame t + 5 is frame t moved by 3.05 pixels along +x (found
    by cross-correlation, and matched by an independent cubic-spline shift), and not along y."""
    views = flow_views(10.0, 120)
    lag, expected = 5, 5 * 10.0 / FRAME_RATE / DX
    t = np.arange(20, 110, 3)
    later, earlier = small_scales(views[t + lag]), small_scales(views[t])
    cx = [correlation(later[:, :, s:], earlier[:, :, : N - s]) for s in range(8)]
    j = int(np.argmax(cx))
    peak = j + 0.5 * (cx[j - 1] - cx[j + 1]) / (cx[j - 1] - 2 * cx[j] + cx[j + 1])
    assert peak == pytest.approx(expected, abs=0.15)
    cy = [correlation(later[:, max(d, 0) : N - 2 + min(d, 0), j:], earlier[:, max(-d, 0) : N - 2 + min(-d, 0), : N - j])
          for d in (-1, 0, 1)]
    assert np.argmax(cy) == 1
    moved = ndimage.shift(views[t], (0, 0, expected), order=3, mode="nearest")
    lo, hi = int(np.ceil(expected)) + 2, N - 2
    assert correlation(small_scales(views[t + lag][:, :, lo:hi]), small_scales(moved[:, :, lo:hi])) > 0.97


def test_no_wind_keeps_the_screen():
    views = flow_views(0.0, 5)
    assert np.array_equal(views[0], views[-1])
