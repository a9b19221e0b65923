"""Frame-aware dynamics: the RFM supplies the motion of the navigation frame (paper eqs. 13-21).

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
``dq/dt = 1/2 q ⊗ [0, omega_bn]``.

:class:`RigidBody6DOF` integrates these with fixed-step RK4 in whatever frames it is given and
can :meth:`~RigidBody6DOF.switch_frames` mid-run: its state is transformed through the tree and
its equations do not change.

Units. :func:`frame_kinematics` reports the navigation side in ``n``'s units (length, time) and
the inertial side in ``i``'s. A :class:`RigidBody6DOF` has its own units (``length_unit``,
``time_unit``, default m and s); its state, forces (mass * length / time^2), moments and inertia
are in them whatever frames it flies in.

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

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from rfm_server.frames.errors import InvalidDefinitionError, InvalidMessageError
from rfm_server.frames.motion import FrameState
from rfm_server.frames.rotations import as_unit_quaternion, matrix_to_quat, quat_multiply, quat_to_matrix
from rfm_server.frames.transforms import StateTransform
from rfm_server.frames.units import length_unit_m, time_unit_s

__all__ = [
    "NavKinematics",
    "ApparentAcceleration",
    "frame_kinematics",
    "apparent_acceleration",
    "body_apparent_acceleration",
    "translational_acceleration_body",
    "angular_acceleration_body",
    "RigidBodyState",
    "ForceContext",
    "Trajectory",
    "RigidBody6DOF",
    "ForceModel",
    "point_mass_gravity",
    "combine_forces",
]

_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (faster than ``np.cross`` for one pair)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _vec3(x: Any, what: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != (3,):
        raise InvalidDefinitionError(f"{what} must have 3 components, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidDefinitionError(f"{what} has non-finite components: {arr.tolist()}")
    return arr


# ============================================================================ kinematics
@dataclass(frozen=True)
class NavKinematics:
    """Kinematics of a navigation frame ``n`` relative to an inertial frame ``i`` at time ``t``.

    Every derivative is taken in ``i`` (for the angular acceleration it does not matter:
    ``d omega/dt`` is the same seen from ``i`` or from ``n``). Fields ending in ``_nav`` are
    expressed in ``n``'s axes and ``n``'s units (length, time); fields ending in ``_inertial``
    in ``i``'s axes and units. Each vector has shape (3,).

    Attributes
    ----------
    nav, inertial : str
    t : float
        Tree time (tree time unit).
    R_nav2inertial : ndarray, shape (3, 3)
        Rotates ``n`` axes into ``i`` axes.
    position_nav, velocity_nav, acceleration_nav :
        ``n``'s origin relative to ``i``'s: ``P_n^i``, its first and second derivative in ``i``
        (``acceleration_nav`` is the frame-acceleration term of eq. 15).
    angular_velocity_nav, angular_acceleration_nav :
        ``omega_ni`` (rad per ``n`` time unit) and ``alpha_ni`` (rad per ``n`` time unit^2).
    length_ratio : float
        ``n``'s length unit in ``i``'s length units.
    time_ratio : float
        ``i``'s time unit in ``n``'s time units.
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
        """Read the kinematics off an order-3 ``T_nav2inertial`` (the tree's analytic transform)."""
        if T_nav2inertial.order != 3:
            raise ValueError(f"frame kinematics need an order-3 transform, got order {T_nav2inertial.order}")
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

        ``length_factor``: new length units per ``n`` length unit; ``time_factor``: new time
        units per ``n`` time unit. The ``_inertial`` fields are unchanged.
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
    of the frames' motion models. ``tree`` is a :class:`~rfm_server.frames.tree.FrameTree` or anything
    with the same ``transform(target, source, t, order)`` method.

    Raises the tree's errors unchanged: :class:`~rfm_server.frames.errors.UnknownFrameError`,
    :class:`~rfm_server.frames.errors.NotConnectedError`, :class:`~rfm_server.frames.errors.ExtrapolationError`.
    """
    T = tree.transform(inertial, nav, t, order=3)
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


def apparent_acceleration(kin: NavKinematics, r_nav, v_nav) -> ApparentAcceleration:
    """Eq. 15: apparent acceleration of a point at ``r_nav`` moving at ``v_nav`` relative to ``n``.

    ``r_nav``, ``v_nav``: shape (3,), ``n`` axes, in the units of ``kin``'s ``_nav`` fields.
    ``frame = a_ni``, ``euler = alpha x r``, ``centripetal = omega x (omega x r)``,
    ``coriolis = 2 omega x v``.
    """
    r = np.asarray(r_nav, dtype=np.float64)
    v = np.asarray(v_nav, dtype=np.float64)
    w = kin.angular_velocity_nav
    frame = kin.acceleration_nav
    euler = _cross(kin.angular_acceleration_nav, r)
    centripetal = _cross(w, _cross(w, r))
    coriolis = 2.0 * _cross(w, v)
    return ApparentAcceleration(frame, euler, centripetal, coriolis, frame + euler + centripetal + coriolis)


def body_apparent_acceleration(omega_bn_body, v_body) -> np.ndarray:
    """Eq. 16: ``omega_bn x v_b``, the transport term of a velocity differentiated in body axes."""
    return _cross(np.asarray(omega_bn_body, dtype=np.float64), np.asarray(v_body, dtype=np.float64))


def translational_acceleration_body(
    force_body, mass: float, R_nav2body, apparent_nav: ApparentAcceleration | np.ndarray, omega_bn_body, v_body
) -> np.ndarray:
    """Eq. 13 in body axes: ``dv_b/dt|_b = F_b/m - R_n2b a_app - omega_bn x v_b``.

    ``v_body`` is the velocity relative to ``n`` expressed in body axes.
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

    ``inertia`` (3, 3) about the centre of mass in body axes, ``inertia_inv`` its inverse,
    ``moment_body`` (3,) about the centre of mass; the units those of ``kin``.
    """
    w_bn = np.asarray(omega_bn_body, dtype=np.float64)
    w_ni_b = R_nav2body @ kin.angular_velocity_nav  # eq. 20
    w_bi = w_bn + w_ni_b  # eq. 19
    H = inertia @ w_bi  # eq. 18
    dw_bi = inertia_inv @ (np.asarray(moment_body, dtype=np.float64) - _cross(w_bi, H))
    dw_bn = dw_bi - R_nav2body @ kin.angular_acceleration_nav + _cross(w_bn, w_ni_b)
    return dw_bn, w_bi


# ============================================================================ 6-DOF model
@dataclass
class RigidBodyState:
    """State of a rigid body relative to a navigation frame, in the model's units.

    ``position`` of the centre of mass relative to ``nav``'s origin and ``velocity`` (its
    derivative taken in ``nav``), both in ``nav`` axes, shape (3,); ``q_body2nav`` (4,)
    ``[w, x, y, z]``; ``omega_body`` the angular velocity of the body relative to ``nav`` in
    body axes (rad per model time unit). ``t`` in tree time.
    """

    t: float
    nav: str
    position: np.ndarray
    velocity: np.ndarray
    q_body2nav: np.ndarray
    omega_body: np.ndarray

    def vector(self) -> np.ndarray:
        return np.concatenate([self.position, self.velocity, self.q_body2nav, self.omega_body])


#: A force model: ``forces(ctx) -> (F_body, M_body)``, each shape (3,), body axes, model units,
#: the moment about the centre of mass.
ForceModel = Callable[["ForceContext"], "tuple[np.ndarray, np.ndarray]"]


class ForceContext:
    """What a force model sees at one evaluation: the state, and the tree to express it anywhere.

    Attributes: ``t`` (tree time), ``body`` (the :class:`RigidBody6DOF`), ``mass``,
    ``position``, ``velocity`` (relative to ``nav``, nav axes, model units), ``R_body2nav``,
    ``omega_body`` (relative to ``nav``), ``kinematics`` (of ``nav`` relative to the inertial
    frame, model units).
    """

    __slots__ = ("t", "body", "mass", "position", "velocity", "R_body2nav", "omega_body", "kinematics", "_cache")

    def __init__(self, t, body, position, velocity, R_body2nav, omega_body, kinematics):
        self.t = t
        self.body = body
        self.mass = body.mass
        self.position = position
        self.velocity = velocity
        self.R_body2nav = R_body2nav
        self.omega_body = omega_body
        self.kinematics = kinematics
        self._cache: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}

    @property
    def nav(self) -> str:
        return self.body.nav

    def _in(self, frame: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        hit = self._cache.get(frame)
        if hit is None:
            if frame == self.body.nav:
                hit = (self.position, self.velocity, self.R_body2nav, _ZERO3)
            else:
                hit = self.body._express(frame, self.t, self.position, self.velocity, self.R_body2nav)
            self._cache[frame] = hit
        return hit

    def position_in(self, frame: str) -> np.ndarray:
        """Centre of mass relative to ``frame``'s origin, ``frame`` axes, model length unit."""
        return self._in(frame)[0]

    def velocity_in(self, frame: str) -> np.ndarray:
        """Velocity of the centre of mass relative to ``frame`` (derivative taken in it), its
        axes, model units (air-relative velocity when ``frame`` carries the atmosphere)."""
        return self._in(frame)[1]

    def rotation_body2(self, frame: str) -> np.ndarray:
        """``R_body2frame``, shape (3, 3)."""
        return self._in(frame)[2]

    def to_body(self, vector, frame: str) -> np.ndarray:
        """A vector given in ``frame``'s axes, expressed in body axes."""
        return self._in(frame)[2].T @ np.asarray(vector, dtype=np.float64)

    def angular_velocity_relative_to(self, frame: str) -> np.ndarray:
        """The body's angular velocity relative to ``frame``, body axes, rad per model time unit
        (body rates relative to the air when ``frame`` carries the atmosphere)."""
        hit = self._in(frame)
        return self.omega_body + hit[2].T @ hit[3]


