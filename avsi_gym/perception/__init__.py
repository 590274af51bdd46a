"""Rim state estimation: from rim points (or, later, camera frames) to the circle and grasp plan."""

from avsi_gym.perception.circle import Circle, fit_circle_lsq
from avsi_gym.perception.grasp import GraspPlan, plan_grasp
from avsi_gym.perception.oracle import OraclePerception, RimEstimate

__all__ = ["Circle", "fit_circle_lsq", "GraspPlan", "plan_grasp", "OraclePerception", "RimEstimate"]
