"""The envs as other RL libraries use them, run for real: TorchRL, Stable-Baselines3, Tianshou,
Gymnasium's own vector envs; and the snippets of docs/other_libraries.md."""

import functools
import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import ncpa_gym

DOC = Path(__file__).resolve().parents[1] / "docs" / "other_libraries.md"


# -- construction errors and actions -----------------------------------------------------------
@pytest.mark.parametrize("make", [lambda **kw: gym.make("NCPA-DynamicPC-v0", **kw),
                                  lambda **kw: gym.make_vec("NCPA-DynamicPC-v0", num_envs=2, **kw)])
def test_unknown_keyword_is_pythons_own_type_error(make):
    with pytest.raises(TypeError, match=r"__init__\(\) got an unexpected keyword argument 'frameskip'") as err:
        make(frameskip=1)
    assert "r0" in str(err.value) and "wind_speed" in str(err.value)  # still names the valid ones


@pytest.mark.parametrize("vector", [False, True])
def test_actions_are_checked_not_cast(vector):
    env = gym.make_vec("NCPA-StaticSI-v0", num_envs=2) if vector else gym.make("NCPA-StaticSI-v0")
    shape = env.action_space.shape
    env.reset(seed=0)
    for bad, word in [(np.zeros(shape, bool), "bool"), (np.zeros(shape, complex), "complex"),
                      (None, "None"), ([None] * shape[-1] if not vector else [[None] * 55] * 2, "object")]:
        with pytest.raises(ValueError, match=word):
            env.step(bad)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.full(shape, np.inf))
    twin = gym.make_vec("NCPA-StaticSI-v0", num_envs=2) if vector else gym.make("NCPA-StaticSI-v0")
    twin.reset(seed=0)
    huge = np.full(shape, 1e300)  # finite float64, far beyond float32: clipped to +1, not inf
    huge[..., ::2] = -1e300
    ones = np.ones(shape, np.float32)
    ones[..., ::2] = -1
    o1, r1, *_ = env.step(huge)
    o2, r2, *_ = twin.step(ones)
    np.testing.assert_array_equal(o1["images"], o2["images"])
    np.testing.assert_array_equal(r1, r2)
    o1, r1, *_ = env.step(np.zeros(shape, np.int64))  # integers are real numbers
    o2, r2, *_ = twin.step(np.zeros(shape, np.float32))
    np.testing.assert_array_equal(r1, r2)


# -- autoreset modes against Gymnasium's SyncVectorEnv ------------------------------------------
def assert_images_close(ours, ref):
    """Observations o = cbrt(I - I_ideal) agree where the intensities I do (float32 batched GEMMs
    round differently from single ones; the cube root magnifies that near I = I_ideal)."""
    np.testing.assert_allclose(np.asarray(ours, np.float64) ** 3, np.asarray(ref, np.float64) ** 3, atol=2e-6)


def assert_infos_equal(ours, ref):
    assert set(ours) == set(ref)
    for key, value in ref.items():
        if key == "final_obs":
            for mine, theirs in zip(ours[key], value):
                assert (mine is None) == (theirs is None)
                if theirs is not None:
                    assert_images_close(mine["images"], theirs["images"])
        elif key == "final_info":
            assert_infos_equal(ours[key], value)
        else:
            np.testing.assert_allclose(ours[key], value, rtol=1e-4, atol=1e-5, err_msg=key)


@pytest.mark.parametrize("env_id, kwargs", [("NCPA-StaticSI-v0", {}),
                                            pytest.param("NCPA-DynamicPC-v0", {"noise": True}, marks=pytest.mark.slow)])