def point_mass_gravity(mu: float, centre: str) -> ForceModel:
    """Force model of a point mass at the origin of frame ``centre``.

    ``mu``: gravitational parameter in the model's units (length^3 / time^2), e.g.
    :data:`rfm_server.frames.units.MU_EARTH_M3_PER_S2` for a model in metres and seconds.
    """
    mu = float(mu)

    def gravity(ctx: ForceContext) -> tuple[np.ndarray, np.ndarray]:
        r = ctx.position_in(centre)
        g = -mu * r / float(np.dot(r, r)) ** 1.5
        return ctx.to_body(ctx.mass * g, centre), _ZERO3

    return gravity


def combine_forces(*models: ForceModel) -> ForceModel:
    """Sum of several force models."""

    def total(ctx: ForceContext) -> tuple[np.ndarray, np.ndarray]:
        F = np.zeros(3)
        M = np.zeros(3)
        for m in models:
            f, mo = m(ctx)
            F = F + f
            M = M + mo
        return F, M

    return total


def _no_forces(ctx: ForceContext) -> tuple[np.ndarray, np.ndarray]:
    return _ZERO3, _ZERO3


@dataclass
class Trajectory:
    """States recorded by :meth:`RigidBody6DOF.run`, one row per recorded step.

    ``t`` (N,) tree time; ``position``, ``velocity`` (N, 3); ``q_body2nav`` (N, 4);
    ``omega_body`` (N, 3): relative to the navigation frame named in ``nav[k]``, model units.
    """

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    q_body2nav: np.ndarray
    omega_body: np.ndarray
    nav: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.t.shape[0])


