"""Dynamics (layer 2): navigation-frame kinematics and apparent accelerations
(:mod:`~rfm_server.dynamics.kinematics`), the 6-DOF rigid body
(:mod:`~rfm_server.dynamics.rigid_body`) and the aircraft model
(:mod:`~rfm_server.dynamics.aircraft`). Built on the frame core only.
"""

from rfm_server.dynamics.kinematics import (
    ApparentAcceleration,
    NavKinematics,
    angular_acceleration_body,
    apparent_acceleration,
    body_apparent_acceleration,
    frame_kinematics,
    translational_acceleration_body,
    tree_transform,
)
from rfm_server.dynamics.rigid_body import (
    ForceContext,
    ForceModel,
    RigidBody6DOF,
    RigidBodyState,
    Trajectory,
    combine_forces,
    point_mass_gravity,
)

__all__ = [
    "NavKinematics",
    "ApparentAcceleration",
    "frame_kinematics",
    "apparent_acceleration",
    "body_apparent_acceleration",
    "translational_acceleration_body",
    "angular_acceleration_body",
    "tree_transform",
    "RigidBodyState",
    "ForceContext",
    "Trajectory",
    "RigidBody6DOF",
    "ForceModel",
    "point_mass_gravity",
    "combine_forces",
]