@pytest.mark.parametrize("mode", list(AutoresetMode))
def test_autoreset_modes_match_sync_vector_env(env_id, kwargs, mode):
    n, length = 3, 4
    ours = gym.make_vec(env_id, num_envs=n, max_episode_steps=length, autoreset_mode=mode.name, **kwargs)
    ref = gym.make_vec(env_id, num_envs=n, max_episode_steps=length, vectorization_mode="sync",
                       vector_kwargs={"autoreset_mode": mode}, **kwargs)
    assert isinstance(ours, ncpa_gym.NCPAVectorEnv)
    assert ours.autoreset_mode == ours.metadata["autoreset_mode"] == ref.autoreset_mode == mode
    (o1, i1), (o2, i2) = ours.reset(seed=7), ref.reset(seed=7)
    assert_images_close(o1["images"], o2["images"])
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(10):
        actions = rng.uniform(-0.3, 0.3, (n, 55)).astype(np.float32)
        mine, theirs = ours.step(actions), ref.step(actions)
        assert_images_close(mine[0]["images"], theirs[0]["images"])
        np.testing.assert_array_equal(mine[0]["prev_action"], theirs[0]["prev_action"])
        np.testing.assert_allclose(mine[1], theirs[1], rtol=1e-4, atol=1e-6)
        np.testing.assert_array_equal(mine[2], theirs[2])
        np.testing.assert_array_equal(mine[3], theirs[3])
        assert_infos_equal(mine[4], theirs[4])
        if mode == AutoresetMode.DISABLED and mine[3].any():
            with pytest.raises(RuntimeError, match="reset_mask"):
                ours.step(actions)
            mask = mine[3].copy()
            mask[0] = False  # reset only some of them
            if mask.any():
                (o1, i1), (o2, i2) = ours.reset(options={"reset_mask": mask}), ref.reset(options={"reset_mask": mask})
                assert_images_close(o1["images"], o2["images"])
                assert_infos_equal(i1, i2)
            full = ~mask & mine[3]
            (o1, i1), (o2, i2) = ours.reset(options={"reset_mask": full}), ref.reset(options={"reset_mask": full})
            assert_images_close(o1["images"], o2["images"])
            resets += 1
    assert mode != AutoresetMode.DISABLED or resets == 2


def test_autoreset_mode_names_and_bad_values():
    for name in ("SAME_STEP", "same_step", "SameStep", AutoresetMode.SAME_STEP):
        assert gym.make_vec("NCPA-StaticSI-v0", num_envs=1, autoreset_mode=name).autoreset_mode == AutoresetMode.SAME_STEP
    assert gym.make_vec("NCPA-StaticSI-v0", num_envs=1).autoreset_mode == AutoresetMode.NEXT_STEP
    with pytest.raises(ValueError, match="autoreset_mode"):
        gym.make_vec("NCPA-StaticSI-v0", num_envs=1, autoreset_mode="sometimes")
    envs = ncpa_gym.make_vec("NCPA-StaticSI-v0", 2, vector_kwargs={"autoreset_mode": AutoresetMode.DISABLED})
    assert isinstance(envs, ncpa_gym.NCPAVectorEnv) and envs.autoreset_mode == AutoresetMode.DISABLED
    with pytest.raises(TypeError, match="unexpected keyword argument 'observation_mode'"):
        ncpa_gym.make_vec("NCPA-StaticSI-v0", 2, vector_kwargs={"observation_mode": "same"})


# -- TorchRL ------------------------------------------------------------------------------------
@pytest.fixture
def torchrl_spawn():
    """TorchRL sets "spawn" as the global multiprocessing start method when first imported; run its
    tests under it and put back the start method the rest of this worker's tests had."""
    import multiprocessing

    before = multiprocessing.get_start_method(allow_none=True)
    import torchrl  # noqa: F401

    multiprocessing.set_start_method("spawn", force=True)
    yield
    multiprocessing.set_start_method(before, force=True)


@pytest.mark.integration
@pytest.mark.parametrize("env_id", ncpa_gym.ENV_IDS)
def test_torchrl_gym_env_every_id(env_id, torchrl_spawn):
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv(env_id, max_episode_steps=3)
    check_env_specs(env)
    rollout = env.rollout(4, break_when_any_done=False)
    assert rollout.batch_size == (4,) and rollout["next", "truncated"][2].all()
    assert rollout["next", "images"].shape == (4, 2, 33, 33)


