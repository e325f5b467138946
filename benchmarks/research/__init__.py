"""Research diagnostics: the measurements behind the project's design choices, not user commands.

Each module is a script (``python -m benchmarks.research.NAME --help``) that measured something a
controller or a default was chosen from: the learned models' quality (``model_quality``), the
focal-plane sign ambiguity (``sign_ambiguity``), the tracked state's fit (``state_fit_quality``), a
policy trained through the exact optics (``exact_model_policy``), the state-feedback controller's
gains (``feedback_tuning``), the classical controllers' gains (``tune_classical``) and the
aberration screens' statistics (``screen_statistics``). What users run (``ncpa-bench``, the speed
benchmarks, the sweeps) is in :mod:`benchmarks` itself.
"""
