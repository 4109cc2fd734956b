"""The MJX hexapod environment (Brax Env API), its terrain, rewards and safety signals."""

from wbcl_jax.envs import rewards, safety, terrain
from wbcl_jax.envs.config import EnvConfig
from wbcl_jax.envs.hexapod import EST_SIZE, OBS_SIZE, PRIV_SIZE, HexapodEnv, make_env

__all__ = ["rewards", "safety", "terrain", "EnvConfig", "HexapodEnv", "make_env", "OBS_SIZE", "PRIV_SIZE", "EST_SIZE"]