@pytest.mark.integration
def test_torchrl_num_envs_serial_and_parallel(torchrl_spawn):
    from torchrl.envs import GymEnv, ParallelEnv, SerialEnv
    from torchrl.envs.utils import check_env_specs

    # Worker processes are spawned: "ncpa_gym:ID" makes Gymnasium import ncpa_gym (and so register
    # the ids) in each of them.
    for env in (GymEnv("ncpa_gym:NCPA-StaticSI-v0", num_envs=2),
                SerialEnv(2, lambda: GymEnv("NCPA-DynamicPC-v0")),
                ParallelEnv(2, functools.partial(GymEnv, "ncpa_gym:NCPA-StaticSI-v0"))):
        check_env_specs(env)
        assert env.rollout(3).batch_size == (2, 3)
        env.close()


@pytest.mark.integration
@pytest.mark.parametrize("mode", ["DISABLED", "SAME_STEP"])
def test_torchrl_on_the_native_vector_env(mode, torchrl_spawn):
    import gymnasium
    from torchrl.envs import GymWrapper
    from torchrl.envs.utils import check_env_specs

    from ncpa_gym.integrations.torchrl import make_torchrl_env

    env = make_torchrl_env("NCPA-DynamicSI-v0", num_envs=4, max_episode_steps=3) if mode == "DISABLED" else \
        GymWrapper(gymnasium.make_vec("NCPA-DynamicSI-v0", num_envs=4, max_episode_steps=3, autoreset_mode=mode))
    check_env_specs(env)
    rollout = env.rollout(7, break_when_any_done=False)
    assert rollout.batch_size == (4, 7)
    truncated = rollout["next", "truncated"][..., 0]
    assert truncated[:, 2].all() and truncated[:, 5].all() and truncated.sum() == 8
    images, next_images = rollout["images"], rollout["next", "images"]
    # the step after an ending one starts a new episode (o_{t-1} = o_t at a reset)
    assert (images[:, 3, 0] == images[:, 3, 1]).all() and not (images[:, 3, 0] == next_images[:, 2, 0]).all()
    if mode == "DISABLED":  # TorchRL resets itself: "next" of an ending step is its true last frame
        assert (next_images[:, 2, 1] == images[:, 2, 0]).all()
    # (with SAME_STEP, TorchRL 0.14 infers the final-observation keys from a rollout without an
    # episode end, finds none, and leaves "next" of an ending step zero: DISABLED is its mode)


# -- Stable-Baselines3 ---------------------------------------------------------------------------
@pytest.mark.integration
def test_sb3_adapter_matches_dummy_vec_env():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecEnv

    from ncpa_gym.integrations.sb3 import make_sb3_vec_env

    ours = make_sb3_vec_env("NCPA-DynamicSI-v0", n_envs=3, seed=5, max_episode_steps=4)
    ref = make_vec_env("NCPA-DynamicSI-v0", n_envs=3, seed=5, env_kwargs={"max_episode_steps": 4})
    assert isinstance(ours, VecEnv)
    o1, o2 = ours.reset(), ref.reset()
    assert_images_close(o1["images"], o2["images"])
    rng = np.random.default_rng(1)
    for _ in range(9):
        actions = rng.uniform(-0.3, 0.3, (3, 55)).astype(np.float32)
        (o1, r1, d1, i1), (o2, r2, d2, i2) = ours.step(actions), ref.step(actions)
        assert_images_close(o1["images"], o2["images"])
        np.testing.assert_allclose(r1, r2, rtol=1e-4)
        np.testing.assert_array_equal(d1, d2)
        assert r1.dtype == r2.dtype and d1.dtype == d2.dtype
        for mine, theirs in zip(i1, i2):
            assert set(mine) == set(theirs)
            assert mine["TimeLimit.truncated"] == theirs["TimeLimit.truncated"]
            np.testing.assert_allclose(mine["strehl"], theirs["strehl"], rtol=1e-4)
            if "terminal_observation" in theirs:
                np.testing.assert_allclose(mine["terminal_observation"]["images"],
                                           theirs["terminal_observation"]["images"], atol=3e-5)
                assert mine["episode"]["l"] == theirs["episode"]["l"] == 4
                np.testing.assert_allclose(mine["episode"]["r"], theirs["episode"]["r"], rtol=1e-4)
    assert ours.env_is_wrapped(gym.Wrapper) == [False] * 3
    assert ours.get_attr("z_max")[0].shape == (55,)


