"""Motion models: how a frame moves relative to its definition frame (its parent).

Every model is evaluated at a float64 time ``t`` in the **parent's time unit** and returns a
:class:`FrameState` measured in the parent's axes and expressed in the parent's units
(``docs/design.md`` section 1). Models:

- :class:`FixedMotion`: constant offset and orientation.
- :class:`UniformMotion`: constant velocity and constant angular velocity from an epoch
  (an Earth-fixed frame rotating relative to an Earth-centred inertial one).
- :class:`SampledMotion`: time-stamped samples from an owner; cubic Hermite position (using the
  sampled velocities), slerp orientation; outside the window an :class:`ExtrapolationError`
  unless a per-frame allowance ``max_extrapolation`` says otherwise.
- :class:`KeplerMotion`: a body on a two-body orbit around its parent, from orbital elements;
  translation only (axes stay parallel to the parent's).
- :class:`IntermediateMotion`: an intermediate frame relative to its navigation frame (same
  axes; position analytic in time between the velocity jumps its owner reports, each jump a
  segment of history), the tree side of the paper's "Managing Round Off Error".

One internal model serves the tree: :class:`ComposedMotion` (a frame re-parented at runtime
keeps its motion in space).
"""

from __future__ import annotations

import bisect
import math
import threading
from typing import Any, Sequence

import numpy as np

from rfm_server.frames import errors, kepler
from rfm_server.frames.checks import finite as _finite
from rfm_server.frames.checks import float_array as _float_array
from rfm_server.frames.checks import integer as _integer
from rfm_server.frames.checks import single_bit_levels as _single_bit_levels
from rfm_server.frames.checks import vec3 as _vec3
from rfm_server.frames.rotations import as_unit_quaternion as _as_unit_quaternion
from rfm_server.frames.rotations import quat_multiply as _quat_multiply
from rfm_server.frames.rotations import quat_to_matrix as _quat_to_matrix
from rfm_server.frames.rotations import rotvec_to_quat as _rotvec_to_quat
from rfm_server.frames.rotations import skew as _skew
from rfm_server.frames.rotations import slerp as _slerp
from rfm_server.frames.rotations import vee as _vee
from rfm_server.frames.transforms import StateTransform as _StateTransform
from rfm_server.frames.transforms import Translation as _Translation

__all__ = [
    "FrameState",
    "Motion",
    "FixedMotion",
    "UniformMotion",
    "SampledMotion",
    "KeplerMotion",
    "TranslationLink",
    "ComposedMotion",
    "IntermediateMotion",
    "DEFAULT_MAX_SEGMENTS",
    "motion_from_dict",
    "register_kind",
]

_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)
_QUAT_ID = np.array([1.0, 0.0, 0.0, 0.0])
_QUAT_ID.setflags(write=False)
_F8 = np.dtype(np.float64)
#: at most this many samples per call take SampledMotion's small-batch path
_SMALL_SAMPLES = 16


class FrameState:
    """State of a frame relative to its parent, in parent axes and units.

    ``R`` rotates child coordinates into parent axes; ``p, v, a`` are the child origin's
    position, velocity and acceleration; ``omega, alpha`` its angular velocity and angular
    acceleration.
    """

    __slots__ = ("R", "p", "v", "a", "omega", "alpha")

    def __init__(self, R, p, v=_ZERO3, a=_ZERO3, omega=_ZERO3, alpha=_ZERO3):
        self.R, self.p, self.v, self.a, self.omega, self.alpha = R, p, v, a, omega, alpha

    def __repr__(self) -> str:
        return f"FrameState(p={self.p.tolist()}, v={self.v.tolist()}, omega={self.omega.tolist()})"

    @classmethod
    def from_transform(cls, T: _StateTransform) -> "FrameState":
        """Read the kinematics of a child->parent transform back (order 3 gives alpha and a)."""
        sx = T.scale
        R = T.rotation
        p = T.offset[0:3].copy()
        v = a = omega = alpha = _ZERO3
        if T.order >= 2:
            v = T.offset[3:6].copy()
            omega = _vee(T.matrix[3:6, 0:3] / sx @ R.T)
        if T.order == 3:
            a = T.offset[6:9].copy()
            alpha = _vee(T.matrix[6:9, 0:3] / sx @ R.T)
        return cls(R, p, v, a, omega, alpha)


class Motion:
    """Base of motion models. Subclasses give :meth:`state` and :meth:`to_dict`."""

    kind = "abstract"
    #: True when the state does not depend on time (the tree caches its transform).
    is_static = False

    def state(self, t: float) -> FrameState:  # pragma: no cover - abstract
        raise NotImplementedError

    def transform(self, t: float, order: int, sx: float, sv: float, sa: float) -> _StateTransform:
        """Child->parent :class:`StateTransform` at ``t`` (parent time unit)."""
        s = self.state(t)
        return _StateTransform.from_kinematics(s.R, s.p, s.v, s.a, s.omega, s.alpha, sx, sv, sa, order)

    def inverse_transform(self, t: float, order: int, sx: float, sv: float, sa: float) -> _StateTransform:
        """Parent->child :class:`StateTransform` at ``t``: ``transform(...).inverse()``, which
        models with a closed form of the inverse (uniform, Kepler) compute directly."""
        return self.transform(t, order, sx, sv, sa).inverse()

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other) and _dict_equal(self.to_dict(), other.to_dict())  # type: ignore[union-attr]

    __hash__ = object.__hash__


def _dict_equal(a: Any, b: Any) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_dict_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_dict_equal(x, y) for x, y in zip(a, b))
    return a == b


