"""Pure-JAX hierarchical QP: strict priorities over equality and inequality tasks, solved as a
cascade of bounded active-set QPs (see docs/hqp.md).

    from wbcl_jax.hqp import Task, solve, HQPResult
    res = solve([Task(A0, b0, D0, f0), Task(A1, b1, D1, f1)], warm_start=prev.warm)
"""

from .active_set import STATUS_MAX_ITER, STATUS_NUMERICAL, STATUS_OK
from .cascade import HQPResult, HQPWarmStart, default_params, empty_warm_start, solve
from .task import Task, equality_task, inequality_task

__all__ = [
    "Task", "solve", "HQPResult", "HQPWarmStart", "empty_warm_start", "default_params", "equality_task", "inequality_task",
    "STATUS_OK", "STATUS_MAX_ITER", "STATUS_NUMERICAL",
]
