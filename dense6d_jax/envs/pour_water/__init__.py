"""The pour-water task: MJX rigid scene + PBF water, config sampling, scripted demonstrator."""

from dense6d_jax.envs.pour_water.env import (REJECTION_RULES, Config, PourWater, State, TaskParams,
                                             default_config)
from dense6d_jax.envs.pour_water import demonstrator
from dense6d_jax.envs.pour_water._scene import mjcf

__all__ = ["REJECTION_RULES", "Config", "PourWater", "State", "TaskParams", "default_config", "demonstrator",
           "mjcf"]
