"""State transforms between two frames at one instant.

**Direction** (stated here once for the whole core): ``FrameTree.transform(target, source, t)``
returns ``T_source2target``, which maps coordinates given in ``source`` into ``target``. A
:class:`StateTransform` named ``T_a2b`` maps kinematic states given in frame ``a`` into frame
``b``. It is the affine map ``y = M @ x + c`` on stacked (position, velocity[, acceleration])
vectors, with ``M`` block lower triangular (``docs/design.md`` section 3)::

    [x_b]   [sx R           0       0   ] [x_a]   [p]
    [v_b] = [sx Rdot      sv R      0   ] [v_a] + [v]
    [a_b]   [sx Rddot   2 sv Rdot  sa R ] [a_a]   [a]

``order`` is the number of kinematic levels kept: 1 (positions), 2 (positions and velocities,
the shape of SPICE's ``sxform`` plus an offset) or 3 (with accelerations).
Composition reads like matrices: ``T_a2c = T_b2c @ T_a2b``.
"""

from __future__ import annotations

import numpy as np

from rfm_server.frames import errors

__all__ = ["StateTransform", "Translation"]

#: rows per block of a batch apply: 4096 x 6 x 6 multiply-adds stay below OpenBLAS's threshold
#: for a threaded GEMM (65536 x 4), see :meth:`StateTransform.apply`
_CHUNK_ROWS = 4096
_F64 = np.dtype(np.float64)
_dot = np.dot


def _inv_scaled_rotation(d: np.ndarray) -> np.ndarray:
    """Inverse of ``s * R`` (R a rotation): ``R.T / s``, with ``s**2`` read off the block."""
    s2 = float(np.einsum("ij,ij->", d, d)) / 3.0
    return d.T / s2


