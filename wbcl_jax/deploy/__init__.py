"""(D) Deployment: the policy + whole-body follower as a runnable loop against MuJoCo's C engine.

See docs/deploy.md. ``interface`` is the contract (Sensors, Controller, EpisodeLog, run_episode).
"""

from wbcl_jax.deploy.interface import Controller, EpisodeLog, Sensors, run_episode

__all__ = ["Sensors", "Controller", "EpisodeLog", "run_episode"]
