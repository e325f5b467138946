"""The evaluation harness against hand computations on a tiny toy env, and its JSON round trip.

The toy env follows the NCPA env contract (docs/env_contract.md) with closed-form physics, so every
summary figure of the harness can be recomputed here by hand from the same random draws.
"""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from ncpa_gym.evaluation import EvaluationResult, evaluate, radial_profile
from baselines.references import FittingDelay, Fitting, OpenLoop

GRID = (np.arange(33) - 16) / 3.0


class ToyNCPAEnv(gym.Env):
    """3 modes; PSF = Strehl at the centre pixel and a constant halo; reward -sum(residual^2)."""

    def __init__(self, dynamic=False, coronagraph=True):
        self.dynamic = dynamic
        self.coronagraph = coronagraph
        self.z_max = np.array([1.0, 2.0, 3.0])
        self.mode_indices = np.array([4, 5, 6])
        self.focal_grid_lambda_d = GRID
        n = self.z_max.size
        self.action_space = gym.spaces.Box(-1, 1, (n,), np.float32)
        self.observation_space = gym.spaces.Dict({
            "images": gym.spaces.Box(-np.inf, np.inf, (2, 33, 33), np.float32),
            "prev_action": gym.spaces.Box(-1, 1, (n,), np.float32),
        })
        self.drift = np.array([0.004, -0.003, 0.002])

    def _ncpa(self, t):
        return self.ncpa0 + (self.drift * t if self.dynamic else 0.0)

    def peek_next_ncpa_coeffs(self):
        return self._ncpa(self.t + 1)

    def _frame(self):
        ncpa = self._ncpa(self.t)
        r = ncpa - self.dm
        s = float(np.exp(-np.sum(r**2) / 10.0))
        psf = np.full((33, 33), 0.01 * (1 - s), dtype=np.float32)
        psf[16, 16] = s
        image = (0.5 * psf).astype(np.float32)
        info = {
            "strehl": float(psf.max()),
            "residual_rms_nm": float(np.sqrt(np.sum(r**2) + 4.0)),
            "residual_rms_control_nm": float(np.sqrt(np.sum(r**2))),
            "ncpa_coeffs": ncpa.copy(),
            "dm_coeffs": self.dm.copy(),
            "image": image,
            "psf": psf,
        }
        if self.coronagraph:
            info["coronagraphic_light"] = float(image.sum() / 100.0)
        obs = {"images": np.zeros((2, 33, 33), np.float32), "prev_action": self.prev.copy()}
        return obs, -float(np.sum(r**2)), info

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.ncpa0 = self.np_random.normal(size=3) * self.z_max / 3
        self.dm = np.zeros(3)
        self.prev = np.zeros(3, np.float32)
        obs, _, info = self._frame()
        return obs, info

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1, 1)
        self.dm = np.clip(self.dm + a * self.z_max, -self.z_max, self.z_max)
        self.prev = a.astype(np.float32)
        self.t += 1
        obs, reward, info = self._frame()
        return obs, reward, False, False, info


class Scripted:
    """Action k of every episode is actions[k] (to make hand computations easy)."""

    def __init__(self, actions):
        self.actions = np.asarray(actions, dtype=np.float32)
        self.k = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if episode_start is not None and bool(np.asarray(episode_start).any()):
            self.k = 0
        a = self.actions[self.k % len(self.actions)]
        self.k += 1
        return a, state


def _hand_static(env, actions, n_episodes, seed):
    """Replays the toy physics by hand: final-frame figures per episode."""
    finals, rewards, psfs = [], [], []
    for ep in range(n_episodes):
        env.reset(seed=seed + ep)
        ncpa = env.ncpa0.copy()
        dm = np.zeros(3)
        ep_rewards = []
        for a in actions:
            dm = np.clip(dm + np.clip(a, -1, 1) * env.z_max, -env.z_max, env.z_max)
            ep_rewards.append(-np.sum((ncpa - dm) ** 2))
        r = ncpa - dm
        finals.append((np.exp(-np.sum(r**2) / 10), np.sqrt(np.sum(r**2) + 4), np.sqrt(np.sum(r**2)), r))
        rewards.append(ep_rewards)
    return finals, np.array(rewards)