class FixedMotion(Motion):
    """Constant offset ``position`` (parent units) and orientation ``q_child2parent``."""

    kind = "fixed"
    is_static = True

    def __init__(self, position=(0.0, 0.0, 0.0), orientation=(1.0, 0.0, 0.0, 0.0)):
        self.position = _vec3(position, "fixed.position")
        self.orientation = _as_unit_quaternion(orientation, "fixed.orientation")
        self._state = FrameState(_quat_to_matrix(self.orientation), self.position)

    def state(self, t: float) -> FrameState:
        return self._state

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "fixed", "position": self.position.tolist(), "orientation": self.orientation.tolist()}


class UniformMotion(Motion):
    """Constant velocity and constant angular velocity from ``epoch``.

    ``p(t) = position + velocity (t - epoch)``; ``R(t) = Exp(omega (t - epoch)) R(orientation)``
    with ``omega`` in parent axes (rad per parent time unit). With
    ``angular_velocity_in="self"`` the given vector is measured in the frame's own axes.
    """

    kind = "uniform"

    def __init__(
        self,
        position=(0.0, 0.0, 0.0),
        velocity=(0.0, 0.0, 0.0),
        orientation=(1.0, 0.0, 0.0, 0.0),
        angular_velocity=(0.0, 0.0, 0.0),
        epoch: float = 0.0,
        angular_velocity_in: str = "parent",
    ):
        self.position = _vec3(position, "uniform.position")
        self.velocity = _vec3(velocity, "uniform.velocity")
        self.orientation = _as_unit_quaternion(orientation, "uniform.orientation")
        self.angular_velocity = _vec3(angular_velocity, "uniform.angular_velocity")
        self.epoch = _finite(epoch, "uniform.epoch")
        if angular_velocity_in not in ("parent", "self"):
            raise errors.InvalidDefinitionError(
                f"uniform.angular_velocity_in must be 'parent' or 'self', got {angular_velocity_in!r}",
                "uniform.angular_velocity_in",
            )
        self.angular_velocity_in = angular_velocity_in
        self._R0 = _quat_to_matrix(self.orientation)
        # the rotation axis is invariant under the rotation, so omega is constant in both axes
        self._omega_parent = (
            self._R0 @ self.angular_velocity if angular_velocity_in == "self" else self.angular_velocity
        )
        self.is_static = not (np.any(self.velocity) or np.any(self.angular_velocity))
        # Rodrigues: Exp(omega dt) R0 = R0 + sin(w dt) K R0 + 2 sin^2(w dt / 2) K^2 R0, with
        # K = [omega / w]x and w = |omega|; three products precomputed (a few us per call)
        self._rate = float(np.linalg.norm(self._omega_parent))
        if not math.isfinite(self._rate):
            raise errors.InvalidDefinitionError(
                f"uniform.angular_velocity {self.angular_velocity.tolist()} is too large: its squared norm overflows float64",
                "uniform.angular_velocity",
            )
        if self._rate > 0.0:
            K = _skew(self._omega_parent / self._rate)
            self._KR0 = K @ self._R0
            self._K2R0 = K @ self._KR0
        # transform matrices by (order, sx, sv, sa, inverse), see _matrices
        self._mats: dict[tuple[int, float, float, float, bool], tuple[np.ndarray, ...]] = {}
        self._off0 = np.concatenate([self.position, self.velocity, _ZERO3])
        self._off1 = np.concatenate([self.velocity, _ZERO3, _ZERO3])
        # their first 3, 6, 9 values, sliced once: offset = off0[:n] + off1[:n] * dt
        self._offs = {n: (self._off0[:n], self._off1[:n]) for n in (3, 6, 9)}

    def _angle_terms(self, dt: float) -> tuple[float, float]:
        """``(sin(w dt), 1 - cos(w dt))`` of the Rodrigues form (the latter as 2 sin^2(w dt / 2))."""
        angle = self._rate * dt
        try:
            h = math.sin(0.5 * angle)
        except ValueError:  # sin(inf): the time is too far from the epoch for this rate
            raise errors.InvalidDefinitionError(
                f"uniform motion: t - epoch = {dt!r} at {self._rate!r} rad per time unit is an angle beyond float64",
                "t",
            ) from None
        return math.sin(angle), 2.0 * h * h

    def state(self, t: float) -> FrameState:
        dt = t - self.epoch
        if self._rate > 0.0:
            s1, c1 = self._angle_terms(dt)
            R = self._R0 + s1 * self._KR0 + c1 * self._K2R0
        else:
            R = self._R0
        return FrameState(R, self.position + self.velocity * dt, self.velocity, _ZERO3, self._omega_parent, _ZERO3)

    def _matrices(self, order: int, sx: float, sv: float, sa: float, inverse: bool) -> tuple[np.ndarray, ...]:
        """``(A0, A1, A2)`` with the transform's matrix ``A0 + sin(w dt) A1 + (1 - cos(w dt)) A2``.

        Every block of the matrix (``docs/design.md`` section 3, alpha = 0) is linear in
        ``R(t) = R0 + sin K R0 + (1 - cos) K^2 R0``: forward ``sx R, sx W R, sv R, sx W^2 R,
        2 sv W R, sa R`` (``W = [omega]x``), and so is the inverse's: ``R^T / sx,
        -R^T W / sv, R^T / sv, R^T W^2 / sa, -2 R^T W / sa, R^T / sa``. So the three terms are
        built once, and a lookup costs two scalings and two additions of 6x6 arrays instead of
        a dozen small numpy products (same values within a few ulps of each block's size).
        """
        key = (order, sx, sv, sa, inverse)
        hit = self._mats.get(key)
        if hit is not None:
            return hit
        W = _skew(self._omega_parent)
        terms = [self._R0] + ([self._KR0, self._K2R0] if self._rate > 0.0 else [])
        n = 3 * order
        out = []
        for Rk in terms:
            m = np.zeros((n, n))
            if not inverse:
                m[0:3, 0:3] = sx * Rk
                if order >= 2:
                    m[3:6, 0:3] = sx * (W @ Rk)
                    m[3:6, 3:6] = sv * Rk
                if order == 3:
                    m[6:9, 0:3] = sx * (W @ (W @ Rk))
                    m[6:9, 3:6] = (2.0 * sv) * (W @ Rk)
                    m[6:9, 6:9] = sa * Rk
            else:
                Rt = Rk.T
                m[0:3, 0:3] = Rt / sx
                if order >= 2:
                    m[3:6, 0:3] = -(Rt @ W) / sv
                    m[3:6, 3:6] = Rt / sv
                if order == 3:
                    m[6:9, 0:3] = (Rt @ (W @ W)) / sa
                    m[6:9, 3:6] = (-2.0 * (Rt @ W)) / sa
                    m[6:9, 6:9] = Rt / sa
            out.append(m)
        hit = self._mats[key] = tuple(out)
        return hit

    def _matrix(self, dt: float, order: int, sx: float, sv: float, sa: float, inverse: bool) -> np.ndarray:
        A = self._matrices(order, sx, sv, sa, inverse)
        if len(A) == 1:
            return A[0].copy()
        s1, c1 = self._angle_terms(dt)
        m = s1 * A[1]
        m += A[0]
        m += c1 * A[2]
        return m

    def transform(self, t: float, order: int, sx: float, sv: float, sa: float) -> _StateTransform:
        dt = t - self.epoch
        o0, o1 = self._offs[3 * order]
        return _StateTransform(self._matrix(dt, order, sx, sv, sa, False), o0 + o1 * dt)

    def inverse_transform(self, t: float, order: int, sx: float, sv: float, sa: float) -> _StateTransform:
        dt = t - self.epoch
        o0, o1 = self._offs[3 * order]
        B = self._matrix(dt, order, sx, sv, sa, True)
        return _StateTransform(B, -np.dot(B, o0 + o1 * dt))  # np.dot: the same product as @

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "uniform",
            "epoch": self.epoch,
            "position": self.position.tolist(),
            "velocity": self.velocity.tolist(),
            "orientation": self.orientation.tolist(),
            "angular_velocity": self.angular_velocity.tolist(),
            "angular_velocity_in": self.angular_velocity_in,
        }