class StateTransform:
    """Affine map ``T_a2b`` of kinematic states from a source frame ``a`` to a target frame ``b``.

    Parameters
    ----------
    matrix : ndarray, shape (3*order, 3*order)
        ``M``, block lower triangular (module docstring); not copied.
    offset : ndarray, shape (3*order,)
        ``c``: the source origin's position (+ velocity (+ acceleration)) in the target frame,
        target units; not copied. Its length sets ``order``.

    Attributes
    ----------
    matrix : ndarray, shape (3*order, 3*order)
    offset : ndarray, shape (3*order,)
    order : int
        1, 2 or 3 kinematic levels.

    Notes
    -----
    A transform that :meth:`FrameTree.transform` returns from its cache of static paths has
    read-only arrays; build a new one (or copy the arrays) to change it.
    """

    __slots__ = ("matrix", "offset", "order")

    def __init__(self, matrix: np.ndarray, offset: np.ndarray):
        self.matrix = matrix
        self.offset = offset
        self.order = offset.shape[0] // 3

    # ------------------------------------------------------------------ construction
    @classmethod
    def identity(cls, order: int = 2) -> "StateTransform":
        """``T_a2a``: the identity of ``order`` 1, 2 or 3 (``matrix`` shape (3*order, 3*order))."""
        return cls(np.eye(3 * order), np.zeros(3 * order))

    @classmethod
    def from_kinematics(
        cls,
        R: np.ndarray,
        p: np.ndarray,
        v: np.ndarray,
        a: np.ndarray,
        omega: np.ndarray,
        alpha: np.ndarray,
        sx: float = 1.0,
        sv: float = 1.0,
        sa: float = 1.0,
        order: int = 2,
    ) -> "StateTransform":
        """``T_child2parent`` of a frame whose state relative to its parent is given.

        Parameters
        ----------
        R : ndarray, shape (3, 3)
            ``R_child2parent``: rotates child coordinates into parent axes.
        p, v, a : ndarray, shape (3,)
            The child origin's position, velocity and acceleration in parent axes and units
            (``a`` is read only for ``order`` 3, ``v`` for ``order`` >= 2).
        omega, alpha : ndarray, shape (3,)
            The child's angular velocity (rad per parent time unit) and angular acceleration
            (rad per parent time unit squared), parent axes.
        sx, sv, sa : float
            Parent length, velocity and acceleration units per child unit (1.0: same units).
        order : int
            1, 2 or 3 kinematic levels.

        Returns
        -------
        StateTransform
            ``T_child2parent``, ``matrix`` shape (3*order, 3*order).
        """
        # a unit factor of 1.0 skips its (exact) multiplication: fewer small numpy calls
        n = 3 * order
        m = np.zeros((n, n))
        off = np.empty(n)
        m[0:3, 0:3] = R if sx == 1.0 else sx * R
        off[0:3] = p
        if order >= 2:
            w0, w1, w2 = omega.tolist() if isinstance(omega, np.ndarray) else omega
            wx = np.array([[0.0, -w2, w1], [w2, 0.0, -w0], [-w1, w0, 0.0]])
            rdot = wx @ R
            m[3:6, 0:3] = rdot if sx == 1.0 else sx * rdot
            m[3:6, 3:6] = R if sv == 1.0 else sv * R
            off[3:6] = v
            if order == 3:
                a0, a1, a2 = alpha.tolist() if isinstance(alpha, np.ndarray) else alpha
                ax = np.array([[0.0, -a2, a1], [a2, 0.0, -a0], [-a1, a0, 0.0]])
                rddot = (ax + wx @ wx) @ R
                m[6:9, 0:3] = rddot if sx == 1.0 else sx * rddot
                m[6:9, 3:6] = 2.0 * sv * rdot
                m[6:9, 6:9] = R if sa == 1.0 else sa * R
                off[6:9] = a
        return cls(m, off)

    # ------------------------------------------------------------------ algebra
    def __matmul__(self, other: "StateTransform") -> "StateTransform":
        """Composition ``T_a2c = T_b2c @ T_a2b`` (``self`` is ``T_b2c``, ``other`` ``T_a2b``).

        Parameters
        ----------
        other : StateTransform
            ``T_a2b``, of the same order.

        Returns
        -------
        StateTransform
            ``T_a2c``: ``other`` applied first.

        Raises
        ------
        InvalidDefinitionError
            If the orders differ.
        """
        if self.order != other.order:
            raise errors.InvalidDefinitionError(
                f"cannot compose transforms of order {self.order} and {other.order}; truncate the higher one"
            )
        # np.dot: the same BLAS calls as ``@`` for these 2-d x 2-d and 2-d x 1-d products
        # (bit-identical results, tests/test_compose_fast.py), with less dispatch overhead
        m = self.matrix
        if type(self) is Translation:
            # I @ M = M and I @ c = c: the same numbers as the products (a sum of one term and
            # zeros is exact), except that a -0.0 of M or c stays -0.0
            cls = Translation if type(other) is Translation else StateTransform
            return cls(other.matrix.copy(), other.offset + self.offset)
        if type(other) is Translation:  # M @ I = M (same remark)
            return StateTransform(m.copy(), _dot(m, other.offset) + self.offset)
        return StateTransform(_dot(m, other.matrix), _dot(m, other.offset) + self.offset)

    def inverse(self) -> "StateTransform":
        """``T_b2a`` of this ``T_a2b``, computed block by block (the diagonal blocks are scaled
        rotations, inverted by transposition), more accurate than a general matrix inverse.

        Returns
        -------
        StateTransform
            The inverse map, same order.
        """
        L = self.matrix
        k = self.order
        B = np.zeros_like(L)
        B00 = _inv_scaled_rotation(L[0:3, 0:3])
        B[0:3, 0:3] = B00
        if k >= 2:
            B11 = _inv_scaled_rotation(L[3:6, 3:6])
            B10 = -B11 @ L[3:6, 0:3] @ B00
            B[3:6, 3:6] = B11
            B[3:6, 0:3] = B10
            if k == 3:
                B22 = _inv_scaled_rotation(L[6:9, 6:9])
                B[6:9, 6:9] = B22
                B[6:9, 3:6] = -B22 @ L[6:9, 3:6] @ B11
                B[6:9, 0:3] = -B22 @ (L[6:9, 0:3] @ B00 + L[6:9, 3:6] @ B10)
        return StateTransform(B, -(B @ self.offset))

    def truncated(self, order: int) -> "StateTransform":
        """The same map keeping only the first ``order`` kinematic levels.

        Parameters
        ----------
        order : int
            1 to ``self.order``.

        Returns
        -------
        StateTransform
            Views of this transform's arrays (``matrix`` shape (3*order, 3*order)).
        """
        n = 3 * order
        return StateTransform(self.matrix[:n, :n], self.offset[:n])

    # ------------------------------------------------------------------ application
    def apply(self, states, keep_dtype: bool = False) -> np.ndarray:
        """Express states given in the source frame in the target frame: ``y = M @ x + c``.

        Parameters
        ----------
        states : array_like, shape (3,), (6,), (9,), (n, 3), (n, 6) or (n, 9)
            Positions (source length unit), + velocities, + accelerations (source units). The
            width must not exceed ``3 * order``.
        keep_dtype : bool
            Return the input's dtype (e.g. float32) instead of float64; the arithmetic is
            float64 either way.

        Returns
        -------
        ndarray, same shape as ``states``
            The states in the target frame and its units.

        Raises
        ------
        InvalidDefinitionError
            For values that are not numbers, a shape not listed above, or a width beyond the
            transform's order (``field`` ``"states"``).
        """
        try:
            x = np.asarray(states)
        except (TypeError, ValueError):  # a ragged list
            x = np.empty(0, dtype=object)
        width = x.shape[-1] if x.ndim else 0
        if x.ndim not in (1, 2) or width not in (3, 6, 9) or (x.dtype is not _F64 and x.dtype.kind not in "biuf"):
            raise errors.InvalidDefinitionError(
                f"states must be numbers of shape (3|6|9,) or (N, 3|6|9), got {x.dtype} of shape {x.shape}", "states"
            )
        if width > 3 * self.order:
            raise errors.InvalidDefinitionError(
                f"states of width {width} need a transform of order {width // 3}, this one has order {self.order}",
                "states",
            )
        if width == 3 * self.order:
            m, c = self.matrix, self.offset
        else:
            m, c = self.matrix[:width, :width], self.offset[:width]
        xf = x if x.dtype is _F64 else x.astype(np.float64, copy=False)
        if x.ndim == 2 and x.shape[0] > _CHUNK_ROWS:
            # in blocks small enough that OpenBLAS stays on one thread: its threaded GEMM on a
            # tall (N, 6) x (6, 6) product is up to 50x slower when the other cores are busy
            # (docs/BENCHMARKS.md, core section); single-threaded it costs ~10%
            out = np.empty(x.shape, dtype=np.float64)
            mt = m.T
            for s in range(0, x.shape[0], _CHUNK_ROWS):
                o = out[s : s + _CHUNK_ROWS]
                np.matmul(xf[s : s + _CHUNK_ROWS], mt, out=o)
                o += c
        else:
            out = xf @ m.T
            out += c
        if keep_dtype and x.dtype != out.dtype:
            return out.astype(x.dtype)
        return out

    def as_matrix4(self) -> np.ndarray:
        """Homogeneous matrix of the position part (paper eqs. 3-5).

        Returns
        -------
        ndarray, shape (4, 4)
            ``H_a2b`` with ``H[:3, :3] = sx R`` and ``H[:3, 3]`` the source origin in the target.
        """
        h = np.eye(4)
        h[0:3, 0:3] = self.matrix[0:3, 0:3]
        h[0:3, 3] = self.offset[0:3]
        return h

    @property
    def rotation(self) -> np.ndarray:
        """``R_a2b``, shape (3, 3): the source->target rotation, unit scale removed."""
        d = self.matrix[0:3, 0:3]
        return d / np.sqrt(float(np.einsum("ij,ij->", d, d)) / 3.0)

    @property
    def scale(self) -> float:
        """Target length units per source length unit (1.0 for the same units)."""
        d = self.matrix[0:3, 0:3]
        return float(np.sqrt(np.einsum("ij,ij->", d, d) / 3.0))

    @property
    def translation(self) -> np.ndarray:
        """Position of the source origin in the target frame, shape (3,), target length unit."""
        return self.offset[0:3]

    def __repr__(self) -> str:
        return f"StateTransform(order={self.order}, translation={self.offset[:3].tolist()})"


class Translation(StateTransform):
    """A :class:`StateTransform` whose matrix is exactly the identity (a pure translation, e.g.
    a Kepler link between frames of the same units); composing with one skips the matrix
    product. The caller guarantees ``matrix`` is the identity."""

    __slots__ = ()
