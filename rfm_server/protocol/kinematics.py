"""The ``kinematics`` request on the wire: the server's answer from its tree, and the client's
rebuilding of :class:`~rfm_server.dynamics.NavKinematics` from the reply."""

from __future__ import annotations

from typing import Any

import numpy as np

from rfm_server.dynamics.kinematics import NavKinematics, frame_kinematics

__all__ = ["handle_kinematics_request", "kinematics_from_reply"]


def handle_kinematics_request(tree: Any, request: dict[str, Any]) -> dict[str, Any]:
    """Answer a ``kinematics_request`` (``schemas/kinematics_request.json``) from the tree.

    Request ``{"v": 1, "nav": str, "inertial": str, "t": float, "expressed_in"?: "nav"|"inertial"}``;
    reply ``schemas/kinematics_reply.json``: position, velocity, acceleration of ``nav``'s origin
    relative to ``inertial`` (derivatives taken in ``inertial``), angular velocity and angular
    acceleration of ``nav`` relative to ``inertial``, and ``rotation_nav2inertial``, expressed in
    ``nav``'s axes and units (default) or ``inertial``'s.

    The request has been decoded and validated by :mod:`rfm_server.protocol.codec` (finite
    numbers, known fields); the tree's errors (unknown frame, not connected, extrapolation) pass
    unchanged, for the service to send as an error reply.
    """
    t = request["t"]
    nav, inertial = request["nav"], request["inertial"]
    where = request.get("expressed_in", "nav")
    kin = frame_kinematics(tree, nav, inertial, float(t))
    frame = tree.frame(nav if where == "nav" else inertial)
    suffix = "_nav" if where == "nav" else "_inertial"
    reply = {
        "v": 1,
        "nav": nav,
        "inertial": inertial,
        "t": float(t),
        "expressed_in": where,
        "length_unit": frame.length_unit,
        "time_unit": frame.time_unit,
        "rotation_nav2inertial": kin.R_nav2inertial.tolist(),
    }
    for name in ("position", "velocity", "acceleration", "angular_velocity", "angular_acceleration"):
        reply[name] = [float(x) for x in getattr(kin, name + suffix)]
    return reply


def kinematics_from_reply(reply: dict[str, Any]) -> NavKinematics:
    """Rebuild :class:`NavKinematics` from a ``kinematics_reply`` (client side of the query).

    Both axes are filled (the rotation converts between them); the units are those of the frame
    the reply is expressed in, and ``length_ratio`` / ``time_ratio`` are 1.
    """
    R = np.asarray(reply["rotation_nav2inertial"], dtype=np.float64)
    vecs = {k: np.asarray(reply[k], dtype=np.float64) for k in
            ("position", "velocity", "acceleration", "angular_velocity", "angular_acceleration")}
    if reply.get("expressed_in", "nav") == "nav":
        nav_side = vecs
        in_side = {k: R @ x for k, x in vecs.items()}
    else:
        in_side = vecs
        nav_side = {k: R.T @ x for k, x in vecs.items()}
    return NavKinematics(
        reply["nav"],
        reply["inertial"],
        float(reply["t"]),
        R,
        nav_side["position"],
        nav_side["velocity"],
        nav_side["acceleration"],
        nav_side["angular_velocity"],
        nav_side["angular_acceleration"],
        in_side["position"],
        in_side["velocity"],
        in_side["acceleration"],
        in_side["angular_velocity"],
        in_side["angular_acceleration"],
    )