class SampledMotion(Motion):
    """Time-stamped samples of a frame's motion, interpolated between samples.

    Position is a cubic Hermite spline through the sampled positions and velocities (so the
    velocity and acceleration returned are its derivatives); orientation is slerp between
    neighbouring samples, and the angular velocity returned is that slerp's rate, consistent
    with the orientation. Outside ``[t_first, t_last]`` it raises
    :class:`PastExtrapolationError` / :class:`FutureExtrapolationError` naming the requested
    time and the window, unless the time is within ``max_extrapolation`` (parent time units) of
    the window, where it extrapolates at constant velocity and angular velocity.

    Samples are appended with strictly increasing times; ``max_samples`` (``None``: unbounded)
    keeps a sliding window of the newest samples, and the window reported in errors moves with it.
    """

    kind = "sampled"

    def __init__(
        self,
        t: Sequence[float] = (),
        position=None,
        velocity=None,
        orientation=None,
        angular_velocity=None,
        max_extrapolation: float = 0.0,
        max_samples: int | None = None,
    ):
        self.max_extrapolation = _finite(max_extrapolation, "sampled.max_extrapolation")
        if self.max_extrapolation < 0.0:
            raise errors.InvalidDefinitionError(
                f"sampled.max_extrapolation must be >= 0, got {self.max_extrapolation}", "sampled.max_extrapolation"
            )
        self.max_samples = None if max_samples is None else _integer(max_samples, "sampled.max_samples", 2)
        self._t: list[float] = []
        self._p: list[np.ndarray] = []
        self._v: list[np.ndarray] = []
        self._q: list[np.ndarray] = []
        self._w: list[np.ndarray] = []
        if len(t):
            self.add_samples(t, position, velocity, orientation, angular_velocity)

    # ------------------------------------------------------------------ samples
    def held_prefix(self, t, position, velocity=None, orientation=None, angular_velocity=None) -> int:
        """How many leading samples of an append are already held exactly (same time, position,
        velocity, orientation and angular velocity as a sample in the window): an owner's
        update that a re-announcement of its frame carried before it. 0 for anything else
        (malformed input included: :meth:`add_samples` says what is wrong). A sample older than
        the window is not held: refused by :meth:`add_samples` as before."""
        try:
            ts = np.asarray(t, dtype=float).ravel()
            n = ts.shape[0]
            if not self._t or n == 0 or not ts[0] <= self._t[-1]:
                return 0
            rows = {"p": position, "v": velocity, "q": orientation, "w": angular_velocity}
            arrs = {}
            for key, value in rows.items():
                if value is None:
                    arrs[key] = None
                    continue
                a = np.asarray(value, dtype=float)
                arrs[key] = (a[None, :] if a.ndim == 1 else a)
                if arrs[key].shape[0] != n:
                    return 0
            k = 0
            while k < n and ts[k] <= self._t[-1]:
                i = bisect.bisect_left(self._t, float(ts[k]))
                if i >= len(self._t) or self._t[i] != ts[k]:
                    break
                p = arrs["p"]
                if p is None or not np.array_equal(p[k], self._p[i]):
                    break
                v = arrs["v"]
                if not np.array_equal(_ZERO3 if v is None else v[k], self._v[i]):
                    break
                w = arrs["w"]
                if not np.array_equal(_ZERO3 if w is None else w[k], self._w[i]):
                    break
                q = arrs["q"]
                qk = np.array([1.0, 0.0, 0.0, 0.0]) if q is None else _as_unit_quaternion(q[k:k + 1], "sampled.orientation")[0]
                if not np.array_equal(qk, self._q[i]):
                    break
                k += 1
            return k
        except (errors.FrameError, TypeError, ValueError, IndexError):
            return 0

    def add_samples(self, t, position, velocity=None, orientation=None, angular_velocity=None) -> int:
        """Append samples (all checked before any is kept). Returns the number of samples held."""
        held = self._add_small(t, position, velocity, orientation, angular_velocity)
        if held is not None:
            return held
        ts = np.atleast_1d(_float_array(t, "sampled.t", "a list of times"))
        n = ts.shape[0]
        if ts.ndim != 1 or n == 0:
            raise errors.InvalidDefinitionError(
                f"sampled.t must be a non-empty 1-D list of times, got shape {ts.shape}", "sampled.t"
            )

        def rows(value, width, what, default):
            if value is None:
                return np.tile(default, (n, 1))
            field = f"sampled.{what}"
            arr = _float_array(value, field, f"{width} numbers per sample")
            if arr.ndim == 1:
                arr = arr[None, :]
            if arr.shape != (n, width):
                raise errors.InvalidDefinitionError(f"{field} must have shape ({n}, {width}), got {arr.shape}", field)
            if not np.all(np.isfinite(arr)):
                raise errors.InvalidDefinitionError(f"{field} has non-finite values", field)
            return arr

        if position is None:
            raise errors.InvalidDefinitionError("sampled.position is required with sampled.t", "sampled.position")
        if not np.all(np.isfinite(ts)):
            raise errors.InvalidDefinitionError(f"sampled.t has non-finite times: {ts.tolist()}", "sampled.t")
        p = rows(position, 3, "position", _ZERO3)
        v = rows(velocity, 3, "velocity", _ZERO3)
        w = rows(angular_velocity, 3, "angular_velocity", _ZERO3)
        q = (
            np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
            if orientation is None
            else _as_unit_quaternion(rows(orientation, 4, "orientation", None), "sampled.orientation")
        )
        last = self._t[-1] if self._t else -math.inf
        prev = np.concatenate([[last], ts[:-1]])
        bad = np.nonzero(ts <= prev)[0]
        if bad.size:
            k = int(bad[0])
            raise errors.InvalidDefinitionError(
                f"sample times must increase strictly: sample {k} has t={ts[k]!r} after t={prev[k]!r}", "sampled.t"
            )
        self._t.extend(ts.tolist())
        self._p.extend(p)
        self._v.extend(v)
        self._q.extend(q)
        self._w.extend(w)
        return self._cap()

    def _add_small(self, t, position, velocity, orientation, angular_velocity) -> int | None:
        """:meth:`add_samples` of a few samples given as float64 arrays of the right shapes (as
        decoded from the wire), without orientations, all finite, times increasing: appended
        with Python floats and rows, no numpy calls on arrays of one row. None for anything else
        (the general path then checks, and refuses, the same input)."""
        if type(t) is not np.ndarray or t.dtype is not _F8 or t.ndim != 1 or orientation is not None:
            return None
        n = t.shape[0]
        if not 0 < n <= _SMALL_SAMPLES:
            return None
        shape = (n, 3)
        for a in (position, velocity, angular_velocity):
            if a is not None and (type(a) is not np.ndarray or a.dtype is not _F8 or a.shape != shape):
                return None
        ts = t.tolist()
        last = self._t[-1] if self._t else -math.inf
        for x in ts:
            if not (x > last) or x == math.inf:  # NaN fails x > last
                return None
            last = x
        for a in (position, velocity, angular_velocity):
            if a is not None and not all(map(math.isfinite, a.ravel().tolist())):
                return None
        self._t.extend(ts)
        self._p.extend(position)
        self._v.extend(velocity if velocity is not None else [_ZERO3] * n)
        self._q.extend([_QUAT_ID] * n)
        self._w.extend(angular_velocity if angular_velocity is not None else [_ZERO3] * n)
        return self._cap()

    def add_one(self, t: float, position: np.ndarray) -> int | None:
        """:meth:`add_samples` of one sample, ``t`` a finite number and ``position`` a finite
        float64 array of shape (3,), zero velocities, identity orientation: appended without
        numpy calls, or None, keeping nothing, where ``t`` is not after the last sample held.
        Input of any other form goes to :meth:`add_samples`, which converts it or refuses it
        (``InvalidDefinitionError`` naming the field, nothing kept)."""
        if not (type(position) is np.ndarray and position.dtype is _F8 and position.shape == (3,)
                and isinstance(t, (float, int)) and not isinstance(t, bool) and math.isfinite(t)
                and all(map(math.isfinite, position.tolist()))):
            return self.add_samples([t], position)
        return self.append_checked(t, position)

    def append_checked(self, t: float, position: np.ndarray) -> int | None:
        """:meth:`add_one` of a sample its caller has checked: ``t`` a finite float, ``position``
        a finite float64 array of shape (3,) (nothing here checks them again). None, keeping
        nothing, where ``t`` is not after the last sample held."""
        if self._t and not t > self._t[-1]:
            return None
        self._t.append(t)
        self._p.append(position)
        self._v.append(_ZERO3)
        self._q.append(_QUAT_ID)
        self._w.append(_ZERO3)
        n, cap = len(self._t), self.max_samples
        return self._cap() if cap is not None and n > cap else n  # (the window's check, inline)

    def _cap(self) -> int:
        """Drop the oldest samples beyond ``max_samples``; the number held."""
        if self.max_samples is not None and len(self._t) > self.max_samples:
            cut = len(self._t) - self.max_samples
            for buf in (self._t, self._p, self._v, self._q, self._w):
                del buf[:cut]
        return len(self._t)

    @property
    def window(self) -> tuple[float, float]:
        """(first, last) sample time held, parent time unit."""
        if not self._t:
            return (math.nan, math.nan)
        return (self._t[0], self._t[-1])

    def __len__(self) -> int:
        return len(self._t)

    # ------------------------------------------------------------------ evaluation
    def state(self, t: float) -> FrameState:
        ts = self._t
        if not ts:
            raise errors.PastExtrapolationError(f"sampled frame has no samples yet; requested t={t!r}")
        t0, t1 = ts[0], ts[-1]
        if t < t0:
            if t0 - t > self.max_extrapolation:
                raise errors.PastExtrapolationError(
                    f"requested time {t!r} is before the first sample at {t0!r} "
                    f"(window [{t0!r}, {t1!r}], extrapolation allowance {self.max_extrapolation!r})"
                )
            return self._extrapolate(0, t)
        if t > t1:
            if t - t1 > self.max_extrapolation:
                raise errors.FutureExtrapolationError(
                    f"requested time {t!r} is after the latest sample at {t1!r} "
                    f"(window [{t0!r}, {t1!r}], extrapolation allowance {self.max_extrapolation!r})"
                )
            return self._extrapolate(len(ts) - 1, t)
        k = bisect.bisect_right(ts, t) - 1
        if k >= len(ts) - 1:
            k = len(ts) - 2
        if k < 0:  # a single sample, requested exactly at it
            return self._extrapolate(0, t)
        ta, tb = ts[k], ts[k + 1]
        h = tb - ta
        u = (t - ta) / h
        pa, pb, va, vb = self._p[k], self._p[k + 1], self._v[k] * h, self._v[k + 1] * h
        u2, u3 = u * u, u * u * u
        p = (2 * u3 - 3 * u2 + 1) * pa + (u3 - 2 * u2 + u) * va + (-2 * u3 + 3 * u2) * pb + (u3 - u2) * vb
        v = ((6 * u2 - 6 * u) * pa + (3 * u2 - 4 * u + 1) * va + (-6 * u2 + 6 * u) * pb + (3 * u2 - 2 * u) * vb) / h
        a = ((12 * u - 6) * pa + (6 * u - 4) * va + (-12 * u + 6) * pb + (6 * u - 2) * vb) / (h * h)
        q, rv = _slerp(self._q[k], self._q[k + 1], u)
        return FrameState(_quat_to_matrix(q), p, v, a, rv / h, _ZERO3)

    def _extrapolate(self, k: int, t: float) -> FrameState:
        dt = t - self._t[k]
        w = self._w[k]
        q = _quat_multiply(_rotvec_to_quat(w * dt), self._q[k]) if np.any(w) else self._q[k]
        return FrameState(_quat_to_matrix(q), self._p[k] + self._v[k] * dt, self._v[k], _ZERO3, w, _ZERO3)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "sampled",
            "t": list(self._t),
            "position": [x.tolist() for x in self._p],
            "velocity": [x.tolist() for x in self._v],
            "orientation": [x.tolist() for x in self._q],
            "angular_velocity": [x.tolist() for x in self._w],
            "max_extrapolation": self.max_extrapolation,
            "max_samples": self.max_samples,
        }


