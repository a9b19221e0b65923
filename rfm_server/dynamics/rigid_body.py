"""The frame-aware 6-DOF rigid body: eqs. 13-21 integrated relative to any navigation frame.

:class:`RigidBody6DOF` integrates the equations of :mod:`rfm_server.dynamics.kinematics` with
fixed-step RK4 in whatever frames it is given and can :meth:`~RigidBody6DOF.switch_frames`
mid-run: its state is transformed through the tree and its equations do not change.

Units. A :class:`RigidBody6DOF` has its own units (``length_unit``, ``time_unit``, default m and
s); its state, forces (mass * length / time^2), moments and inertia are in them whatever frames
it flies in. Its time is tree time (tree time unit), kept as ``t_start + k * h`` from an integer
step count ``k`` and never accumulated step by step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import ArrayLike

from rfm_server.dynamics.kinematics import (
    NavKinematics,
    angular_acceleration_body,
    apparent_acceleration,
    frame_kinematics,
)
from rfm_server.frames.checks import finite, vec3
from rfm_server.frames.errors import InvalidDefinitionError
from rfm_server.frames.motion import FrameState
from rfm_server.frames.rotations import as_unit_quaternion, matrix_to_quat, quat_multiply, quat_to_matrix
from rfm_server.frames.units import length_unit_m, time_unit_s

__all__ = [
    "RigidBodyState",
    "ForceContext",
    "Trajectory",
    "RigidBody6DOF",
    "ForceModel",
    "point_mass_gravity",
    "combine_forces",
]

#: the zero vector a force model without a moment returns (read-only, shared)
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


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
        inertia: ArrayLike,
        forces: ForceModel | None = None,
        position: ArrayLike = (0.0, 0.0, 0.0),
        velocity: ArrayLike = (0.0, 0.0, 0.0),
        q_body2nav: ArrayLike = (1.0, 0.0, 0.0, 0.0),
        omega_body: ArrayLike = (0.0, 0.0, 0.0),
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
        # tree time t = _t_start + _k * _h: an integer step count, never t += h
        self._t_start = finite(t0, "t0")
        self._k = 0
        self._h = 0.0
        self._y = np.concatenate(
            [
                vec3(position, "position"),
                vec3(velocity, "velocity"),
                as_unit_quaternion(q_body2nav, "q_body2nav"),
                vec3(omega_body, "omega_body"),
            ]
        )
        self.nav = nav
        self.inertial = inertial
        # validate at the edge: both frames known and linked, at the initial time
        self.kinematics(self._t_start)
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
    def t(self) -> float:
        """Current tree time (tree time unit): the start time plus the step count times the step."""
        return self._t_start + self._k * self._h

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
        T = self.tree.transform(frame, self.nav, t, 2)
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
        return self._derivative(t, y, self.kinematics(t))

    def _derivative(self, t: float, y: np.ndarray, kin: NavKinematics) -> np.ndarray:
        """:meth:`derivative` with the navigation frame's kinematics at ``t`` given."""
        self.stages += 1
        r, v, q, w = y[0:3], y[3:6], y[6:10], y[10:13]
        qn = q / math.sqrt(float(np.dot(q, q)))
        R_b2n = quat_to_matrix(qn)
        app = apparent_acceleration(kin, r, v)  # eq. 15
        F, M = self.forces(ForceContext(t, self, r, v, R_b2n, w, kin))
        F = _force_output(F, "forces.force", t)
        M = _force_output(M, "forces.moment", t)
        dv = R_b2n @ (F / self.mass) - app.total  # eq. 13, nav axes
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

        Successive steps of the same ``dt`` keep the time as ``t_start + k dt`` (integer ``k``);
        a step of another size starts a new count from the current time.

        Atomic: if the tree refuses a stage (for example an
        :class:`~rfm_server.frames.errors.ExtrapolationError` beyond a sampled frame's window) or
        the force model returns a non-finite value, the error propagates and the state is left
        at the start of the step.

        Raises
        ------
        InvalidDefinitionError
            ``dt`` not finite and > 0 (field ``dt``), or a non-finite force or moment.
        """
        h = _positive(dt, "dt")
        if h != self._h:
            self._t_start, self._k, self._h = self.t, 0, h
        self._rk4(self.t, h, self._t_start + (self._k + 1) * h)
        self._k += 1

    def _rk4(self, t: float, h: float, t_next: float) -> None:
        """One RK4 step of size ``h`` from tree time ``t``; the last stage is at ``t_next``
        (``t + h`` as the caller's time line has it). Sets the state, not the time."""
        y = self._y
        f = self._derivative
        t_mid = t + 0.5 * h
        k1 = f(t, y, self.kinematics(t))
        kin_mid = self.kinematics(t_mid)  # the two middle stages are at the same time
        k2 = f(t_mid, y + (0.5 * h) * k1, kin_mid)
        k3 = f(t_mid, y + (0.5 * h) * k2, kin_mid)
        k4 = f(t_next, y + h * k3, self.kinematics(t_next))
        y_new = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        q = y_new[6:10]
        y_new[6:10] = q / math.sqrt(float(np.dot(q, q)))
        self._y = y_new

    def run(
        self,
        duration: float,
        dt: float,
        record_every: int = 1,
        on_step: Callable[["RigidBody6DOF"], None] | None = None,
    ) -> Trajectory:
        """Integrate for ``duration`` (tree time unit) in fixed steps of ``dt``.

        Step ``k`` ends at ``t0 + k dt`` (``t0`` the time at the call, ``k`` an integer); the
        last step is shortened to ``duration - (n - 1) dt`` and ends exactly at
        ``t0 + duration``. Records the initial state and every ``record_every``-th step (and the
        last). ``on_step(body)`` is called after every step (it may call :meth:`switch_frames`).

        Parameters
        ----------
        duration : float
            Finite, >= 0, tree time unit.
        dt : float
            Finite, > 0, tree time unit.
        record_every : int
            >= 1.

        Returns
        -------
        Trajectory

        Raises
        ------
        InvalidDefinitionError
            A non-finite or out-of-range ``duration``, ``dt`` or ``record_every`` (its field
            named); the errors of :meth:`step`.
        """
        dt = _positive(dt, "dt")
        duration = finite(duration, "duration")
        if duration < 0.0:
            raise InvalidDefinitionError(f"duration must be >= 0, got {duration!r}", field="duration")
        if isinstance(record_every, bool) or int(record_every) != record_every or record_every < 1:
            raise InvalidDefinitionError(f"record_every must be an integer >= 1, got {record_every!r}",
                                         field="record_every")
        n_steps = int(math.ceil(duration / dt - 1e-9)) if duration > 0.0 else 0
        h_last = duration - (n_steps - 1) * dt
        t0 = self.t
        t_end = t0 + duration
        if n_steps and abs(h_last - dt) <= 1e-9 * dt:
            h_last = dt  # the duration is a whole number of steps
        rows: list[tuple[float, np.ndarray, str]] = [(t0, self._y.copy(), self.nav)]
        for k in range(1, n_steps + 1):
            if k < n_steps or h_last == dt:
                self.step(dt)
            else:
                t = self.t
                self._rk4(t, h_last, t_end)
                self._t_start, self._k, self._h = t_end, 0, h_last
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
        ``t``, when given, must be the model's current time (tree time unit).

        Raises
        ------
        InvalidDefinitionError
            ``t`` not finite or not the current time (field ``t``).
        UnknownFrameError, NotConnectedError, ExtrapolationError
            From the tree, for the new pair; the body is then left untouched.
        """
        if t is not None:
            t_req = finite(t, "t")
            if abs(t_req - self.t) > 1e-9 * max(1.0, abs(self.t)):
                raise InvalidDefinitionError(f"switch_frames at t={t_req!r} but the body is at t={self.t!r}",
                                             field="t")
        new_nav = self.nav if nav is None else nav
        new_inertial = self.inertial if inertial is None else inertial
        # check the new pair first, so that a refusal leaves the body untouched
        frame_kinematics(self.tree, new_nav, new_inertial, self.t)
        if new_nav != self.nav:
            s = self.state_in(new_nav)
            self._y = np.concatenate([s.position, s.velocity, s.q_body2nav, s.omega_body])
            self.nav = new_nav
        self.inertial = new_inertial


def _positive(value: Any, what: str) -> float:
    """``value`` as a finite float > 0, or :class:`InvalidDefinitionError` naming ``what``."""
    x = finite(value, what)
    if x <= 0.0:
        raise InvalidDefinitionError(f"{what} must be > 0, got {x!r}", field=what)
    return x


def _force_output(value: Any, what: str, t: float) -> np.ndarray:
    """A force model's force or moment as a finite float64 (3,) array; refuses NaN and inf
    naming the quantity, the value and the tree time."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InvalidDefinitionError(
            f"the force model returned {what} = {arr.tolist()} at t={t!r}: need 3 finite components", field=what)
    return arr
