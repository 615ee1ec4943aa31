"""The robot: geometry file, kinematics of the 5-DOF positioner, workspace queries, motion profiles.

Pure computation; no I/O beyond reading the geometry file. ``ctbot.net`` builds the
simulator and the protocol on top of it (imports point downward only).
"""

from ctbot.robot.geometry import FiveBarStage, NeedleDriver, RobotGeometry, builtin_geometry, load_geometry
from ctbot.robot.kinematics import (CHOSEN_SIGNS, fk, fk_pose, guide_frame, home_joints, ik, ik_batch, ik_branches,
                                    ik_pose, inverse_condition, jacobian, joint_margins, pose_to_line,
                                    singularity_measure, task_coordinates)
from ctbot.robot.motion import TrapezoidProfile, check_path, plan_trapezoid
from ctbot.robot.workspace import DirectionCone, NearestPose, Reachability, direction_cone, nearest_reachable, reachable

__all__ = [
    "FiveBarStage", "NeedleDriver", "RobotGeometry", "builtin_geometry", "load_geometry",
    "CHOSEN_SIGNS", "fk", "fk_pose", "guide_frame", "home_joints", "ik", "ik_batch", "ik_branches", "ik_pose",
    "inverse_condition", "jacobian", "joint_margins", "pose_to_line", "singularity_measure", "task_coordinates",
    "TrapezoidProfile", "check_path", "plan_trapezoid",
    "DirectionCone", "NearestPose", "Reachability", "direction_cone", "nearest_reachable", "reachable",
]