class TranslationLink:
    """The transforms of a link that only translates (axes parallel to the parent's, R = I,
    omega = alpha = 0), for the motions whose offset is all that changes with time.

    Its matrices are constant: diagonal, by ``(order, sx, sv, sa)``, made once each with the
    values :meth:`StateTransform.from_kinematics` and :meth:`StateTransform.inverse` give for
    R = I; each transform gets copies.
    """

    __slots__ = ("_mats",)

    def __init__(self) -> None:
        self._mats: dict[tuple[int, float, float, float], tuple[np.ndarray, np.ndarray, np.ndarray, type]] = {}

    def _matrices(self, order: int, sx: float, sv: float, sa: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, type]:
        """Forward and inverse matrix, the inverse's offset factors and the transform class."""
        key = (order, sx, sv, sa)
        hit = self._mats.get(key)
        if hit is None:
            scales = (sx, sv, sa)[:order]
            fwd = np.diag(np.repeat(scales, 3))
            inv_diag = [s / ((s * s + s * s + s * s) / 3.0) for s in scales]
            inv = np.diag(np.repeat(inv_diag, 3))
            # unit factors of 1: both matrices are exactly the identity (1 / (3 / 3) = 1), the
            # transforms pure translations, composed without a matrix product
            cls = _Translation if all(s == 1.0 for s in scales) else _StateTransform
            hit = self._mats[key] = (fwd, inv, -np.repeat(inv_diag, 3), cls)
        return hit

    def forward(self, order: int, sx: float, sv: float, sa: float, offset: Sequence[float]) -> _StateTransform:
        """Child->parent transform of the link whose child origin is at ``offset`` (position,
        + velocity (+ acceleration): ``3 * order`` values in the parent's units)."""
        fwd, _, _, cls = self._matrices(order, sx, sv, sa)
        return cls(fwd.copy(), np.asarray(offset, dtype=np.float64))

    def inverse(self, order: int, sx: float, sv: float, sa: float, offset: Sequence[float]) -> _StateTransform:
        """Parent->child transform of the same link (the inverse of :meth:`forward`)."""
        _, inv, neg, cls = self._matrices(order, sx, sv, sa)
        return cls(inv.copy(), neg * np.asarray(offset, dtype=np.float64))


