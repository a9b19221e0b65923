"""The frame tree: the Reference Frame Manager's core.

Frames are nodes; each frame's definition links it to its definition frame (its parent) with a
motion model. One frame, chosen at runtime, is the **global frame**: the top of the tree for depth
enumeration. Changing it (:meth:`FrameTree.set_global`) re-orients the links without touching any
definition, so nothing moves in space.

A transformation path between two frames is the forward path from the source up to the shared
node followed by the reverse path down to the target (paper Fig. 3), found by depth enumeration:
the deeper side climbs until both sides have the same depth, then both climb together until they
meet. Paths are created on first request and cached; the cache is cleared exactly when the
topology changes (a removal, a change of parent or of units, a change of global frame), never on
a motion update. The transform is composed along the path (paper eq. 12)::

    T_source2target = inverse(T_target2shared) @ T_source2shared

>>> from rfm_server.frames.motion import FixedMotion
>>> tree = FrameTree("world")
>>> _ = tree.add("a", "world", FixedMotion([1.0, 0.0, 0.0]))
>>> _ = tree.add("b", "world", FixedMotion([0.0, 2.0, 0.0]))
>>> tree.path("b", "a")
['a', 'world', 'b']
>>> tree.transform_states("b", "a", 0.0, [0.0, 0.0, 0.0]).tolist()
[1.0, -2.0, 0.0]
"""

from __future__ import annotations

import math
import threading
from collections import deque
from typing import Any, Iterable, Iterator

import numpy as np

from rfm_server.frames import ephemeris as _ephemeris  # noqa: F401 -- registers the chebyshev, rotation_model kinds
from rfm_server.frames import errors
from rfm_server.frames.motion import ComposedMotion as _ComposedMotion
from rfm_server.frames.motion import FixedMotion as _FixedMotion
from rfm_server.frames.motion import Motion as _Motion
from rfm_server.frames.motion import SampledMotion as _SampledMotion
from rfm_server.frames.motion import _Edge
from rfm_server.frames.motion import motion_from_dict as _motion_from_dict
from rfm_server.frames.names import validate_frame_name
from rfm_server.frames.rotations import matrix_to_quat as _matrix_to_quat
from rfm_server.frames.transforms import StateTransform as _StateTransform
from rfm_server.frames.units import length_unit_m as _length_unit_m
from rfm_server.frames.units import time_unit_s as _time_unit_s

__all__ = ["Frame", "FrameTree", "validate_frame_name"]

_PATH_CACHE_LIMIT = 200_000


class Frame:
    """A reference frame: a name, its definition frame and its motion relative to it.

    ``length_unit`` and ``time_unit`` are the units of coordinates expressed in this frame.
    ``depth`` counts links from the global frame.
    """

    __slots__ = (
        "name",
        "parent",
        "motion",
        "length_unit",
        "time_unit",
        "owner",
        "metadata",
        "stale",
        "children",
        "depth",
        "_up",
        "_up_edge",
        "_up_inverted",
        "_tfac",
        "_motion_time_unit",
        "_sx",
        "_sv",
        "_sa",
        "_static",
    )

    def __init__(self, name, parent, motion, length_unit, time_unit, owner, metadata):
        self.name: str = name
        self.parent: str | None = parent
        self.motion: _Motion | None = motion
        self.length_unit: str = length_unit
        self.time_unit: str = time_unit
        self.owner: str | None = owner
        self.metadata: dict[str, Any] = dict(metadata or {})
        self.stale = False
        self.children: set[str] = set()
        self.depth = 0
        self._up: Frame | None = None  # next frame towards the global frame
        self._up_edge: Frame | None = None  # frame whose definition is the link to _up
        self._up_inverted = False  # True when the link is traversed against its definition
        self._tfac = 1.0
        self._motion_time_unit = time_unit  # the parent's time unit, once linked
        self._sx = self._sv = self._sa = 1.0
        self._static: dict[tuple[int, bool], _StateTransform] | None = None

    def edge(self, t: float, order: int) -> _StateTransform:
        """``T_self2parent`` at tree time ``t``."""
        return self.motion.transform(t * self._tfac, order, self._sx, self._sv, self._sa)  # type: ignore[union-attr]

    def _step(self, t: float, order: int, down: bool = False) -> _StateTransform:
        """Transform from this frame to the next one towards the global frame
        (``down``: the other way, from the next one to this frame)."""
        e = self._up_edge
        assert e is not None
        inverted = self._up_inverted is not down
        cache = e._static
        if cache is not None:
            key = (order, inverted)
            T = cache.get(key)
            if T is None:
                T = e.edge(0.0, order)
                if inverted:
                    T = T.inverse()
                cache[key] = _frozen(T)
            return T
        try:
            if inverted:
                return e.motion.inverse_transform(t * e._tfac, order, e._sx, e._sv, e._sa)  # type: ignore[union-attr]
            return e.motion.transform(t * e._tfac, order, e._sx, e._sv, e._sa)  # type: ignore[union-attr]
        except errors.ExtrapolationError as exc:
            # the motion knows only its own times: name the frame and the unit they are in
            raise type(exc)(f"frame {e.name!r} (motion times in {e._motion_time_unit} of its parent "
                            f"{e.parent!r}): {exc.message}", exc.field) from None

    def captured_edge(self) -> _Edge:
        """This frame's definition as a chain edge: ``T_self2parent`` at tree time."""
        return _Edge(self.motion, self._tfac, self._sx, self._sv, self._sa, False)  # type: ignore[arg-type]

    def captured_step(self, down: bool) -> _Edge:
        """The link of :meth:`_step` as a chain edge (``down``: towards this frame)."""
        e = self._up_edge
        assert e is not None
        return _Edge(e.motion, e._tfac, e._sx, e._sv, e._sa, self._up_inverted is not down)  # type: ignore[arg-type]

    def __repr__(self) -> str:
        return f"Frame({self.name!r}, parent={self.parent!r}, motion={getattr(self.motion, 'kind', None)!r})"


