"""wbcl_jax: whole-body constrained learning for legged locomotion, in JAX.

Blocks mirror the paper's diagram: ``rl`` (teacher/student/estimator), ``follower``
(whole-body follower), ``hqp`` (hierarchical optimisation), ``deploy``.
"""

__version__ = "0.1.0"

from . import _xla_cpu

_xla_cpu.apply()   # before any compile: see _xla_cpu.py
