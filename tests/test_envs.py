"""Gymnasium conformance of every registered NCPA env, the vector env and bad input."""

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import ncpa_gym

IDS = ncpa_gym.ENV_IDS


def rollout(env, seed, steps=5, action_seed=0):
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    out = [obs["images"].copy()]
    for _ in range(steps):
        obs, reward, *_ = env.step(rng.uniform(-0.3, 0.3, env.action_space.shape).astype(np.float32))
        out.append(obs["images"].copy())
        out.append(np.array([reward]))
    return out


def test_all_six_registered():
    assert len(IDS) == 6
    for env_id in IDS:
        assert env_id in gym.registry
        assert gym.registry[env_id].max_episode_steps == 20


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_and_sb3_checkers(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SB3 warns that float 33x33 images do not suit NatureCNN
        sb3_check_env(env.unwrapped, warn=False)


@pytest.mark.parametrize("env_id", IDS)
def test_seeding_determinism(env_id):
    a = rollout(gym.make(env_id), seed=7)
    b = rollout(gym.make(env_id), seed=7)
    c = rollout(gym.make(env_id), seed=8)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[0], c[0])


@pytest.mark.parametrize("env_id", IDS)
def test_pickle_continues_identically(env_id):
    env = gym.make(env_id)
    env.reset(seed=1)
    env.step(np.full(env.action_space.shape, 0.1, np.float32))
    clone = pickle.loads(pickle.dumps(env))
    action = np.full(env.action_space.shape, -0.2, np.float32)
    for _ in range(3):
        o1, r1, *_ = env.step(action)
        o2, r2, *_ = clone.step(action)
        np.testing.assert_array_equal(o1["images"], o2["images"])
        assert r1 == r2


@pytest.mark.parametrize("env_id", IDS)
def test_spec_json_round_trip(env_id):
    spec = gym.make(env_id, r0=60.0).spec
    again = EnvSpec.from_json(spec.to_json())
    assert again == spec
    env = gym.make(again)
    assert env.unwrapped.config.r0 == 60.0


