"""The NCPA envs in other RL libraries, on the same batched physics core as ``NCPAVectorEnv``.

Each module imports its library when it is imported, so ``import ncpa_gym`` needs none of them:

- :mod:`ncpa_gym.integrations.sb3`: :class:`~ncpa_gym.integrations.sb3.NCPASB3VecEnv`, a
  Stable-Baselines3 ``VecEnv`` (``make_sb3_vec_env(id, n_envs)``).
- :mod:`ncpa_gym.integrations.tianshou`: :class:`~ncpa_gym.integrations.tianshou.NCPATianshouVectorEnv`,
  a Tianshou ``BaseVectorEnv`` for its collectors.
- :mod:`ncpa_gym.integrations.torchrl`: ``make_torchrl_env(id, num_envs)``, TorchRL's ``GymWrapper``
  around the native vector env (or ``GymEnv`` for one env).

A single env needs no adapter: ``gymnasium.make(id)`` works with each library's Gymnasium
wrapper. ``docs/other_libraries.md`` has tested snippets for each.
"""
