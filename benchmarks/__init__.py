"""Benchmarks: the ``ncpa-bench`` command comparing controllers, env and agent speed, and sweeps.

:mod:`benchmarks.registry` builds any agent of the project from its name (:func:`make_agent`);
:mod:`benchmarks.research` holds the research diagnostics behind the design choices.
"""