class KeplerMotion(Motion):
    """A body on a two-body elliptic orbit around its parent's origin.

    Elements in the parent's units and axes: ``a`` (length), ``e``, ``i``, ``raan``, ``argp``,
    ``mean_anomaly`` at ``epoch`` (rad, parent time unit), ``mu`` (length^3 / time^2).
    The frame's axes stay parallel to the parent's (a planet-centred inertial frame).
    """

    kind = "kepler"
    #: the parameters that define the orbit, in the order of ``__init__`` and of :meth:`to_dict`
    ELEMENTS = ("mu", "a", "e", "i", "raan", "argp", "mean_anomaly", "epoch")

    def __init__(self, mu, a, e, i=0.0, raan=0.0, argp=0.0, mean_anomaly=0.0, epoch=0.0):
        self.mu = _finite(mu, "kepler.mu")
        self.a = _finite(a, "kepler.a")
        self.e = _finite(e, "kepler.e")
        self.i = _finite(i, "kepler.i")
        self.raan = _finite(raan, "kepler.raan")
        self.argp = _finite(argp, "kepler.argp")
        self.mean_anomaly = _finite(mean_anomaly, "kepler.mean_anomaly")
        self.epoch = _finite(epoch, "kepler.epoch")
        if self.mu <= 0.0:
            raise errors.InvalidDefinitionError(f"kepler.mu must be > 0, got {self.mu!r}", "kepler.mu")
        if self.a <= 0.0:
            raise errors.InvalidDefinitionError(f"kepler.a must be > 0 (elliptic orbits only), got {self.a!r}", "kepler.a")
        if not 0.0 <= self.e < 1.0:
            raise errors.InvalidDefinitionError(
                f"kepler.e must be in [0, 1) (elliptic orbits only), got {self.e!r}", "kepler.e"
            )
        self._n = kepler.mean_motion_checked(self.mu, self.a, self.e, "kepler.a")
        # per-lookup evaluation in math floats (kepler.elements_to_state_scalar: the same
        # arithmetic as the vectorised kepler functions, ~20x cheaper for one state)
        self._rot = kepler.perifocal_rotation_scalar(self.i, self.raan, self.argp)
        # the transform's matrix is constant (axes parallel to the parent's, no rotation)
        self._link = TranslationLink()

    def _rv(self, t: float) -> tuple[float, ...]:
        """Position and velocity at ``t``: ``(x, y, z, vx, vy, vz)``."""
        M = self.mean_anomaly + self._n * (t - self.epoch)
        if not math.isfinite(M):
            raise errors.InvalidDefinitionError(
                f"kepler motion: t = {t!r} is too far from the epoch {self.epoch!r} for a mean anomaly in float64", "t"
            )
        return kepler.elements_to_state_scalar(self.a, self.e, M, self.mu, self._rot)

    def _pva(self, t: float) -> tuple[tuple[float, ...], tuple[float, float, float]]:
        rv = self._rv(t)
        x, y, z = rv[0], rv[1], rv[2]
        k = (x * x + y * y + z * z) ** 1.5
        m = -self.mu
        return rv, (m * x / k, m * y / k, m * z / k)

    def state(self, t: float) -> FrameState:
        rv, acc = self._pva(t)
        return FrameState(np.eye(3), np.array(rv[0:3]), np.array(rv[3:6]), np.array(acc), _ZERO3, _ZERO3)

    def _offset(self, t: float, order: int) -> tuple[float, ...]:
        """The transform's offset: position (+ velocity (+ acceleration)), as in ``_pva``."""
        if order == 3:
            rv, acc = self._pva(t)
            return rv + acc
        rv = self._rv(t)  # the acceleration is not needed: skip it
        return rv if order == 2 else rv[0:3]

    def transform(self, t: float, order: int, sx: float, sv: float, sa: float) -> _StateTransform:
        return self._link.forward(order, sx, sv, sa, self._offset(t, order))

    def inverse_transform(self, t: float, order: int, sx: float, sv: float, sa: float) -> _StateTransform:
        return self._link.inverse(order, sx, sv, sa, self._offset(t, order))

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "kepler", **{name: getattr(self, name) for name in self.ELEMENTS}}