@pytest.mark.integration
def test_sb3_ppo_trains_on_the_adapter():
    from stable_baselines3.common.vec_env import VecMonitor

    from baselines.sb3 import make_model, make_vec_env
    from ncpa_gym.integrations.sb3 import NCPASB3VecEnv

    venv = make_vec_env("NCPA-StaticPC-v0", n_envs=8, seed=0)  # what ncpa-sb3 train builds for PPO
    assert isinstance(venv, VecMonitor) and isinstance(venv.venv, NCPASB3VecEnv)
    model = make_model("ppo", venv, seed=0, n_steps=32, batch_size=128, n_epochs=1)
    model.learn(320)
    assert model.num_timesteps >= 320 and len(model.ep_info_buffer) >= 8
    assert all(info["l"] == 20 for info in model.ep_info_buffer)


# -- Tianshou ------------------------------------------------------------------------------------
@pytest.mark.integration
def test_tianshou_collector_on_the_adapter():
    pytest.importorskip("tianshou")  # the test extra installs it on Python >= 3.11 (what it needs)
    from tianshou.algorithm.algorithm_base import RandomActionPolicy
    from tianshou.data import Collector, VectorReplayBuffer

    from ncpa_gym.integrations.tianshou import NCPATianshouVectorEnv

    envs = NCPATianshouVectorEnv("NCPA-DynamicSI-v0", num_envs=4, max_episode_steps=5)
    assert len(envs) == 4 and envs.action_space[0].shape == (55,)
    collector = Collector(RandomActionPolicy(envs.action_space[0]), envs, VectorReplayBuffer(400, 4))
    collector.reset(gym_reset_kwargs={"seed": 0})
    stats = collector.collect(n_episode=6)  # uneven: the collector steps only some sub-envs at the end
    assert stats.n_collected_episodes == 6 and set(stats.lens) == {5}
    stats = collector.collect(n_step=40)
    assert stats.n_collected_steps == 40
    buffer = collector.buffer
    assert buffer.obs.images.shape[1:] == (2, 33, 33)
    data = buffer[buffer.sample_indices(0)]
    # every stored transition is the env's own: reward = -sum(o_{t+1}^2), o_{t+1} fed back as o_t
    np.testing.assert_allclose(data.rew, -np.square(data.obs_next.images[:, 0]).sum((1, 2)), rtol=1e-5)
    np.testing.assert_array_equal(data.obs_next.images[:, 1], data.obs.images[:, 0])
    np.testing.assert_array_equal(data.obs_next.prev_action, data.act)
    assert data.truncated.sum() >= 4 and not data.terminated.any()


@pytest.mark.integration
def test_tianshou_adapter_reproduces_single_envs():
    pytest.importorskip("tianshou")
    from ncpa_gym.integrations.tianshou import NCPATianshouVectorEnv

    envs = NCPATianshouVectorEnv("NCPA-StaticSI-v0", num_envs=3, max_episode_steps=3)
    obs, info = envs.reset(seed=4)
    singles = [gym.make("NCPA-StaticSI-v0", max_episode_steps=3) for _ in range(3)]
    for i, env in enumerate(singles):
        np.testing.assert_allclose(obs.images[i], env.reset(seed=4 + i)[0]["images"], atol=3e-5)
    action = np.full((2, 55), 0.1, np.float32)
    obs, rew, term, trunc, info = envs.step(action, [2, 0])  # a subset, out of order
    assert [i["env_id"] for i in info] == [2, 0]
    for j, i in enumerate([2, 0]):
        o, r, *_ = singles[i].step(action[j])
        np.testing.assert_allclose(obs.images[j], o["images"], atol=3e-5)
        np.testing.assert_allclose(rew[j], r, rtol=1e-4)


# -- the docs page -------------------------------------------------------------------------------
@pytest.mark.integration
def test_docs_snippets_run(torchrl_spawn):
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) >= 6
    namespace: dict = {}
    try:
        import tianshou  # noqa: F401
    except ImportError:  # Python 3.10: no Tianshou 2 (the test extra leaves it out there)
        blocks = [block for block in blocks if "tianshou" not in block]
    for block in blocks:
        exec(compile(block, str(DOC), "exec"), namespace)  # noqa: S102 - the page's own examples