@pytest.mark.parametrize("env_id", IDS)
def test_render_shows_image_and_phase(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    half = frame.shape[1] // 2
    assert frame[:, :half].std() > 10 and frame[:, half:].std() > 10


@pytest.mark.parametrize("env_id", ["NCPA-StaticSI-v0", "NCPA-DynamicVVC-v0"])
def test_info_keys(env_id):
    env = gym.make(env_id)
    _, info = env.reset(seed=0)
    keys = {"strehl", "residual_rms_nm", "residual_rms_control_nm", "ncpa_coeffs", "dm_coeffs", "image", "psf"}
    assert keys <= set(info)
    assert ("coronagraphic_light" in info) == ("SI" not in env_id)
    assert info["ncpa_coeffs"].shape == info["dm_coeffs"].shape == (55,)
    assert np.all(env.unwrapped.mode_indices == np.arange(4, 59))


def test_bad_actions_raise_and_leave_env_usable():
    env, twin = gym.make("NCPA-DynamicSI-v0"), gym.make("NCPA-DynamicSI-v0")
    env.reset(seed=3)
    twin.reset(seed=3)
    bad = [np.zeros(54, np.float32), np.zeros((1, 55), np.float32), np.full(55, np.nan, np.float32),
           np.full(55, np.inf, np.float32), "up"]
    for action in bad:
        with pytest.raises(ValueError):
            env.step(action)
    action = np.linspace(-0.5, 0.5, 55, dtype=np.float32)
    o1, r1, *_ = env.step(action)
    o2, r2, *_ = twin.step(action)
    np.testing.assert_array_equal(o1["images"], o2["images"])
    assert r1 == r2


def test_out_of_range_actions_are_clipped():
    env, twin = gym.make("NCPA-StaticSI-v0"), gym.make("NCPA-StaticSI-v0")
    env.reset(seed=0)
    twin.reset(seed=0)
    _, r1, _, _, i1 = env.step(np.full(55, 5.0, np.float32))
    _, r2, _, _, i2 = twin.step(np.ones(55, np.float32))
    assert r1 == r2
    np.testing.assert_allclose(i1["dm_coeffs"], env.unwrapped.z_max)


@pytest.mark.parametrize("kwargs, error", [
    ({"r0_m": 95.0}, TypeError),
    ({"r0": -1.0}, ValueError),
    ({"noise": "yes"}, ValueError),
    ({"num_modes": 0}, ValueError),
    ({"pupil_pixels": 8}, ValueError),
    ({"outer_scale": float("nan")}, ValueError),
    ({"wind_speed": 10.0}, ValueError),  # a static env has no wind
])
def test_bad_keywords_raise_at_construction(kwargs, error):
    with pytest.raises(error):
        gym.make("NCPA-StaticSI-v0", **kwargs)


def test_keywords_change_the_physics():
    env = gym.make("NCPA-DynamicPC-v0", r0=30.0, num_modes=20, noise=True, wind_speed=5.0,
                   remove_tip_tilt=False, outer_scale=100.0, pupil_pixels=48)
    cfg = env.unwrapped.config
    assert (cfg.r0, cfg.num_modes, cfg.noise, cfg.wind_speed, cfg.outer_scale, cfg.pupil_pixels) == \
        (30.0, 20, True, 5.0, 100.0, 48)
    obs, _ = env.reset(seed=0)
    assert env.action_space.shape == (20,) and obs["prev_action"].shape == (20,)
    assert np.all(env.unwrapped.mode_indices == np.arange(2, 22))  # tip/tilt kept: DM starts at Noll 2


def test_reset_options():
    static = gym.make("NCPA-StaticSI-v0")
    static.reset(seed=0)
    with pytest.raises(ValueError):
        static.reset(options={"flatten_dm": False})
    with pytest.raises(ValueError):
        static.reset(options={"flaten_dm": True})


def test_dynamic_reset_keeps_dm_and_screen():
    env = gym.make("NCPA-DynamicPC-v0")
    env.reset(seed=0)
    for _ in range(5):
        _, _, _, _, info = env.step(np.full(55, 0.05, np.float32))
    upcoming = env.unwrapped.peek_next_ncpa_coeffs()
    obs, info = env.reset(options={"flatten_dm": False})
    np.testing.assert_array_equal(info["dm_coeffs"], env.unwrapped.core.dm[0])
    assert np.abs(info["dm_coeffs"]).max() > 0
    _, _, _, _, info = env.step(np.zeros(55, np.float32))
    np.testing.assert_allclose(info["ncpa_coeffs"], upcoming)  # the same screen moved on
    _, info = env.reset()
    assert np.all(info["dm_coeffs"] == 0)


@pytest.mark.slow
def test_long_dynamic_episode_is_stable():
    env = gym.make("NCPA-DynamicSI-v0", max_episode_steps=5000)
    env.reset(seed=0)
    rms, coeffs, buffer_shape = [], [], env.unwrapped.core.flow.buffer.shape
    truncated, steps = False, 0
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(np.zeros(55, np.float32))
        steps += 1
        rms.append(info["residual_rms_nm"])
        coeffs.append(info["ncpa_coeffs"])
        assert np.isfinite(reward)
    assert steps == 5000
    assert env.unwrapped.core.flow.buffer.shape == buffer_shape
    first, last = np.median(rms[:2500]), np.median(rms[2500:])
    assert 0.6 < first / last < 1.6  # statistically stationary: no drift of the screen strength
    # Frozen flow at 1 m per frame on a 39 m pupil: consecutive frames nearly equal, frames 1000 m
    # apart unrelated (the screen never repeats).
    coeffs = np.array(coeffs)
    assert np.corrcoef(coeffs[100], coeffs[101])[0, 1] > 0.9
    far = [abs(np.corrcoef(coeffs[t], coeffs[t + 1000])[0, 1]) for t in range(0, 4000, 1000)]
    assert np.mean(far) < 0.4


@pytest.mark.slow
def test_no_memory_growth_over_a_long_episode():
    import tracemalloc

    env = gym.make("NCPA-DynamicPC-v0", max_episode_steps=5000)
    env.reset(seed=0)
    action = np.zeros(55, np.float32)
    for _ in range(200):  # warm caches and allocator pools
        env.step(action)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for _ in range(1500):
        env.step(action)
    growth = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert growth < 200_000  # bytes: nothing accumulates per step


def test_vector_env_is_native_and_matches_single_envs():
    envs = gym.make_vec("NCPA-StaticPC-v0", num_envs=3)
    assert isinstance(envs.unwrapped, ncpa_gym.NCPAVectorEnv)
    obs, infos = envs.reset(seed=10)
    singles = [gym.make("NCPA-StaticPC-v0") for _ in range(3)]
    single_obs = [env.reset(seed=10 + i)[0] for i, env in enumerate(singles)]
    rng = np.random.default_rng(0)
    for step in range(22):
        actions = rng.uniform(-0.2, 0.2, (3, 55)).astype(np.float32)
        obs, rewards, terminated, truncated, infos = envs.step(actions)
        if step == 20:  # NEXT_STEP autoreset: this step reset every sub-env
            assert np.all(rewards == 0)
            break
        for i, env in enumerate(singles):
            o, r, _, t, info = env.step(actions[i])
            np.testing.assert_allclose(obs["images"][i], o["images"], atol=2e-5)
            np.testing.assert_allclose(rewards[i], r, rtol=1e-4)
            assert truncated[i] == t
            assert infos["_strehl"][i]


@pytest.mark.slow
@pytest.mark.parametrize("env_id, kwargs", [("NCPA-DynamicSI-v0", {}), ("NCPA-DynamicPC-v0", {"noise": True}),
                                             ("NCPA-StaticVVC-v0", {})])
def test_worker_processes_match_one_batch(env_id, kwargs):
    n = 37  # workers of 12, 12 and 13 envs
    one = gym.make_vec(env_id, num_envs=n, max_episode_steps=5, **kwargs)
    sharded = gym.make_vec(env_id, num_envs=n, num_workers=3, max_episode_steps=5, **kwargs)
    assert isinstance(sharded.unwrapped.core, ncpa_gym.sharded.ShardedCore)
    pairs = [one.reset(seed=3), sharded.reset(seed=3)]
    rng = np.random.default_rng(0)
    for step in range(12):
        actions = rng.uniform(-0.3, 0.3, (n, 55)).astype(np.float32)
        if step == 7:  # some sub-envs re-seeded and reset, then a subset stepped
            mask = np.isin(np.arange(n), [0, 5, 20, 36])
            pairs = [env.reset(seed=list(range(50, 50 + n)), options={"reset_mask": mask}) for env in (one, sharded)]
            pairs = [env.unwrapped.step_envs(actions[[2, 20, 30]], [2, 20, 30]) for env in (one, sharded)]
        else:
            pairs = [env.step(actions) for env in (one, sharded)]
        (obs, *rest, infos), (obs_s, *rest_s, infos_s) = pairs
        # the cube of o = cbrt(I - I_ideal): BLAS products of another row count round differently
        np.testing.assert_allclose(obs_s["images"].astype(np.float64) ** 3, obs["images"].astype(np.float64) ** 3,
                                   atol=2e-6)
        np.testing.assert_allclose(rest_s[0], rest[0], rtol=1e-4)
        for mine, theirs in zip(rest_s[1:], rest[1:]):
            np.testing.assert_array_equal(mine, theirs)
        for key in infos:
            np.testing.assert_allclose(infos_s[key], infos[key], rtol=1e-4, atol=1e-4, err_msg=key)
    core, core_s = one.unwrapped.core, sharded.unwrapped.core
    np.testing.assert_allclose(core_s.peek_next_ncpa_coeffs(), core.peek_next_ncpa_coeffs(), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(core_s.residual_phase_nm(30), core.residual_phase_nm(30), atol=1e-2)
    np.testing.assert_allclose(core_s.screen_rad, core.screen_rad, atol=1e-5)
    sharded.close()
    with pytest.raises(RuntimeError, match="closed"):
        sharded.unwrapped.core.step(actions, None)


@pytest.mark.slow
def test_worker_processes_bad_input():
    for bad in (-1, 9, 2.0, True):
        with pytest.raises(ValueError, match="num_workers"):
            ncpa_gym.NCPAVectorEnv(8, num_workers=bad)
    envs = ncpa_gym.NCPAVectorEnv(4, preset="DynamicSI", num_workers=2)
    envs.reset(seed=0)
    with pytest.raises(TypeError, match="num_workers=0"):
        pickle.dumps(envs)
    with pytest.raises(ValueError, match="shape"):  # checked before any worker sees it
        envs.step(np.zeros((3, 55), np.float32))
    before = envs.step(np.zeros((4, 55), np.float32))[0]["images"]
    assert np.isfinite(before).all()
    envs.close()


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_sync_and_async_vector_envs(mode):
    envs = gym.make_vec("NCPA-DynamicSI-v0", num_envs=2, vectorization_mode=mode)
    obs, _ = envs.reset(seed=0)
    obs, rewards, *_ = envs.step(np.zeros((2, 55), np.float32))
    assert obs["images"].shape == (2, 2, 33, 33) and rewards.shape == (2,)
    envs.close()


def test_reward_fn_is_the_env_reward_and_differentiable():
    import torch

    env = gym.make("NCPA-StaticSI-v0")
    env.reset(seed=0)
    obs, reward, *_ = env.step(np.zeros(55, np.float32))
    images = torch.tensor(obs["images"][:1], requires_grad=True)
    value = env.unwrapped.reward_fn(images)
    assert value.shape == (1,)
    assert value.item() == pytest.approx(reward, rel=1e-5)
    value.sum().backward()
    assert torch.allclose(images.grad, -2 * images.detach())