# ---------------------------------------------------------------------- internal models
class _Edge:
    """One captured link of a chain: a motion with the unit factors of its child/parent pair.
    ``origin``: for a link captured as a copy of a frame's motion, that motion (the link it
    stands for: :meth:`same_link`); None where ``motion`` is the frame's motion itself, or is
    not known to be a copy (a chain read from its wire form)."""

    __slots__ = ("motion", "tfac", "sx", "sv", "sa", "inverted", "origin")

    def __init__(self, motion: Motion, tfac: float, sx: float, sv: float, sa: float, inverted: bool,
                 origin: Motion | None = None):
        self.motion, self.tfac, self.sx, self.sv, self.sa, self.inverted = motion, tfac, sx, sv, sa, inverted
        self.origin = origin

    @property
    def link(self) -> Motion:
        """The frame's motion this link stands for: ``origin`` if it is a copy, else ``motion``."""
        return self.motion if self.origin is None else self.origin

    def transform(self, t_tree: float, order: int) -> _StateTransform:
        if self.inverted:
            return self.motion.inverse_transform(t_tree * self.tfac, order, self.sx, self.sv, self.sa)
        return self.motion.transform(t_tree * self.tfac, order, self.sx, self.sv, self.sa)

    def same_link(self, other: "_Edge", ignore_direction: bool = False) -> bool:
        """True if ``other`` stands for this very link (:attr:`link`, the same motion object)
        with the same unit factors (and the same direction unless ``ignore_direction``)."""
        return (
            self.link is other.link
            and (self.tfac, self.sx, self.sv, self.sa) == (other.tfac, other.sx, other.sv, other.sa)
            and (ignore_direction or self.inverted is other.inverted)
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "motion": self.motion.to_dict(),
            "tfac": self.tfac,
            "sx": self.sx,
            "sv": self.sv,
            "sa": self.sa,
            "inverted": self.inverted,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "_Edge":
        return cls(motion_from_dict(d["motion"]), d["tfac"], d["sx"], d["sv"], d["sa"], bool(d["inverted"]))


class ComposedMotion(Motion):
    """Motion of a frame given by a chain of captured edges (applied first to last).

    Used by :meth:`FrameTree.reparent`: the frame's own motion (always the first edge, so a
    sampled frame keeps taking samples), followed by the path from its original parent to its
    current one, captured as motion objects so that later changes of topology cannot break it. ``t`` is in the new parent's time unit; ``to_tree`` converts it back to
    the tree time the captured edges expect.
    """

    kind = "composed"

    def __init__(self, edges: Sequence[_Edge], to_tree: float):
        self.edges = list(edges)
        self.to_tree = float(to_tree)
        self.is_static = all(e.motion.is_static for e in self.edges)

    def transform(self, t: float, order: int, sx: float, sv: float, sa: float) -> _StateTransform:
        t_tree = t * self.to_tree
        T = self.edges[0].transform(t_tree, order)
        for e in self.edges[1:]:
            T = e.transform(t_tree, order) @ T
        return T

    def state(self, t: float) -> FrameState:
        return FrameState.from_transform(self.transform(t, 3, 1.0, 1.0, 1.0))

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "composed", "to_tree": self.to_tree, "edges": [e.to_dict() for e in self.edges]}


