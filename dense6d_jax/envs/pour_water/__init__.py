"""The pour-water task: MJX rigid scene + PBF water, config sampling, scripted demonstrator."""

from dense6d_jax.envs.pour_water.env import Config, PourWater, State, TaskParams, default_config
from dense6d_jax.envs.pour_water import demonstrator
from dense6d_jax.envs.pour_water._scene import mjcf

__all__ = ["Config", "PourWater", "State", "TaskParams", "default_config", "demonstrator", "mjcf"]