class FrameTree:
    """Registry of frames, with paths, path cache and transforms.

    Parameters
    ----------
    root : str
        Name of the first frame, the root of all definitions, and the initial global frame.
    length_unit, time_unit : str
        Units of the root frame. Query times ``t`` are float64 in the root's time unit.
    """

    def __init__(self, root: str = "global", length_unit: str = "m", time_unit: str = "s"):
        validate_frame_name(root, "root")
        _length_unit_m(length_unit, "length_unit")
        self._time_unit_s = _time_unit_s(time_unit, "time_unit")
        self._frames: dict[str, Frame] = {}
        self._lock = threading.RLock()
        self._paths: dict[tuple[str, str], tuple[tuple[Frame, ...], tuple[Frame, ...], str]] = {}
        self.topology_version = 0
        # T_source2target of paths whose every link is static, by (target, source, order):
        # cleared on topology changes and on motion updates of a static frame
        self._static_paths: dict[tuple[str, str, int], _StateTransform] = {}
        self._static_version = 0
        self.path_cache_hits = 0
        self.path_cache_misses = 0
        frame = Frame(root, None, None, length_unit, time_unit, None, None)
        self._frames[root] = frame
        self.root = root
        self.global_frame = root

    # ------------------------------------------------------------------ introspection
    @property
    def time_unit(self) -> str:
        return self._frames[self.root].time_unit

    def __contains__(self, name: object) -> bool:
        return self._known(name)

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._frames))

    def _known(self, name: Any) -> bool:
        """True if ``name`` is a frame of the tree (False for an unhashable value)."""
        try:
            return name in self._frames
        except TypeError:
            return False

    def frame(self, name: str) -> Frame:
        """The :class:`Frame` called ``name``.

        Raises
        ------
        UnknownFrameError
            If there is none; the message counts the frames and names the global frame.
        """
        try:
            return self._frames[name]
        except (KeyError, TypeError):
            raise errors.UnknownFrameError(self._unknown(name)) from None

    def _unknown(self, name: Any) -> str:
        return f"unknown frame {name!r} ({len(self._frames)} frames known; global frame is {self.global_frame!r})"

    def frames(self) -> list[str]:
        """Names in definition order (every parent before its children)."""
        return self.subtree(self.root)

    def subtree(self, name: str) -> list[str]:
        """``name`` and every frame defined below it, parents first."""
        with self._lock:
            self.frame(name)
            out: list[str] = []
            todo = deque([name])
            while todo:
                n = todo.popleft()
                out.append(n)
                todo.extend(sorted(self._frames[n].children))
            return out

    def children(self, name: str) -> list[str]:
        """Names of the frames defined relative to ``name``, sorted."""
        return sorted(self.frame(name).children)

    def depth(self, name: str) -> int:
        """Number of links between ``name`` and the global frame."""
        return self.frame(name).depth

    # ------------------------------------------------------------------ definitions
    def add(
        self,
        name: str,
        parent: str,
        motion: _Motion,
        length_unit: str | None = None,
        time_unit: str | None = None,
        owner: str | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> Frame:
        """Register a new frame defined relative to ``parent``.

        Parameters
        ----------
        name : str
            The new frame's name (:mod:`~rfm_server.frames.names` rule).
        parent : str
            Its definition frame, already in the tree.
        motion : Motion
            Its motion relative to ``parent``, in the parent's axes and units.
        length_unit, time_unit : str, optional
            Units of coordinates expressed in the new frame; default the parent's.
        owner : str, optional
            The client that may update or remove it.
        metadata : dict, optional
            Free-form attributes, copied.

        Returns
        -------
        Frame
            The new frame (a leaf: no cached path changes).

        Raises
        ------
        InvalidNameError
            For a name that breaks the rule.
        DuplicateFrameError
            If ``name`` is taken.
        CycleError
            If ``parent`` is ``name``.
        UnknownFrameError
            For an unknown ``parent``.
        InvalidDefinitionError
            For a ``motion`` that is not a :class:`Motion`, unknown units or metadata that is
            not a mapping (``field`` names which).
        """
        with self._lock:
            validate_frame_name(name, "name")
            if name in self._frames:
                raise errors.DuplicateFrameError(
                    f"frame {name!r} already exists (defined relative to {self._frames[name].parent!r}); "
                    "use redefine to change it",
                    "name",
                )
            if name == parent:
                raise errors.CycleError(f"frame {name!r} cannot be its own definition frame", "parent")
            if not self._known(parent):
                raise errors.UnknownFrameError(f"definition frame {parent!r} of new frame {name!r} is unknown", "parent")
            if not isinstance(motion, _Motion):
                raise errors.InvalidDefinitionError(f"motion of frame {name!r} must be a Motion, got {type(motion).__name__}", "motion")
            par = self._frames[parent]
            lu = par.length_unit if length_unit is None else length_unit
            tu = par.time_unit if time_unit is None else time_unit
            _length_unit_m(lu, "length_unit")
            _time_unit_s(tu, "time_unit")
            if metadata is not None and not isinstance(metadata, dict):
                raise errors.InvalidDefinitionError(f"metadata of frame {name!r} must be a mapping", "metadata")
            f = Frame(name, parent, motion, lu, tu, owner, metadata)
            self._set_scales(f)
            f._static = {} if motion.is_static else None
            self._frames[name] = f
            par.children.add(name)
            # a new leaf changes no existing path: orient it and leave the cache alone
            f._up, f._up_edge, f._up_inverted, f.depth = par, f, False, par.depth + 1
            return f

    def _set_scales(self, f: Frame) -> None:
        par = self._frames[f.parent]  # type: ignore[index]
        sx = _length_unit_m(f.length_unit) / _length_unit_m(par.length_unit)
        tratio = _time_unit_s(par.time_unit) / _time_unit_s(f.time_unit)
        f._sx, f._sv, f._sa = sx, sx * tratio, sx * tratio * tratio
        f._tfac = self._time_unit_s / _time_unit_s(par.time_unit)
        f._motion_time_unit = par.time_unit
        if f._static is not None:  # cached static links were computed with the old factors
            f._static = {}

    def update_motion(self, name: str, motion: _Motion) -> None:
        """Replace a frame's motion, same parent: a motion update, the path cache stays.

        Raises
        ------
        UnknownFrameError
            For an unknown ``name``.
        InvalidDefinitionError
            For the root of the definitions, or a ``motion`` that is not a :class:`Motion`.
        """
        with self._lock:
            f = self._definable(name)
            if not isinstance(motion, _Motion):
                raise errors.InvalidDefinitionError(f"motion of frame {name!r} must be a Motion, got {type(motion).__name__}", "motion")
            self._set_motion(f, motion)

    def add_samples(self, name: str, t, position, velocity=None, orientation=None, angular_velocity=None) -> int:
        """Append samples to a sampled frame.

        A sampled frame that was re-parented (any number of times) keeps taking samples: they
        stay expressed relative to the definition frame its owner sampled it in (the first
        link of its :class:`ComposedMotion`), so an owner that never heard of the re-parenting
        goes on publishing as before.

        Parameters
        ----------
        name : str
            A frame whose motion is a :class:`SampledMotion` (possibly re-parented).
        t : array_like, shape (n,)
            Sample times, strictly increasing and after the last sample held, in the time unit
            of the frame the samples are relative to.
        position : array_like, shape (n, 3)
            The frame origin's positions, that frame's axes and length unit.
        velocity, angular_velocity : array_like, shape (n, 3), optional
            Velocities and angular velocities (rad per time unit); zeros if not given.
        orientation : array_like, shape (n, 4), optional
            Unit quaternions ``q_self2parent``; identity if not given.

        Returns
        -------
        int
            The number of samples held after the append.

        Raises
        ------
        UnknownFrameError
            For an unknown ``name``.
        InvalidDefinitionError
            For a frame that is not sampled, or samples refused by
            :meth:`SampledMotion.add_samples` (none of them is kept).
        """
        with self._lock:
            return self._sampled(name).add_samples(t, position, velocity, orientation, angular_velocity)

    def add_one_sample(self, name: str, t: float, position: np.ndarray) -> int | None:
        """:meth:`add_samples` of one sample after the last one held: ``t`` a finite time,
        ``position`` a finite float64 array of shape (3,), zero velocities, identity orientation
        (as a one-sample update decoded from the wire carries it). Returns the number of samples
        held after the append; None, keeping nothing, where ``t`` is not after the last sample
        (:meth:`add_samples` then says what is wrong, or :meth:`held_prefix` that it is held).
        Input of another form, and a frame that takes no samples, as :meth:`add_samples`
        (:meth:`SampledMotion.add_one`)."""
        with self._lock:
            return self._sampled(name).add_one(t, position)

    def sampled_frame(self, name: str) -> tuple[Frame, _SampledMotion] | None:
        """The frame ``name`` and the sampled motion that takes its samples (:meth:`add_samples`),
        or None for an unknown frame or one that takes no samples."""
        with self._lock:
            f = self._frames.get(name)
            if f is None or f.parent is None:
                return None
            m = f.motion
            if isinstance(m, _ComposedMotion) and isinstance(m.edges[0].motion, _SampledMotion):
                m = m.edges[0].motion
            return (f, m) if isinstance(m, _SampledMotion) else None

    def append_checked_sample_to(self, motion: _SampledMotion, t: float, position: np.ndarray) -> int | None:
        """:meth:`add_one_sample` to the sampled motion of a frame as :meth:`sampled_frame` gave
        it (the caller keeps the tree from changing in between), of a sample its caller has
        checked (:meth:`SampledMotion.append_checked`: a finite float time, a finite float64
        position of shape (3,))."""
        with self._lock:
            return motion.append_checked(t, position)

    def _sampled(self, name: str) -> _SampledMotion:
        """The sampled motion that takes the samples of ``name`` (lock held): its own, or the
        first link of a re-parented one; refused for any other frame."""
        got = self.sampled_frame(name)
        if got is None:
            f = self._definable(name)  # unknown, or the root: refused there
            raise errors.InvalidDefinitionError(
                f"frame {name!r} has a {f.motion.kind!r} motion; samples need a 'sampled' one"  # type: ignore[union-attr]
            )
        return got[1]

    def unheld(self, name: str, samples: dict[str, Any]) -> dict[str, Any] | None:
        """``samples`` (a map of ``t``, ``position`` and the optional sample fields, as a
        ``frame_update`` carries them) without the leading ones the sampled frame ``name``
        holds already, exactly (:meth:`held_prefix`); None when it holds every one."""
        k = self.held_prefix(name, samples["t"], samples["position"], samples.get("velocity"),
                             samples.get("orientation"), samples.get("angular_velocity"))
        if not k:
            return samples
        n = np.asarray(samples["t"]).ravel().shape[0]
        if k >= n:
            return None
        out = dict(samples)
        for key in ("t", "position", "velocity", "orientation", "angular_velocity"):
            v = out.get(key)
            if v is not None and len(v) == n:
                out[key] = v[k:]
        return out

    def held_prefix(self, name: str, t, position, velocity=None, orientation=None, angular_velocity=None) -> int:
        """:meth:`SampledMotion.held_prefix` of the sampled frame ``name`` (0 for any other)."""
        with self._lock:
            f = self._frames.get(name)
            m = None if f is None else f.motion
            if isinstance(m, _ComposedMotion) and isinstance(m.edges[0].motion, _SampledMotion):
                m = m.edges[0].motion
            if not isinstance(m, _SampledMotion):
                return 0
            return m.held_prefix(t, position, velocity, orientation, angular_velocity)

    def redefine(
        self,
        name: str,
        motion: _Motion | None = None,
        parent: str | None = None,
        length_unit: str | None = None,
        time_unit: str | None = None,
    ) -> None:
        """Change a frame's definition in place: its motion, its parent, its units.

        A new parent or new units change the topology (the path cache is cleared); a new motion
        alone is a motion update. The frame moves in space to where the new definition puts it
        (compare :meth:`reparent`, which keeps it where it is).

        Parameters
        ----------
        name : str
            The frame to change.
        motion : Motion, optional
            Its new motion, relative to the new parent; required with a new parent.
        parent : str, optional
            Its new definition frame.
        length_unit, time_unit : str, optional
            New units of coordinates in the frame (its children's unit factors follow).

        Raises
        ------
        UnknownFrameError
            For an unknown ``name`` or ``parent``.
        CycleError
            If ``parent`` is the frame or defined below it.
        InvalidDefinitionError
            For the root of the definitions, a new parent without a motion, a ``motion`` that is
            not a :class:`Motion`, or unknown units.
        """
        with self._lock:
            f = self._definable(name)
            new_parent = f.parent if parent is None else parent
            if motion is None and new_parent != f.parent:
                raise errors.InvalidDefinitionError(
                    f"redefining frame {name!r} relative to {new_parent!r} needs its motion there; "
                    "use reparent to keep its motion in space"
                )
            if new_parent != f.parent:
                self._check_parent(f, new_parent)
            if motion is not None and not isinstance(motion, _Motion):
                raise errors.InvalidDefinitionError(f"motion of frame {name!r} must be a Motion, got {type(motion).__name__}", "motion")
            lu = f.length_unit if length_unit is None else length_unit
            tu = f.time_unit if time_unit is None else time_unit
            _length_unit_m(lu, "length_unit")
            _time_unit_s(tu, "time_unit")
            topology = new_parent != f.parent or lu != f.length_unit or tu != f.time_unit
            if motion is not None:
                self._set_motion(f, motion)
            if not topology:
                return
            if new_parent != f.parent:
                self._frames[f.parent].children.discard(name)  # type: ignore[index]
                self._frames[new_parent].children.add(name)
                f.parent = new_parent
            f.length_unit, f.time_unit = lu, tu
            self._set_scales(f)
            for c in f.children:
                self._set_scales(self._frames[c])
            self._topology_changed()

    def reparent(self, name: str, new_parent: str) -> None:
        """Define ``name`` relative to ``new_parent`` keeping its motion in space unchanged.

        The new motion is the old one followed by the path from the old parent to the new one,
        captured as it is now (a :class:`ComposedMotion`; a :class:`FixedMotion` when every link
        involved is static). The chain stays flat over repeated re-parentings, a link followed
        by its inverse cancels, and re-parenting back to the original definition frame restores
        the original motion object. Clears the path cache.

        Parameters
        ----------
        name : str
            The frame to move in the tree (not in space).
        new_parent : str
            Its new definition frame; the same parent is a no-op.

        Raises
        ------
        FrameError
            The errors of :meth:`redefine` with a new parent: :class:`UnknownFrameError`,
            :class:`CycleError`, :class:`InvalidDefinitionError` for the root of the definitions.
        """
        with self._lock:
            f = self._definable(name)
            if new_parent == f.parent:
                return
            self._check_parent(f, new_parent)
            src_steps, tgt_steps, _ = self._steps(new_parent, f.parent)  # type: ignore[arg-type]
            # a frame re-parented before contributes its captured edges, not itself: the chain
            # stays flat, so its first edge is still the motion its owner defined
            chain = list(f.motion.edges) if isinstance(f.motion, _ComposedMotion) else [f.captured_edge()]
            chain += [_as_now(fr.captured_step(False)) for fr in src_steps]
            chain += [_as_now(fr.captured_step(True)) for fr in reversed(tgt_steps)]
            chain = _cancel_inverse_pairs(chain)
            self._frames[f.parent].children.discard(name)  # type: ignore[index]
            self._frames[new_parent].children.add(name)
            f.parent = new_parent
            self._set_scales(f)
            motion: _Motion
            if len(chain) == 1 and chain[0].same_link(_Edge(chain[0].motion, f._tfac, f._sx, f._sv, f._sa, False)):
                motion = chain[0].motion  # back where it was defined: the owner's motion itself
            else:
                composed = _ComposedMotion(chain, 1.0 / f._tfac)
                if composed.is_static:
                    T = composed.transform(0.0, 1, 1.0, 1.0, 1.0)
                    motion = _FixedMotion(T.offset[0:3], _matrix_to_quat(T.rotation))
                else:
                    motion = composed
            f.motion = motion
            f._static = {} if motion.is_static else None
            self._topology_changed()

    def remove(self, name: str, recursive: bool = False) -> list[str]:
        """Remove a frame (and, with ``recursive``, every frame defined below it).

        Parameters
        ----------
        name : str
            The frame to remove.
        recursive : bool
            Also remove the frames defined below it.

        Returns
        -------
        list of str
            The names removed, parents first.

        Raises
        ------
        UnknownFrameError
            For an unknown ``name``.
        InvalidDefinitionError
            For the root of the definitions, a frame with children without ``recursive``, or a
            subtree holding the global frame.
        """
        with self._lock:
            f = self._definable(name)
            doomed = self.subtree(name)
            if len(doomed) > 1 and not recursive:
                raise errors.InvalidDefinitionError(
                    f"frame {name!r} has {len(doomed) - 1} frames defined below it "
                    f"({', '.join(doomed[1:6])}{'...' if len(doomed) > 6 else ''}); remove them first or pass recursive"
                )
            if self.global_frame in doomed:
                raise errors.InvalidDefinitionError(
                    f"cannot remove frame {name!r}: the global frame {self.global_frame!r} is at or below it; "
                    "choose another global frame first"
                )
            self._frames[f.parent].children.discard(name)  # type: ignore[index]
            for n in doomed:
                del self._frames[n]
            self._topology_changed()
            return doomed

    def set_global(self, name: str) -> None:
        """Make ``name`` the global frame (the top of the tree for depths); nothing moves in space.

        Re-orients the links and clears the path cache; no definition changes.

        Raises
        ------
        UnknownFrameError
            For an unknown ``name``.
        """
        with self._lock:
            self.frame(name)
            if name == self.global_frame:
                return
            self.global_frame = name
            self._topology_changed()

    def set_stale(self, name: str, stale: bool = True) -> None:
        """Mark a frame stale (its owner is gone) or fresh again; :class:`UnknownFrameError` if unknown."""
        self.frame(name).stale = bool(stale)

    def _set_motion(self, f: Frame, motion: _Motion) -> None:
        """A motion update: the paths stay; composed static paths through ``f`` go."""
        if f._static is not None:  # the old motion was static: it may be in a composed path
            self._static_paths.clear()
            self._static_version += 1
        f.motion = motion
        f._static = {} if motion.is_static else None

    def _definable(self, name: str) -> Frame:
        f = self.frame(name)
        if f.parent is None:
            raise errors.InvalidDefinitionError(f"frame {name!r} is the root of all definitions and has no motion to change")
        return f

    def _check_parent(self, f: Frame, new_parent: str) -> None:
        if new_parent == f.name:
            raise errors.CycleError(f"frame {f.name!r} cannot be its own definition frame", "parent")
        if not self._known(new_parent):
            raise errors.UnknownFrameError(f"new definition frame {new_parent!r} of frame {f.name!r} is unknown", "parent")
        p: str | None = new_parent
        while p is not None:
            if p == f.name:
                raise errors.CycleError(
                    f"frame {new_parent!r} is defined below {f.name!r}; making it the definition frame of "
                    f"{f.name!r} would close a cycle",
                    "parent",
                )
            p = self._frames[p].parent

    def _topology_changed(self) -> None:
        """Re-orient every link from the global frame and clear the path cache."""
        self.topology_version += 1
        self._paths.clear()
        self._static_paths.clear()
        self._static_version += 1
        g = self._frames[self.global_frame]
        g._up = g._up_edge = None
        g._up_inverted = False
        g.depth = 0
        seen = {g.name}
        todo = deque([g])
        while todo:
            x = todo.popleft()
            neighbours: list[tuple[Frame, bool]] = [(self._frames[c], False) for c in x.children]
            if x.parent is not None:
                neighbours.append((self._frames[x.parent], True))
            for y, inverted in neighbours:
                if y.name in seen:
                    continue
                seen.add(y.name)
                y._up = x
                # y -> x follows y's definition when x is y's parent; otherwise x is y's child
                # and the link is x's definition, traversed backwards
                y._up_edge = x if inverted else y
                y._up_inverted = inverted
                y.depth = x.depth + 1
                todo.append(y)
        if len(seen) != len(self._frames):  # pragma: no cover - guarded by the checks above
            lost = sorted(set(self._frames) - seen)
            raise errors.NotConnectedError(f"frames not linked to the global frame {self.global_frame!r}: {lost[:10]}")

    # ------------------------------------------------------------------ paths
    def _steps(self, target: str, source: str) -> tuple[tuple[Frame, ...], tuple[Frame, ...], str]:
        key = (target, source)
        try:
            hit = self._paths.get(key)
        except TypeError:  # an unhashable name
            hit = None
        if hit is not None:
            self.path_cache_hits += 1
            return hit
        with self._lock:
            self.path_cache_misses += 1
            if not self._known(source):
                raise errors.UnknownFrameError(self._unknown(source), "source")
            if not self._known(target):
                raise errors.UnknownFrameError(self._unknown(target), "target")
            a = self._frames[source]
            b = self._frames[target]
            up_a: list[Frame] = []
            up_b: list[Frame] = []
            while a.depth > b.depth:
                up_a.append(a)
                a = a._up  # type: ignore[assignment]
            while b.depth > a.depth:
                up_b.append(b)
                b = b._up  # type: ignore[assignment]
            while a is not b:
                if a._up is None or b._up is None:
                    raise errors.NotConnectedError(f"no path between {source!r} and {target!r}")
                up_a.append(a)
                up_b.append(b)
                a, b = a._up, b._up  # type: ignore[assignment]
            entry = (tuple(up_a), tuple(up_b), a.name)
            if len(self._paths) >= _PATH_CACHE_LIMIT:
                self._paths.clear()
            self._paths[key] = entry
            return entry

    def path(self, target: str, source: str) -> list[str]:
        """The transformation path between two frames.

        Parameters
        ----------
        target, source : str
            Frame names, in the order of :meth:`transform`.

        Returns
        -------
        list of str
            Names from ``source`` up to the shared node and down to ``target``, both included.

        Raises
        ------
        UnknownFrameError
            For an unknown name (``field`` ``"target"`` or ``"source"``).
        NotConnectedError
            If no path links them.
        """
        up_a, up_b, shared = self._steps(target, source)
        return [f.name for f in up_a] + [shared] + [f.name for f in reversed(up_b)]

    def shared_node(self, target: str, source: str) -> str:
        """The name of the frame where the path from ``source`` to ``target`` turns from climbing
        to descending (their deepest common ancestor towards the global frame); errors as
        :meth:`path`."""
        return self._steps(target, source)[2]

    def path_frames(self, target: str, source: str) -> list[Frame]:
        """The :class:`Frame` objects of :meth:`path`, in the same order; errors as :meth:`path`."""
        up_a, up_b, shared = self._steps(target, source)
        return list(up_a) + [self._frames[shared]] + list(reversed(up_b))

    # ------------------------------------------------------------------ transforms
    def transform(self, target: str, source: str, t: float, order: int = 2) -> _StateTransform:
        """``T_source2target`` at one instant (direction: :mod:`~rfm_server.frames.transforms`).

        Parameters
        ----------
        target, source : str
            Frame names.
        t : float
            Time, float64, in the tree's time unit (:attr:`time_unit`, the root's).
        order : int
            Kinematic levels: 1 (positions), 2 (+ velocities) or 3 (+ accelerations).

        Returns
        -------
        StateTransform
            ``T_source2target``, ``matrix`` shape (3*order, 3*order), from source units to
            target units. A path of static links is composed once and cached: that transform
            has read-only arrays and is shared by later callers.

        Raises
        ------
        UnknownFrameError, NotConnectedError
            As :meth:`path`.
        PastExtrapolationError, FutureExtrapolationError
            If ``t`` is outside the window of a sampled frame on the path.
        InvalidDefinitionError
            For a ``t`` that is not a finite number (``field`` ``"t"``) or another ``order``.
        """
        try:
            t = float(t)
            T = self._static_paths.get((target, source, order))
        except (TypeError, ValueError, OverflowError):
            raise self._bad_query(target, source, t, order) from None
        if not math.isfinite(t):
            raise errors.InvalidDefinitionError(f"query time must be finite, got t={t!r}", "t")
        if T is not None:  # every link static: composed once, the path cache counts a hit
            self.path_cache_hits += 1
            return T
        if order not in (1, 2, 3):
            raise errors.InvalidDefinitionError(f"order must be 1, 2 or 3, got {order!r}", "order")
        version = self._static_version
        up_a, up_b, _ = self._steps(target, source)
        try:
            T = _chain(up_a, t, order)
            # down from the shared node one inverted link at a time: inverting the composed
            # T_target2shared instead would cancel large omega x r terms of the links above
            # (1e-10 relative errors in velocities), see tests/test_core_properties.py
            for f in reversed(up_b):
                S = f._step(t, order, down=True)
                T = S if T is None else S @ T
        except errors.ExtrapolationError as exc:
            raise type(exc)(f"transform {source!r} -> {target!r} at tree time {t!r} {self.time_unit}: "
                            f"{exc.message}", exc.field) from None
        if T is None:
            T = _StateTransform.identity(order)
        if all(f._up_edge._static is not None for f in up_a) and all(  # type: ignore[union-attr]
            f._up_edge._static is not None for f in up_b  # type: ignore[union-attr]
        ):
            # shared by every later caller, like the cached static links: read-only arrays
            with self._lock:
                if version == self._static_version and len(self._static_paths) < _PATH_CACHE_LIMIT:
                    self._static_paths[(target, source, order)] = _frozen(T)
        return T

    def nonfinite_links(self, target: str, source: str, t: float) -> list[tuple[str, str, str, float]]:
        """The links on the path from ``source`` to ``target`` whose motion has no finite state
        at tree time ``t``, in path order: ``(frame, motion kind, parent, time in the parent's
        unit)`` of the frame whose definition is the link. Used to say why a transform is not
        finite (a degenerate definition, rather than an overflow of the units); errors as
        :meth:`path` and the motions' own (a time outside a window)."""
        up_a, up_b, _ = self._steps(target, source)
        out: list[tuple[str, str, str, float]] = []
        for f in (*up_a, *up_b):
            e = f._up_edge
            assert e is not None and e.motion is not None
            tl = float(t) * e._tfac
            with np.errstate(all="ignore"):
                st = e.motion.state(tl)
                good = all(bool(np.isfinite(np.asarray(x, dtype=np.float64)).all())
                           for x in (st.R, st.p, st.v, st.a, st.omega, st.alpha))
            if not good:
                out.append((e.name, str(getattr(e.motion, "kind", type(e.motion).__name__)), str(e.parent), tl))
        return out

    def _bad_query(self, target: Any, source: Any, t: Any, order: Any) -> Exception:
        """The error of a query whose time is not a number or whose names or order are unhashable."""
        if not (_hashable(target) and target in self._frames):
            return errors.UnknownFrameError(self._unknown(target), "target")
        if not (_hashable(source) and source in self._frames):
            return errors.UnknownFrameError(self._unknown(source), "source")
        if not _hashable(order):
            return errors.InvalidDefinitionError(f"order must be 1, 2 or 3, got {order!r}", "order")
        return errors.InvalidDefinitionError(f"query time must be a finite number, got t={t!r:.80}", "t")

    def transform_states(self, target: str, source: str, t: float, states, keep_dtype: bool = False) -> np.ndarray:
        """Express ``states`` given in ``source`` in ``target`` at time ``t``.

        Parameters
        ----------
        target, source : str
            Frame names.
        t : float
            Time in the tree's time unit.
        states : array_like, shape (3,), (6,), (9,), (n, 3), (n, 6) or (n, 9)
            Positions (+ velocities (+ accelerations)) in ``source`` axes and units; the width
            selects the order of the transform.
        keep_dtype : bool
            Return the input's dtype instead of float64.

        Returns
        -------
        ndarray, same shape as ``states``
            The states in ``target`` axes and units.

        Raises
        ------
        FrameError
            As :meth:`transform`, and :class:`InvalidDefinitionError` for states that are not
            numbers of one of the shapes above (``field`` ``"states"``).
        """
        try:
            x = np.asarray(states)
        except (TypeError, ValueError):  # a ragged list: StateTransform.apply says what is wrong
            x, width = states, 0
        else:
            width = x.shape[-1] if x.ndim else 0
        order = width // 3 if width in (3, 6, 9) else 2
        return self.transform(target, source, t, order).apply(x, keep_dtype=keep_dtype)

    def matrix4(self, target: str, source: str, t: float) -> np.ndarray:
        """``H_source2target``, shape (4, 4): the homogeneous matrix of the position part of
        :meth:`transform` (order 1); errors as :meth:`transform`."""
        return self.transform(target, source, t, order=1).as_matrix4()

    # ------------------------------------------------------------------ serialisation
    def frame_to_dict(self, name: str) -> dict[str, Any]:
        f = self.frame(name)
        return {
            "name": f.name,
            "parent": f.parent,
            "motion": None if f.motion is None else f.motion.to_dict(),
            "length_unit": f.length_unit,
            "time_unit": f.time_unit,
            "owner": f.owner,
            "metadata": dict(f.metadata),
        }

    def add_from_dict(self, d: dict[str, Any]) -> Frame:
        missing = [k for k in ("name", "parent", "motion") if k not in d] if isinstance(d, dict) else ["name"]
        if missing:
            raise errors.InvalidDefinitionError(
                f"a frame definition needs 'name', 'parent' and 'motion'; missing {missing[0]!r}", missing[0]
            )
        return self.add(
            d["name"],
            d["parent"],
            _motion_from_dict(d["motion"]),
            d.get("length_unit"),
            d.get("time_unit"),
            d.get("owner"),
            d.get("metadata"),
        )

    def to_dicts(self) -> list[dict[str, Any]]:
        """Every frame but the root, parents first: enough to rebuild the tree."""
        return [self.frame_to_dict(n) for n in self.frames()[1:]]

    def root_dict(self) -> dict[str, Any]:
        r = self._frames[self.root]
        return {"name": r.name, "length_unit": r.length_unit, "time_unit": r.time_unit, "global_frame": self.global_frame}

    @classmethod
    def from_dicts(cls, root: dict[str, Any], frames: Iterable[dict[str, Any]]) -> "FrameTree":
        if not isinstance(root, dict) or "name" not in root:
            raise errors.InvalidDefinitionError("the root of a tree needs a 'name'", "root.name")
        tree = cls(root["name"], root.get("length_unit", "m"), root.get("time_unit", "s"))
        pending = list(frames)
        while pending:
            rest = [d for d in pending if d.get("parent") not in tree]
            ready = [d for d in pending if d.get("parent") in tree]
            if not ready:
                raise errors.NotConnectedError(
                    "frames whose definition frames are missing: "
                    + ", ".join(f"{d.get('name')!r} (parent {d.get('parent')!r})" for d in rest[:10])
                )
            for d in ready:
                tree.add_from_dict(d)
            pending = rest
        g = root.get("global_frame")
        if g and g != tree.global_frame:
            tree.set_global(g)
        return tree


def _holds_samples(motion: _Motion) -> bool:
    """Whether ``motion`` changes in place as samples come (a sampled motion, or a chain holding
    one)."""
    if isinstance(motion, _SampledMotion):
        return True
    return isinstance(motion, _ComposedMotion) and any(_holds_samples(e.motion) for e in motion.edges)


def _as_now(edge: _Edge) -> _Edge:
    """A link captured by :meth:`FrameTree.reparent`, as it is now: ``edge`` itself, or, where
    its motion holds samples, the link with a copy of that motion made from its wire form, so
    that it takes none of the link's later samples. Every mirror and a restarted server build
    the chain from the frame's wire form; a live link here would follow samples that theirs
    never see, and the server's answers would part from theirs."""
    if not _holds_samples(edge.motion):
        return edge
    return _Edge(_motion_from_dict(edge.motion.to_dict()), edge.tfac, edge.sx, edge.sv, edge.sa, edge.inverted,
                 origin=edge.link)  # (the link it stands for: a return across it cancels, _cancel_inverse_pairs)


def _cancel_inverse_pairs(chain: list[_Edge]) -> list[_Edge]:
    """``chain`` without the neighbouring pairs of one link and its inverse (a re-parenting
    back and forth), which compose to the identity. A link captured as a copy pairs with the
    link it stands for (:attr:`_Edge.link`): re-parented back across a sampled frame, a frame is
    defined on that frame again and follows its samples."""
    out: list[_Edge] = []
    for e in chain:
        if out and out[-1].inverted is not e.inverted and out[-1].same_link(e, ignore_direction=True):
            out.pop()
        else:
            out.append(e)
    return out


def _hashable(x: Any) -> bool:
    try:
        hash(x)
    except TypeError:
        return False
    return True


def _frozen(T: _StateTransform) -> _StateTransform:
    """``T`` with read-only arrays: a cached transform is handed to every later caller, so an
    edit in place (``T.offset[:] = 0``) raises instead of corrupting the cache. Costs nothing
    per lookup (done once, when the transform enters the cache)."""
    T.matrix.setflags(write=False)
    T.offset.setflags(write=False)
    return T


def _chain(steps: tuple[Frame, ...], t: float, order: int) -> _StateTransform | None:
    """Compose the up-steps of one side of a path: ``T_first2last``."""
    if not steps:
        return None
    T = steps[0]._step(t, order)
    for f in steps[1:]:
        T = f._step(t, order) @ T
    return T