# ---------------------------------------------------------------------- intermediate frames
#: segments of history an intermediate frame keeps by default (older ones are dropped, oldest first)
DEFAULT_MAX_SEGMENTS = 4096

_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


class IntermediateMotion(Motion):
    """Motion of an intermediate frame: analytic position, piecewise between jumps.

    Parameters
    ----------
    t_start : sequence of float, length K
        Start time of each segment (parent time unit), strictly increasing.
    epoch : sequence of (3,)
        Per element, the anchor time of the segment's analytic position.
    position, velocity : sequences of (3,)
        Anchor position (parent length unit) and velocity (parent length / time unit).
    critical_position, critical_velocity : (3,), optional
        The frame's critical levels (powers of two), kept for round-off bounds.
    jumps_position, jumps_velocity : (3,) of int, optional
        Jump counters k_P,j and k_V,j as last reported.
    max_segments : int or None
        History kept (None: unbounded).
    """

    kind = "intermediate"
    is_static = False

    def __init__(
        self,
        t_start: Sequence[float],
        epoch: Sequence[Any],
        position: Sequence[Any],
        velocity: Sequence[Any],
        critical_position: Any = None,
        critical_velocity: Any = None,
        jumps_position: Any = None,
        jumps_velocity: Any = None,
        max_segments: int | None = DEFAULT_MAX_SEGMENTS,
        dtype: str = "float32",
    ):
        try:
            ts = list(t_start)
            lengths = (len(ts), len(epoch), len(position), len(velocity))
        except TypeError:
            raise errors.InvalidDefinitionError(
                "intermediate: t_start, epoch, position and velocity must be lists, one element per segment",
                "intermediate.t_start",
            ) from None
        if not ts:
            raise errors.InvalidDefinitionError("intermediate.t_start needs at least one segment", "intermediate.t_start")
        if len(set(lengths)) != 1:
            raise errors.InvalidDefinitionError(
                "intermediate: t_start, epoch, position, velocity must have the same length, got "
                + ", ".join(map(str, lengths)),
                "intermediate.t_start",
            )
        self.max_segments = None if max_segments is None else _integer(max_segments, "intermediate.max_segments", 1)
        if dtype not in ("float32", "float64"):
            raise errors.InvalidDefinitionError(
                f"intermediate.dtype must be 'float32' or 'float64', got {dtype!r}", "intermediate.dtype"
            )
        self.dtype = dtype
        self.critical_position = _single_bit_levels(critical_position, "intermediate.critical_position")
        self.critical_velocity = _single_bit_levels(critical_velocity, "intermediate.critical_velocity")
        self.jumps_position = _jump_counters(jumps_position, "intermediate.jumps_position")
        self.jumps_velocity = _jump_counters(jumps_velocity, "intermediate.jumps_velocity")
        self._lock = threading.Lock()
        # one list of immutable tuples: an append is atomic, readers never see a half segment
        self._segs: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        for k in range(len(ts)):
            self.append(ts[k], epoch[k], position[k], velocity[k])

    @classmethod
    def start(cls, t: float, position: Any, velocity: Any, **kw: Any) -> "IntermediateMotion":
        """A frame with one segment anchored at ``t``: ``P(t') = position + velocity (t' - t)``."""
        return cls([float(t)], [[float(t)] * 3], [position], [velocity], **kw)

    # ------------------------------------------------------------------ history
    def append(self, t_start: float, epoch: Any, position: Any, velocity: Any) -> bool:
        """Add a segment in force from ``t_start``. Returns False (nothing added) when it is the
        same motion as the last segment; refuses a start time before the last one."""
        t = _finite(t_start, "intermediate.t_start")
        try:
            e3 = np.broadcast_to(_float_array(epoch, "intermediate.epoch"), (3,))
        except ValueError:  # not broadcastable to (3,)
            e3 = epoch
        e = _vec3(e3, "intermediate.epoch")
        p = _vec3(position, "intermediate.position")
        v = _vec3(velocity, "intermediate.velocity")
        for a in (e, p, v):
            a.setflags(write=False)
        with self._lock:
            if self._segs:
                last = self._segs[-1]
                if np.array_equal(last[1], e) and np.array_equal(last[2], p) and np.array_equal(last[3], v):
                    return False
                if t < last[0]:
                    raise errors.InvalidDefinitionError(
                        f"intermediate frame jump at t={t!r} is before the last one at t={last[0]!r}; "
                        "jumps must be reported in time order",
                        "intermediate.t_start",
                    )
                if t == last[0]:  # a correction at the same instant replaces the segment
                    segs = self._segs[:-1] + [(t, e, p, v)]
                    self._segs = segs
                    return True
            segs = self._segs + [(t, e, p, v)]
            if self.max_segments is not None and len(segs) > self.max_segments:
                segs = segs[len(segs) - self.max_segments:]
            self._segs = segs  # replaced whole: readers hold the old list or the new one
        return True

    def __len__(self) -> int:
        return len(self._segs)

    def history(self) -> tuple[Any, ...]:
        """The segments and jump counters as they are now, for :meth:`restore_history` (the
        segments are immutable tuples: this copies no array)."""
        return (self._segs, self.jumps_position.copy(), self.jumps_velocity.copy())

    def restore_history(self, history: tuple[Any, ...]) -> None:
        """Put back what :meth:`history` returned (a change that could not be kept)."""
        with self._lock:
            self._segs, self.jumps_position, self.jumps_velocity = history[0], history[1], history[2]

    @property
    def last(self) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """The newest segment ``(t_start, epoch, position, velocity)``."""
        return self._segs[-1]

    @property
    def window(self) -> tuple[float, float]:
        segs = self._segs
        return (segs[0][0], segs[-1][0])

    def segment_at(self, t: float) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """The segment in force at ``t`` (the first one before the history)."""
        segs = self._segs
        k = bisect.bisect_right(segs, t, key=lambda s: s[0]) - 1
        return segs[k if k >= 0 else 0]

    # ------------------------------------------------------------------ evaluation
    def position_velocity(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Frame position and velocity relative to the navigation frame at ``t`` (float64)."""
        _, e, p, v = self.segment_at(t)
        return p + v * (t - e), v

    def state(self, t: float) -> FrameState:
        p, v = self.position_velocity(t)
        return FrameState(_EYE3, p, v, _ZERO3, _ZERO3, _ZERO3)

    def to_dict(self, last: int | None = None) -> dict[str, Any]:
        """The motion map; ``last`` keeps only the newest ``last`` segments (a published window)."""
        segs = self._segs if last is None else self._segs[-last:]
        return {
            "kind": "intermediate",
            "t_start": [s[0] for s in segs],
            "epoch": [s[1].tolist() for s in segs],
            "position": [s[2].tolist() for s in segs],
            "velocity": [s[3].tolist() for s in segs],
            "critical_position": None if self.critical_position is None else self.critical_position.tolist(),
            "critical_velocity": None if self.critical_velocity is None else self.critical_velocity.tolist(),
            "jumps_position": self.jumps_position.tolist(),
            "jumps_velocity": self.jumps_velocity.tolist(),
            "max_segments": self.max_segments,
            "dtype": self.dtype,
        }




def _jump_counters(value: Any, what: str) -> np.ndarray:
    """Jump counters, shape (3,) int64 (zeros when not given)."""
    if value is None:
        return np.zeros(3, dtype=np.int64)
    arr = _vec3(value, what)
    if not np.all(arr == np.round(arr)) or not np.all(np.abs(arr) < 2.0**63):
        raise errors.InvalidDefinitionError(f"{what} must be 3 integers, got {arr.tolist()}", what)
    return arr.astype(np.int64)


_KINDS = {
    "fixed": FixedMotion,
    "uniform": UniformMotion,
    "sampled": SampledMotion,
    "kepler": KeplerMotion,
    "intermediate": IntermediateMotion,
}




def register_kind(kind: str, cls: type) -> None:
    """Add the motion model ``cls`` under ``kind`` to :func:`motion_from_dict`'s registry.

    Modules of models that build on this one register theirs when imported
    (``rfm_server.frames.ephemeris``: ``chebyshev``, ``rotation_model``; the tree imports it), so
    this module imports none of them.

    Raises
    ------
    InvalidDefinitionError
        ``kind`` is taken by another class (field ``kind``).
    """
    if kind == "composed" or _KINDS.get(kind, cls) is not cls:
        raise errors.InvalidDefinitionError(
            f"motion kind {kind!r} is taken by {_KINDS.get(kind, ComposedMotion).__name__}", "kind")
    _KINDS[kind] = cls


def motion_from_dict(d: dict[str, Any]) -> Motion:
    """Rebuild a motion model from its :meth:`Motion.to_dict` form; refuses unknown kinds
    and unknown or missing fields with an :class:`InvalidDefinitionError` naming them."""
    if not isinstance(d, dict):
        raise errors.InvalidDefinitionError(f"motion must be a mapping with a 'kind', got {type(d).__name__}", "motion")
    kind = d.get("kind")
    if kind == "composed":
        try:
            return ComposedMotion([_Edge.from_dict(e) for e in d["edges"]], d["to_tree"])
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, errors.InvalidDefinitionError):
                raise
            raise errors.InvalidDefinitionError(
                f"bad fields for motion kind 'composed' (needs 'edges' and 'to_tree'): {type(exc).__name__}: {exc}",
                "motion",
            ) from None
    cls = _KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise errors.InvalidDefinitionError(
            f"unknown motion kind {kind!r}; known: {', '.join(list(_KINDS) + ['composed'])}",
            "motion.kind",
        )
    params = {k: v for k, v in d.items() if k != "kind"}
    try:
        return cls(**params)
    except TypeError as exc:
        raise errors.InvalidDefinitionError(f"bad fields for motion kind {kind!r}: {exc}", "motion") from None
