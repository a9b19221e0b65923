"""Kinematics of a navigation frame and the apparent accelerations it causes (paper eqs. 13-21).

A dynamic model integrates a vehicle's state relative to a **navigation frame** ``n`` that may
rotate and accelerate relative to an **inertial frame** ``i``. The RFM gives, from the frames'
motion models (analytic where the model is analytic, the Hermite/slerp interpolant's own
derivatives for sampled frames, never finite differences), the kinematics of ``n`` relative to
``i`` (:func:`frame_kinematics`), and the model only computes its forces and moments. The
equations below are the standard rigid-body equations in a rotating, accelerating frame; the
paper's eqs. 13-21 are these equations with its notation (``docs/design.md``, "Frame-aware dynamics").

Translation (eqs. 13, 15, 16). For a body at ``r`` with velocity ``v`` (both relative to ``n``,
derivatives taken in ``n``, ``n`` axes)::

    dv/dt|_n = F_n / m - a_app                                          (13, nav axes)
    a_app    = a_ni + alpha_ni x r + omega_ni x (omega_ni x r) + 2 omega_ni x v      (15)
               frame    Euler          centripetal                 Coriolis

and in body axes (eq. 13 as printed) ``dv_b/dt|_b = F_b/m - R_n2b a_app - omega_bn x v_b``, the
last term being eq. 16.

Rotation (eqs. 14, 17-21). ``omega_bn`` is the body's angular velocity relative to ``n`` in body
axes, ``omega_bi = omega_bn + R_n2b omega_ni`` (eqs. 19-21), ``H = I omega_bi`` (eq. 18), and
Euler's equation ``I domega_bi/dt = M - omega_bi x H`` gives (eq. 14)::

    domega_bn/dt|_b = I^-1 (M - omega_bi x H) - R_n2b alpha_ni + omega_bn x (R_n2b omega_ni)

Attitude ``q_body2nav`` (scalar first, Hamilton, active, ``x_nav = R(q) x_body``):
``dq/dt = 1/2 q ⊗ [0, omega_bn]``. The model that integrates these is
:class:`rfm_server.dynamics.rigid_body.RigidBody6DOF`.

Units: see :class:`NavKinematics`.

>>> from rfm_server.frames.motion import UniformMotion
>>> from rfm_server.frames.tree import FrameTree
>>> tree = FrameTree("eci")
>>> _ = tree.add("ecef", "eci", UniformMotion(angular_velocity=[0.0, 0.0, 7.2921159e-5]))
>>> kin = frame_kinematics(tree, "ecef", "eci", 0.0)
>>> kin.angular_velocity_nav.tolist()
[0.0, 0.0, 7.2921159e-05]
>>> app = apparent_acceleration(kin, [6378137.0, 0.0, 0.0], [0.0, 0.0, 0.0])
>>> round(float(app.centripetal[0]), 6)  # -omega^2 R, m/s^2; subtracted: the outward centrifugal
-0.033916
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from rfm_server.frames.errors import InvalidDefinitionError
from rfm_server.frames.motion import FrameState
from rfm_server.frames.transforms import StateTransform

__all__ = [
    "NavKinematics",
    "ApparentAcceleration",
    "frame_kinematics",
    "apparent_acceleration",
    "body_apparent_acceleration",
    "translational_acceleration_body",
    "angular_acceleration_body",
]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (faster than ``np.cross`` for one pair)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


@dataclass(frozen=True)
class NavKinematics:
    """Kinematics of a navigation frame ``n`` relative to an inertial frame ``i`` at time ``t``.

    Every derivative is taken in ``i`` (for the angular acceleration it does not matter:
    ``d omega/dt`` is the same seen from ``i`` or from ``n``). Each vector has shape (3,).

    Two sets of the same five vectors are held. Fields ending in ``_nav`` are expressed in
    ``n``'s axes and in the **nav-side units**; fields ending in ``_inertial`` in ``i``'s axes
    and in the **inertial-side units**. ``length_ratio`` and ``time_ratio`` relate the two, so
    that for every instance::

        position_inertial             = R_nav2inertial @ position_nav * length_ratio
        velocity_inertial             = R_nav2inertial @ velocity_nav * length_ratio * time_ratio
        acceleration_inertial         = R_nav2inertial @ acceleration_nav * length_ratio * time_ratio**2
        angular_velocity_inertial     = R_nav2inertial @ angular_velocity_nav * time_ratio
        angular_acceleration_inertial = R_nav2inertial @ angular_acceleration_nav * time_ratio**2

    Which units the two sides are in depends on where the instance comes from:

    * :func:`frame_kinematics` (the local tree): nav side in ``n``'s units (length, time), inertial
      side in ``i``'s units;
    * :meth:`scaled`: nav side in the units asked for, inertial side unchanged;
    * :func:`rfm_server.protocol.kinematics.kinematics_from_reply` (a server's reply): both sides
      in the units of the frame the reply is expressed in (its ``length_unit`` and
      ``time_unit``; ``n``'s by default), and both ratios 1.

    Attributes
    ----------
    nav, inertial : str
        Names of ``n`` and ``i``.
    t : float
        Tree time (tree time unit).
    R_nav2inertial : ndarray, shape (3, 3)
        Rotates ``n`` axes into ``i`` axes.
    position_nav, velocity_nav, acceleration_nav : ndarray, shape (3,)
        ``n``'s origin relative to ``i``'s: ``P_n^i`` (nav-side length unit), its first
        (length / time) and second (length / time^2) derivative in ``i``; ``acceleration_nav``
        is the frame-acceleration term of eq. 15.
    angular_velocity_nav, angular_acceleration_nav : ndarray, shape (3,)
        ``omega_ni`` (rad per nav-side time unit) and ``alpha_ni`` (rad per nav-side time unit^2).
    position_inertial, velocity_inertial, acceleration_inertial : ndarray, shape (3,)
        The same as the ``_nav`` ones, in ``i``'s axes and the inertial-side units.
    angular_velocity_inertial, angular_acceleration_inertial : ndarray, shape (3,)
        The same, in ``i``'s axes, rad per inertial-side time unit (squared).
    length_ratio : float
        One nav-side length unit in inertial-side length units.
    time_ratio : float
        One inertial-side time unit in nav-side time units.
    """

    nav: str
    inertial: str
    t: float
    R_nav2inertial: np.ndarray
    position_nav: np.ndarray
    velocity_nav: np.ndarray
    acceleration_nav: np.ndarray
    angular_velocity_nav: np.ndarray
    angular_acceleration_nav: np.ndarray
    position_inertial: np.ndarray
    velocity_inertial: np.ndarray
    acceleration_inertial: np.ndarray
    angular_velocity_inertial: np.ndarray
    angular_acceleration_inertial: np.ndarray
    length_ratio: float = 1.0
    time_ratio: float = 1.0

    @classmethod
    def from_transform(cls, T_nav2inertial: StateTransform, nav: str = "", inertial: str = "", t: float = 0.0) -> "NavKinematics":
        """Read the kinematics off an order-3 ``T_nav2inertial`` (the tree's analytic transform).

        The nav side comes out in ``n``'s units, the inertial side in ``i``'s (the units the
        transform maps between). Raises
        :class:`~rfm_server.frames.errors.InvalidDefinitionError` for a transform of order < 3.
        """
        if T_nav2inertial.order != 3:
            raise InvalidDefinitionError(
                f"frame kinematics need an order-3 transform, got order {T_nav2inertial.order}", field="order")
        s = FrameState.from_transform(T_nav2inertial)
        M = T_nav2inertial.matrix
        sx = T_nav2inertial.scale  # nav length unit in inertial length units
        sv = float(np.sqrt(np.einsum("ij,ij->", M[3:6, 3:6], M[3:6, 3:6]) / 3.0))
        k = sv / sx  # inertial time unit in nav time units: T_i / T_n
        sa = sv * k
        Rt = s.R.T
        return cls(
            nav=nav,
            inertial=inertial,
            t=float(t),
            R_nav2inertial=s.R,
            position_nav=Rt @ s.p / sx,
            velocity_nav=Rt @ s.v / sv,
            acceleration_nav=Rt @ s.a / sa,
            angular_velocity_nav=Rt @ s.omega / k,
            angular_acceleration_nav=Rt @ s.alpha / (k * k),
            position_inertial=s.p,
            velocity_inertial=s.v,
            acceleration_inertial=s.a,
            angular_velocity_inertial=s.omega,
            angular_acceleration_inertial=s.alpha,
            length_ratio=sx,
            time_ratio=k,
        )

    def scaled(self, length_factor: float, time_factor: float) -> "NavKinematics":
        """The same kinematics with the ``_nav`` fields in other units.

        Parameters
        ----------
        length_factor : float
            New length units per current nav-side length unit.
        time_factor : float
            New time units per current nav-side time unit.

        Returns
        -------
        NavKinematics
            ``_nav`` fields in the new units, ``_inertial`` fields unchanged, the ratios
            updated so that the relations of the class docstring still hold.
        """
        lf, tf = float(length_factor), float(time_factor)
        return NavKinematics(
            self.nav,
            self.inertial,
            self.t,
            self.R_nav2inertial,
            self.position_nav * lf,
            self.velocity_nav * (lf / tf),
            self.acceleration_nav * (lf / (tf * tf)),
            self.angular_velocity_nav / tf,
            self.angular_acceleration_nav / (tf * tf),
            self.position_inertial,
            self.velocity_inertial,
            self.acceleration_inertial,
            self.angular_velocity_inertial,
            self.angular_acceleration_inertial,
            self.length_ratio / lf,
            self.time_ratio * tf,
        )


def frame_kinematics(tree: Any, nav: str, inertial: str, t: float) -> NavKinematics:
    """Kinematics of navigation frame ``nav`` relative to ``inertial`` at tree time ``t``.

    Read off the tree's analytic order-3 transform ``T_nav2inertial`` (its blocks hold
    ``R``, ``Rdot = [omega]x R`` and ``Rddot = ([alpha]x + [omega]x^2) R``, its offset
    the position, velocity and acceleration of ``nav``'s origin), so the derivatives are those
    of the frames' motion models.

    Parameters
    ----------
    tree : FrameTree
        A :class:`~rfm_server.frames.tree.FrameTree` or anything with the same
        ``transform(target, source, t, order)`` method.
    nav, inertial : str
        Frame names.
    t : float
        Tree time (tree time unit).

    Returns
    -------
    NavKinematics
        Nav side in ``nav``'s units, inertial side in ``inertial``'s.

    Raises
    ------
    UnknownFrameError, NotConnectedError
        The tree's, unchanged.
    ExtrapolationError
        The tree's: its message names the frames asked for, the tree time with its unit, and
        the sampled frame out of its window with the unit of its sample times.
    """
    T = tree.transform(inertial, nav, t, 3)
    return NavKinematics.from_transform(T, nav, inertial, t)


# ============================================================================ apparent accelerations
@dataclass(frozen=True)
class ApparentAcceleration:
    """The terms of eq. 15 at one point, ``n`` axes and the units of the kinematics given.

    ``total = frame + euler + centripetal + coriolis``; a body's acceleration seen in ``n`` is
    ``F/m - total``.
    """

    frame: np.ndarray
    euler: np.ndarray
    centripetal: np.ndarray
    coriolis: np.ndarray
    total: np.ndarray


def apparent_acceleration(kin: NavKinematics, r_nav: ArrayLike, v_nav: ArrayLike) -> ApparentAcceleration:
    """Eq. 15: apparent acceleration of a point at ``r_nav`` moving at ``v_nav`` relative to ``n``.

    Parameters
    ----------
    kin : NavKinematics
        Of ``n`` relative to the inertial frame; its ``_nav`` fields are used.
    r_nav, v_nav : array_like, shape (3,)
        Position and velocity relative to ``n``, ``n`` axes, the nav-side units of ``kin``.

    Returns
    -------
    ApparentAcceleration
        ``frame = a_ni``, ``euler = alpha x r``, ``centripetal = omega x (omega x r)``,
        ``coriolis = 2 omega x v`` and their ``total``, each shape (3,), ``n`` axes,
        nav-side length / time^2.
    """
    r = np.asarray(r_nav, dtype=np.float64)
    v = np.asarray(v_nav, dtype=np.float64)
    w = kin.angular_velocity_nav
    frame = kin.acceleration_nav
    euler = _cross(kin.angular_acceleration_nav, r)
    centripetal = _cross(w, _cross(w, r))
    coriolis = 2.0 * _cross(w, v)
    return ApparentAcceleration(frame, euler, centripetal, coriolis, frame + euler + centripetal + coriolis)


def body_apparent_acceleration(omega_bn_body: ArrayLike, v_body: ArrayLike) -> np.ndarray:
    """Eq. 16: ``omega_bn x v_b``, the transport term of a velocity differentiated in body axes.

    Parameters
    ----------
    omega_bn_body : array_like, shape (3,)
        Angular velocity of the body relative to ``n``, body axes, rad per time unit.
    v_body : array_like, shape (3,)
        Velocity relative to ``n``, body axes, length / time unit.

    Returns
    -------
    ndarray, shape (3,)
        Length / time unit^2, body axes.
    """
    return _cross(np.asarray(omega_bn_body, dtype=np.float64), np.asarray(v_body, dtype=np.float64))


def translational_acceleration_body(
    force_body: ArrayLike, mass: float, R_nav2body: ArrayLike, apparent_nav: ApparentAcceleration | np.ndarray,
    omega_bn_body: ArrayLike, v_body: ArrayLike,
) -> np.ndarray:
    """Eq. 13 in body axes: ``dv_b/dt|_b = F_b/m - R_n2b a_app - omega_bn x v_b``.

    Parameters
    ----------
    force_body : array_like, shape (3,)
        External force, body axes, mass * length / time^2.
    mass : float
    R_nav2body : array_like, shape (3, 3)
        Rotates ``n`` axes into body axes.
    apparent_nav : ApparentAcceleration or ndarray, shape (3,)
        Eq. 15 (or its total), ``n`` axes.
    omega_bn_body : array_like, shape (3,)
        Angular velocity of the body relative to ``n``, body axes.
    v_body : array_like, shape (3,)
        Velocity relative to ``n``, body axes.

    Returns
    -------
    ndarray, shape (3,)
        ``dv_b/dt`` taken in body axes, length / time^2.
    """
    a_app = apparent_nav.total if isinstance(apparent_nav, ApparentAcceleration) else np.asarray(apparent_nav)
    return (
        np.asarray(force_body, dtype=np.float64) / mass
        - np.asarray(R_nav2body) @ a_app
        - body_apparent_acceleration(omega_bn_body, v_body)
    )


def angular_acceleration_body(
    inertia: np.ndarray,
    inertia_inv: np.ndarray,
    moment_body,
    omega_bn_body,
    R_nav2body: np.ndarray,
    kin: NavKinematics,
) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. 14, 18-21: ``d omega_bn / dt`` in body axes, and ``omega_bi`` (body axes).

    Parameters
    ----------
    inertia, inertia_inv : ndarray, shape (3, 3)
        Inertia tensor about the centre of mass in body axes (mass * length^2) and its inverse.
    moment_body : array_like, shape (3,)
        External moment about the centre of mass, body axes.
    omega_bn_body : array_like, shape (3,)
        Angular velocity of the body relative to ``n``, body axes, rad per time unit.
    R_nav2body : ndarray, shape (3, 3)
        Rotates ``n`` axes into body axes.
    kin : NavKinematics
        Of ``n``; its ``_nav`` fields (the units of the other arguments) are used.

    Returns
    -------
    domega_bn : ndarray, shape (3,)
        Rad per time unit^2, body axes.
    omega_bi : ndarray, shape (3,)
        The body's angular velocity relative to the inertial frame, body axes (eq. 19).
    """
    w_bn = np.asarray(omega_bn_body, dtype=np.float64)
    w_ni_b = R_nav2body @ kin.angular_velocity_nav  # eq. 20
    w_bi = w_bn + w_ni_b  # eq. 19
    H = inertia @ w_bi  # eq. 18
    dw_bi = inertia_inv @ (np.asarray(moment_body, dtype=np.float64) - _cross(w_bi, H))
    dw_bn = dw_bi - R_nav2body @ kin.angular_acceleration_nav + _cross(w_bn, w_ni_b)
    return dw_bn, w_bi
