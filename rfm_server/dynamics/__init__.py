"""Dynamics (layer 2): navigation-frame kinematics and apparent accelerations
(:mod:`~rfm_server.dynamics.kinematics`), the 6-DOF rigid body
(:mod:`~rfm_server.dynamics.rigid_body`) and the aircraft model
(:mod:`~rfm_server.dynamics.aircraft`). Built on the frame core only.

The public names of the first two modules are re-exported here.
"""

from rfm_server.dynamics import kinematics as _kinematics
from rfm_server.dynamics import rigid_body as _rigid_body
from rfm_server.dynamics.kinematics import *  # noqa: F401,F403
from rfm_server.dynamics.rigid_body import *  # noqa: F401,F403

__all__ = [*_kinematics.__all__, *_rigid_body.__all__]