class RigidBody6DOF:
    """A rigid body integrated relative to any navigation frame of a tree (eqs. 13-21).

    Parameters
    ----------
    tree : FrameTree (or an object with ``transform(target, source, t, order)`` and
        ``frame(name)`` giving ``length_unit`` / ``time_unit``, and ``time_unit``)
    nav, inertial : str
        Navigation frame (the state is relative to it) and inertial frame.
    mass : float
        Mass (any mass unit; forces are mass * model length / model time^2).
    inertia : array_like, shape (3, 3) or (3,)
        Inertia tensor about the centre of mass in body axes (or its diagonal), mass * length^2.
    forces : callable ``forces(ctx: ForceContext) -> (F_body, M_body)``, optional
        External force and moment about the centre of mass, body axes, model units.
    position, velocity : array_like, shape (3,)
        Relative to ``nav``, ``nav`` axes, model units.
    q_body2nav : array_like, shape (4,)
    omega_body : array_like, shape (3,)
        Angular velocity relative to ``nav``, body axes, rad per model time unit.
    t0 : float
        Initial tree time.
    length_unit, time_unit : str
        The model's units (default ``"m"``, ``"s"``).
    """

    def __init__(
        self,
        tree: Any,
        nav: str,
        inertial: str,
        mass: float,
        inertia,
        forces: ForceModel | None = None,
        position=(0.0, 0.0, 0.0),
        velocity=(0.0, 0.0, 0.0),
        q_body2nav=(1.0, 0.0, 0.0, 0.0),
        omega_body=(0.0, 0.0, 0.0),
        t0: float = 0.0,
        length_unit: str = "m",
        time_unit: str = "s",
    ):
        self.tree = tree
        m = float(mass)
        if not (math.isfinite(m) and m > 0.0):
            raise InvalidDefinitionError(f"mass must be finite and > 0, got {mass!r}")
        self.mass = m
        I = np.asarray(inertia, dtype=np.float64)
        if I.shape == (3,):
            I = np.diag(I)
        if I.shape != (3, 3) or not np.all(np.isfinite(I)):
            raise InvalidDefinitionError(f"inertia must be a finite (3, 3) tensor or (3,) diagonal, got shape {I.shape}")
        if not np.allclose(I, I.T, rtol=1e-12, atol=0.0):
            raise InvalidDefinitionError("inertia tensor must be symmetric")
        if np.any(np.linalg.eigvalsh(I) <= 0.0):
            raise InvalidDefinitionError(f"inertia tensor must be positive definite, eigenvalues {np.linalg.eigvalsh(I).tolist()}")
        self.inertia = I
        self.inertia_inv = np.linalg.inv(I)
        self.forces: ForceModel = forces if forces is not None else _no_forces
        self._length_m = length_unit_m(length_unit)
        self._time_s = time_unit_s(time_unit)
        self.length_unit, self.time_unit = length_unit, time_unit
        self.t = float(t0)
        self._y = np.concatenate(
            [
                _vec3(position, "position"),
                _vec3(velocity, "velocity"),
                as_unit_quaternion(q_body2nav, "q_body2nav"),
                _vec3(omega_body, "omega_body"),
            ]
        )
        self.nav = nav
        self.inertial = inertial
        # validate at the edge: both frames known and linked, at the initial time
        self.kinematics(self.t)
        self.stages = 0  # number of derivative evaluations (each asks the tree once for n's kinematics)

    # ------------------------------------------------------------------ units
    def _factors(self, frame: str) -> tuple[float, float]:
        """(model length units per ``frame`` length unit, model time units per ``frame`` time unit)."""
        f = self.tree.frame(frame)
        return length_unit_m(f.length_unit) / self._length_m, time_unit_s(f.time_unit) / self._time_s

    def _tree_rate(self) -> float:
        """Model time units per tree time unit."""
        return time_unit_s(self.tree.time_unit) / self._time_s

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> RigidBodyState:
        y = self._y
        return RigidBodyState(self.t, self.nav, y[0:3].copy(), y[3:6].copy(), y[6:10].copy(), y[10:13].copy())

    def kinematics(self, t: float | None = None) -> NavKinematics:
        """Kinematics of the navigation frame relative to the inertial frame, model units."""
        t = self.t if t is None else float(t)
        kin = frame_kinematics(self.tree, self.nav, self.inertial, t)
        lf, tf = self._factors(self.nav)
        return kin if (lf == 1.0 and tf == 1.0) else kin.scaled(lf, tf)

    def _express(self, frame: str, t: float, r, v, R_b2n) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity (model units), ``R_body2frame`` of the body in ``frame``, and the
        angular velocity of nav relative to ``frame`` (``frame`` axes, rad per model time unit)."""
        T = self.tree.transform(frame, self.nav, t, order=2)
        lf_n, tf_n = self._factors(self.nav)
        lf_f, tf_f = self._factors(frame)
        x = T.apply(np.concatenate([r / lf_n, v * (tf_n / lf_n)]))
        s = FrameState.from_transform(T)
        return x[0:3] * lf_f, x[3:6] * (lf_f / tf_f), s.R @ R_b2n, s.omega / tf_f

    def state_in(self, frame: str) -> RigidBodyState:
        """The current state expressed relative to another frame (same model units)."""
        y = self._y
        r, v, R_n2f, omega_nf = self._express(frame, self.t, y[0:3], y[3:6], np.eye(3))
        q = quat_multiply(matrix_to_quat(R_n2f), y[6:10])
        q = q / math.sqrt(float(np.dot(q, q)))
        omega_nf_body = quat_to_matrix(q).T @ omega_nf
        return RigidBodyState(self.t, frame, r, v, q, y[10:13] + omega_nf_body)

    def angular_velocity_inertial(self) -> np.ndarray:
        """``omega_bi`` (eq. 19): the body's angular velocity relative to the inertial frame,
        body axes, rad per model time unit."""
        kin = self.kinematics()
        R_b2n = quat_to_matrix(self._y[6:10])
        return self._y[10:13] + R_b2n.T @ kin.angular_velocity_nav

    # ------------------------------------------------------------------ equations of motion
    def derivative(self, t: float, y: np.ndarray) -> np.ndarray:
        """``dy/dt`` (per tree time unit) of ``y = [r, v, q_body2nav, omega_bn]``, shape (13,)."""
        self.stages += 1
        r, v, q, w = y[0:3], y[3:6], y[6:10], y[10:13]
        qn = q / math.sqrt(float(np.dot(q, q)))
        R_b2n = quat_to_matrix(qn)
        kin = self.kinematics(t)
        app = apparent_acceleration(kin, r, v)  # eq. 15
        F, M = self.forces(ForceContext(t, self, r, v, R_b2n, w, kin))
        dv = R_b2n @ (np.asarray(F, dtype=np.float64) / self.mass) - app.total  # eq. 13, nav axes
        dw, _ = angular_acceleration_body(self.inertia, self.inertia_inv, M, w, R_b2n.T, kin)  # eq. 14
        dq = 0.5 * quat_multiply(q, np.array([0.0, w[0], w[1], w[2]]))
        out = np.empty(13)
        out[0:3] = v
        out[3:6] = dv
        out[6:10] = dq
        out[10:13] = dw
        rate = self._tree_rate()
        return out if rate == 1.0 else out * rate

    def step(self, dt: float) -> None:
        """Advance by ``dt`` (tree time unit) with one classical RK4 step.

        Atomic: if the tree refuses a stage (for example an
        :class:`~rfm_server.frames.errors.ExtrapolationError` beyond a sampled frame's window) the
        error propagates and the state is left at the start of the step.
        """
        t, y, h = self.t, self._y, float(dt)
        f = self.derivative
        k1 = f(t, y)
        k2 = f(t + 0.5 * h, y + (0.5 * h) * k1)
        k3 = f(t + 0.5 * h, y + (0.5 * h) * k2)
        k4 = f(t + h, y + h * k3)
        y_new = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        q = y_new[6:10]
        y_new[6:10] = q / math.sqrt(float(np.dot(q, q)))
        self._y = y_new
        self.t = t + h

    def run(
        self,
        duration: float,
        dt: float,
        record_every: int = 1,
        on_step: Callable[["RigidBody6DOF"], None] | None = None,
    ) -> Trajectory:
        """Integrate for ``duration`` (tree time unit) in fixed steps of ``dt``.

        The last step is shortened to end exactly at ``t0 + duration``. Records the initial
        state and every ``record_every``-th step (and the last). ``on_step(body)`` is called after
        every step (it may call :meth:`switch_frames`).
        """
        if not (dt > 0.0 and math.isfinite(dt)):
            raise InvalidDefinitionError(f"dt must be finite and > 0, got {dt!r}")
        n_steps = max(0, int(math.ceil(duration / dt - 1e-9)))
        t_end = self.t + duration
        rows: list[tuple[float, np.ndarray, str]] = [(self.t, self._y.copy(), self.nav)]
        for k in range(1, n_steps + 1):
            self.step(dt if k < n_steps else t_end - self.t)
            if on_step is not None:
                on_step(self)
            if k % record_every == 0 or k == n_steps:
                rows.append((self.t, self._y.copy(), self.nav))
        Y = np.array([r[1] for r in rows])
        return Trajectory(
            np.array([r[0] for r in rows]), Y[:, 0:3], Y[:, 3:6], Y[:, 6:10], Y[:, 10:13], [r[2] for r in rows]
        )

    # ------------------------------------------------------------------ frame changes
    def switch_frames(self, nav: str | None = None, inertial: str | None = None, t: float | None = None) -> None:
        """Carry on relative to another navigation and/or inertial frame.

        The state is transformed through the tree (position, velocity, attitude, angular
        velocity relative to the new navigation frame); the equations of motion do not change.
        ``t``, when given, must be the model's current time.
        """
        if t is not None and abs(float(t) - self.t) > 1e-9 * max(1.0, abs(self.t)):
            raise InvalidDefinitionError(f"switch_frames at t={t!r} but the body is at t={self.t!r}")
        new_nav = self.nav if nav is None else nav
        new_inertial = self.inertial if inertial is None else inertial
        # check the new pair first, so that a refusal leaves the body untouched
        frame_kinematics(self.tree, new_nav, new_inertial, self.t)
        if new_nav != self.nav:
            s = self.state_in(new_nav)
            self._y = np.concatenate([s.position, s.velocity, s.q_body2nav, s.omega_body])
            self.nav = new_nav
        self.inertial = new_inertial