def test_static_metrics_match_hand_computation():
    env = ToyNCPAEnv(dynamic=False)
    actions = np.array([[0.3, -0.2, 0.1], [0.1, 0.1, -0.4], [-0.2, 0.05, 0.2]], np.float32)
    res = evaluate(Scripted(actions), env, n_episodes=5, n_steps=3, seed=7, progress=False)
    finals, rewards = _hand_static(ToyNCPAEnv(), actions.astype(np.float64), 5, 7)
    strehl = np.array([f[0] for f in finals])
    rms = np.array([f[1] for f in finals])
    rms_c = np.array([f[2] for f in finals])
    modal = np.array([f[3] for f in finals])
    assert res.protocol == "static" and res.n_episodes == 5 and res.n_steps == 3
    assert res.strehl_mean == pytest.approx(strehl.mean(), rel=1e-6)
    assert res.strehl_median == pytest.approx(np.median(strehl), rel=1e-6)
    assert res.residual_rms_nm_median == pytest.approx(np.median(rms), rel=1e-6)
    assert res.residual_rms_control_nm_median == pytest.approx(np.median(rms_c), rel=1e-6)
    assert res.residual_rms_control_nm_mean == pytest.approx(rms_c.mean(), rel=1e-6)
    assert res.reward_mean == pytest.approx(rewards[:, -1].mean(), rel=1e-6)
    assert res.return_mean == pytest.approx(rewards.sum(axis=1).mean(), rel=1e-6)
    np.testing.assert_allclose(res.modal_rms_nm, np.sqrt((modal**2).mean(axis=0)), rtol=1e-6)
    # coronagraphic light = sum(0.5 psf) / 100 at the last frame
    halo = 0.01 * (1 - strehl)
    cl = 0.5 * (strehl + halo * (33 * 33 - 1)) / 100
    assert res.coronagraphic_light_mean == pytest.approx(cl.mean(), rel=1e-5)
    # traces: reset frame + 3 step frames, rewards of the 3 steps
    assert np.shape(res.strehl) == (5, 4) and np.shape(res.reward) == (5, 3)
    np.testing.assert_allclose(res.trace("reward"), rewards, rtol=1e-6)
    # ranking by final reward
    order = np.argsort(-rewards[:, -1])
    assert (res.best_episode, res.median_episode, res.worst_episode) == (order[0], order[2], order[-1])
    # long-exposure PSF = mean of the last frames; its peak is the mean Strehl here
    le = np.asarray(res.long_exposure_psf)
    assert le[16, 16] == pytest.approx(strehl.mean(), rel=1e-6)
    assert res.strehl_long_exposure == pytest.approx(strehl.mean(), rel=1e-6)
    # contrast: annulus 0 is the centre pixel; farther annuli the halo
    assert res.separation_lambda_d[0] == 0.0
    assert res.separation_lambda_d[1] == pytest.approx(1 / 3)
    assert res.contrast_psf[0] == pytest.approx(strehl.mean(), rel=1e-6)
    np.testing.assert_allclose(res.contrast_psf[1:], halo.mean(), rtol=1e-5)
    np.testing.assert_allclose(res.contrast_image, 0.5 * np.asarray(res.contrast_psf), rtol=1e-6)


def test_dynamic_protocol_discards_first_frames():
    env = ToyNCPAEnv(dynamic=True, coronagraph=False)
    agent = FittingDelay(env, gain=0.8)
    res = evaluate(agent, env, n_steps=60, discard=20, seed=3, progress=False)
    assert res.protocol == "dynamic" and res.n_episodes == 1 and res.coronagraphic_light_mean is None
    assert res.coronagraphic_light is None
    strehl = res.trace("strehl")[0]
    assert strehl.size == 61
    assert res.strehl_mean == pytest.approx(strehl[20:].mean(), rel=1e-12)
    assert res.reward_mean == pytest.approx(res.trace("reward")[0][19:].mean(), rel=1e-12)
    # integrator with gain g on a ramp: steady-state lag drift * (1 / g) per mode
    # (c_{t+1} = c_t + g (n_t - c_t), n_{t+1} = n_t + d  ->  n_{t+1} - c_{t+1} -> d / g)
    lag = np.abs(env.drift) / 0.8
    np.testing.assert_allclose(res.modal_rms_nm, lag, rtol=1e-3)
    assert res.metadata["n_summary_frames"] == 41


def test_references_on_toy_env():
    for dynamic in (False, True):
        results = {}
        for cls in (OpenLoop, Fitting, FittingDelay):
            env = ToyNCPAEnv(dynamic=dynamic)
            results[cls.name] = evaluate(cls(env), env, n_episodes=None if dynamic else 4,
                                         n_steps=30 if dynamic else 20, discard=5, seed=1, progress=False)
        assert results["fitting"].residual_rms_control_nm_median < 1e-9
        assert results["fitting"].strehl_mean > results["open-loop"].strehl_mean
        if dynamic:
            assert results["fitting"].strehl_mean > results["fitting-delay"].strehl_mean > results["open-loop"].strehl_mean


def test_radial_profile_by_hand():
    img = np.zeros((33, 33))
    img[16, 16] = 1.0
    img[16, 17] = img[16, 15] = img[15, 16] = img[17, 16] = 2.0  # distance 1 px
    img[17, 17] = 4.0  # sqrt(2) px -> rounds to annulus 1
    sep, prof = radial_profile(img, GRID)
    assert sep[0] == 0 and prof[0] == 1.0
    # annulus 1 holds the 4 side pixels and the 4 diagonal ones (r = 1.41 px rounds to 1)
    assert prof[1] == pytest.approx((4 * 2.0 + 4.0) / 8)
    assert sep[-1] == pytest.approx(16 / 3)
    with pytest.raises(ValueError):
        radial_profile(np.zeros((10, 10)), GRID)


def test_json_round_trip_is_exact(tmp_path):
    env = ToyNCPAEnv(dynamic=False)
    res = evaluate(FittingDelay(env), env, n_episodes=3, n_steps=5, seed=0, progress=False)
    text = res.to_json()
    back = EvaluationResult.from_json(text)
    assert back == res
    assert back.to_json() == text
    assert EvaluationResult.from_dict(res.to_dict()) == res
    path = tmp_path / "r.json"
    res.to_json(str(path), indent=1)
    assert EvaluationResult.from_json(str(path)) == res
    data = json.loads(text)
    assert data["schema_version"] == 1 and isinstance(data["strehl"][0][0], float)
    with pytest.raises(ValueError):
        EvaluationResult.from_dict({**data, "bogus": 1})


def test_harness_rejects_bad_arguments():
    env = ToyNCPAEnv(dynamic=True)
    with pytest.raises(ValueError):
        evaluate(OpenLoop(env), env, n_episodes=2, n_steps=5, progress=False)
    with pytest.raises(TypeError):
        evaluate(object(), env, n_steps=5, progress=False)
    with pytest.raises(ValueError):
        evaluate(OpenLoop(env), env, protocol="weekly", n_steps=5, progress=False)
