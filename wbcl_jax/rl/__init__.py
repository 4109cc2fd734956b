"""(A) Learning: teacher (phi + pi_b), student (sigma), estimator (pi_e), trained together with PPO.

``config`` (JSON experiments), ``networks`` (Table I), ``losses`` (Brax PPO + distillation +
estimator), ``train`` (the jitted step and the loop), ``checkpoint`` (orbax, exact resume),
``policy`` (inference from a checkpoint), ``logging`` (TensorBoard + tqdm).
"""
