"""Dynamics (layer 2): navigation-frame kinematics, apparent accelerations, the 6-DOF rigid body
and the aircraft model. Built on the frame core only.
"""

from rfm_server.dynamics.body import *  # noqa: F401,F403
from rfm_server.dynamics.body import __all__  # noqa: F401
