from avsi_gym.envs.base import AVSIEnv
from avsi_gym.envs.dilation import DilationEnv
from avsi_gym.envs.insertion import InsertionEnv
from avsi_gym.envs.shunt_insertion import ShuntInsertionEnv

__all__ = ["AVSIEnv", "DilationEnv", "InsertionEnv", "ShuntInsertionEnv"]
