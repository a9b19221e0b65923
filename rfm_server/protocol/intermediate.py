"""Intermediate frames on the wire: the manager and the request handler.

The numerics (critical levels, exact splits and jumps, eqs. 22-25) live in
:mod:`rfm_server.precision.levels` and the motion model in :mod:`rfm_server.frames.motion`;
this module manages the frames in a tree (paper, "Managing Round Off Error"):

- :class:`~rfm_server.frames.motion.IntermediateMotion`: the motion of an intermediate frame
  (IF) relative to its navigation frame. Same orientation as the navigation frame; position
  analytic in time between velocity jumps, per element ``j``::

      P_j(t) = p_j + v_j (t - epoch_j)        for  t_start[k] <= t < t_start[k+1]

  Each jump reported by the vehicle appends a *segment* ``(t_start, epoch, p, v)``; the history
  is kept (up to ``max_segments``), so a query at a past time is answered with the segment that
  was in force then, exactly as the vehicle's integrator evaluates it (``p_if + v_if tau``).
  Before the first segment and after the last one the segment's analytic motion is used (an IF
  never raises an extrapolation error: its motion is defined for all times).
- :class:`IntermediateFrameManager`: creates (naming ``<vehicle>/if<k>``), registers in a
  :class:`~rfm_server.frames.tree.FrameTree`, moves (jumps) and destroys intermediate frames. Only the
  owner (the client that asked for the frame) may move or release it.
- :func:`handle_intermediate_request`: the pure handler of one ``intermediate_request`` message
  (``schemas/intermediate_request.json``) returning an ``intermediate_reply`` map;
  :class:`rfm_server.protocol.handlers.FrameService` calls it and adds the frame events and the
  snapshot.

Times are in the **navigation frame's time unit** (the IF's parent) inside the motion model,
as for every motion model; the wire carries tree times, converted by the handler.

A jump is reported once per integration chunk of the vehicle (at the time it publishes a state),
with the IF parameters in force at that time: the IF is exact at every published time.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from rfm_server.frames.checks import single_bit_levels
from rfm_server.frames.errors import InvalidDefinitionError, InvalidMessageError, NotOwnerError
from rfm_server.frames.motion import DEFAULT_MAX_SEGMENTS, IntermediateMotion
from rfm_server.frames.names import validate_frame_name
from rfm_server.frames.tree import FrameTree
from rfm_server.frames.units import time_unit_s
from rfm_server.precision.levels import auto_levels

__all__ = [
    "IntermediateFrameManager",
    "handle_intermediate_request",
    "frame_dict",
    "PUBLISHED_SEGMENTS",
]

#: segments carried by a published ``updated`` event (mirrors hold this recent window).
PUBLISHED_SEGMENTS = 64


# ---------------------------------------------------------------------- manager
class IntermediateFrameManager:
    """Creates, names, moves and destroys the intermediate frames of one tree.

    Names are ``<vehicle>/if<k>`` (``k`` = 0, 1, ... the first free one), zenoh-safe by
    construction (the vehicle name is checked like any frame name).
    """

    def __init__(self, tree: FrameTree, max_segments: int | None = DEFAULT_MAX_SEGMENTS,
                 name_format: str = "{vehicle}/if{k}"):
        self.tree = tree
        self.max_segments = max_segments
        self.name_format = name_format
        self._lock = threading.RLock()
        self.adopt()

    def adopt(self) -> list[str]:
        """The names of the intermediate frames already in the tree (e.g. from a snapshot)."""
        return self.frames()

    def frames(self, owner: str | None = None) -> list[str]:
        out = []
        for n in self.tree.frames():
            f = self.tree.frame(n)
            if isinstance(f.motion, IntermediateMotion) and (owner is None or f.owner == owner):
                out.append(n)
        return out

    def motion(self, name: str) -> IntermediateMotion:
        m = self.tree.frame(name).motion
        if not isinstance(m, IntermediateMotion):
            raise InvalidDefinitionError(f"frame {name!r} is not an intermediate frame (its motion is {getattr(m, 'kind', None)!r})")
        return m

    def free_name(self, vehicle: str) -> str:
        """The first name ``<vehicle>/if<k>`` not taken in the tree."""
        k = 0
        while True:
            name = self.name_format.format(vehicle=vehicle, k=k)
            if name not in self.tree:
                return name
            k += 1

    def create(
        self,
        parent: str,
        vehicle: str,
        t: float,
        position: Any,
        velocity: Any,
        owner: str | None,
        critical_position: Any = None,
        critical_velocity: Any = None,
        epoch: Any = None,
        name: str | None = None,
        dtype: str = "float32",
        acceleration: float | None = None,
        dt: float | None = None,
    ) -> str:
        """Create and register an IF under ``parent`` (the navigation frame); returns its name.

        ``position``/``velocity``: the frame's anchor (parent units), ``t``/``epoch`` in the
        parent's time unit. Levels: given, or chosen by :func:`auto_levels` from
        ``acceleration`` and ``dt``. ``name``: a wanted name (e.g. re-creation after a server
        restart); taken names are refused unless they are this owner's intermediate frame, which
        is then replaced.
        """
        with self._lock:
            validate_frame_name(vehicle)
            self.tree.frame(parent)
            cp = single_bit_levels(critical_position, "critical_position")
            cv = single_bit_levels(critical_velocity, "critical_velocity")
            if cp is None or cv is None:
                if acceleration is None or dt is None:
                    raise InvalidDefinitionError(
                        "intermediate frame needs critical_position and critical_velocity, or acceleration and dt "
                        "to choose them (eqs. 24-25)")
                acp, acv = auto_levels(position, velocity, acceleration, dt, dtype)
                cp = acp if cp is None else cp
                cv = acv if cv is None else cv
            ep = [float(t)] * 3 if epoch is None else epoch
            motion = IntermediateMotion([float(t)], [ep], [position], [velocity], cp, cv,
                                        max_segments=self.max_segments, dtype=dtype)
            if name is not None and name in self.tree:
                f = self.tree.frame(name)
                if not isinstance(f.motion, IntermediateMotion) or f.owner != owner:
                    raise NotOwnerError(
                        f"frame {name!r} exists and is not an intermediate frame of client {owner!r}")
                if f.parent != parent:
                    self.tree.remove(name)
                    self.tree.add(name, parent, motion, owner=owner, metadata={"intermediate_of": vehicle})
                else:
                    self.tree.update_motion(name, motion)
                    f.stale = False
                return name
            if name is None:
                name = self.free_name(vehicle)
            self.tree.add(name, parent, motion, owner=owner, metadata={"intermediate_of": vehicle})
            return name

    def jump(self, name: str, owner: str | None, t: float, epoch: Any, position: Any, velocity: Any,
             jumps_position: Any = None, jumps_velocity: Any = None) -> bool:
        """Record the IF's motion in force from ``t`` (parent time unit). True if it changed."""
        with self._lock:
            f = self.tree.frame(name)
            self._check_owner(f, owner, "move")
            m = self.motion(name)
            changed = m.append(t, epoch, position, velocity)
            if jumps_position is not None:
                m.jumps_position = np.asarray(jumps_position, dtype=np.int64)
            if jumps_velocity is not None:
                m.jumps_velocity = np.asarray(jumps_velocity, dtype=np.int64)
            return changed

    def release(self, name: str, owner: str | None) -> list[str]:
        """Remove an IF (and frames its owner defined below it). Returns the names removed."""
        with self._lock:
            f = self.tree.frame(name)
            self._check_owner(f, owner, "release")
            self.motion(name)
            self._check_subtree(name, owner)
            return self.tree.remove(name, recursive=True)

    def release_owner(self, owner: str) -> list[str]:
        """Remove every IF of ``owner`` (e.g. when it left for good); an IF with frames of
        other owners (or the server's) below it is kept."""
        out: list[str] = []
        for n in self.frames(owner):
            if n in self.tree:
                try:
                    self._check_subtree(n, owner)
                except NotOwnerError:
                    continue
                out += self.tree.remove(n, recursive=True)
        return out

    def _check_subtree(self, name: str, owner: str | None) -> None:
        """Refuse a recursive removal of ``name`` that would take frames ``owner`` does not own
        (other clients' frames, static frames, the configuration's): NotOwnerError naming them,
        the tree unchanged. Their owners remove them first."""
        others = [(n, self.tree.frame(n).owner) for n in self.tree.subtree(name)[1:]
                  if self.tree.frame(n).owner != owner]
        if others:
            names = ", ".join(f"{n!r} (owner {'the server' if o is None else repr(o)})" for n, o in others[:6])
            raise NotOwnerError(
                f"client {owner!r} cannot release intermediate frame {name!r}: frames of other owners are "
                f"defined below it ({names}{'...' if len(others) > 6 else ''}); their owners must remove "
                "or move them first", "name")

    @staticmethod
    def _check_owner(f: Any, owner: str | None, what: str) -> None:
        if f.owner != owner:
            raise NotOwnerError(
                f"client {owner!r} cannot {what} intermediate frame {f.name!r}: it belongs to {f.owner!r}")


# ---------------------------------------------------------------------- request handler
def _need(request: dict[str, Any], key: str, op: str) -> Any:
    if request.get(key) is None:
        raise InvalidMessageError(f"intermediate op {op!r} needs field {key!r}", key)
    return request[key]


def _finite_time(value: Any, field: str) -> Any:
    """``value`` (a time or times converted to a frame's time unit) if finite, else refused."""
    if not np.all(np.isfinite(value)):
        raise InvalidMessageError(
            f"{field} overflows when converted to the frame's time unit; use a smaller time", field)
    return value


def _tfac(tree: FrameTree, frame: str) -> float:
    """Factor converting tree time to the time unit of ``frame``'s coordinates."""
    return time_unit_s(tree.time_unit) / time_unit_s(tree.frame(frame).time_unit)


def handle_intermediate_request(tree: FrameTree, manager: IntermediateFrameManager,
                                request: dict[str, Any], client_id: str | None) -> dict[str, Any]:
    """Answer one ``intermediate_request`` (already decoded and validated) with a reply map.

    Times on the wire (``t``, ``epoch``) are tree times; positions and velocities are in the
    navigation frame's (the IF parent's) units and axes; levels likewise.

    - ``create``: needs ``parent``, ``vehicle``, ``t``, ``position``, ``velocity`` and either
      ``critical_position`` + ``critical_velocity`` or ``acceleration`` + ``dt`` (auto levels).
    - ``jump``: needs ``name``, ``t``, ``position``, ``velocity`` (``epoch`` defaults to ``t``).
    - ``release``: needs ``name``.
    """
    op = request["op"]
    reply: dict[str, Any] = {"v": 1, "op": op}
    if op == "create":
        parent = _need(request, "parent", op)
        vehicle = _need(request, "vehicle", op)
        t_tree = float(_need(request, "t", op))
        k = _tfac(tree, parent)
        epoch = request.get("epoch")
        _finite_time(t_tree * k, "t")
        epoch_p = None if epoch is None else _finite_time(np.asarray(epoch, dtype=np.float64) * k, "epoch").tolist()
        cp = request.get("critical_position")
        if cp is None and request.get("critical_level") is not None:
            cp = [2.0 ** int(request["critical_level"])] * 3
        name = manager.create(
            parent, vehicle, t_tree * k, _need(request, "position", op), _need(request, "velocity", op),
            client_id, cp, request.get("critical_velocity"), epoch_p, request.get("name"),
            request.get("dtype", "float32"), request.get("acceleration"),
            None if request.get("dt") is None else float(request["dt"]) * k,
        )
    elif op == "jump":
        name = _need(request, "name", op)
        f = tree.frame(name)
        k = _tfac(tree, f.parent)  # type: ignore[arg-type]
        t_tree = float(_need(request, "t", op))
        epoch = request.get("epoch")
        _finite_time(t_tree * k, "t")
        epoch_p = np.full(3, t_tree * k) if epoch is None else _finite_time(np.asarray(epoch, dtype=np.float64) * k, "epoch")
        reply["changed"] = manager.jump(name, client_id, t_tree * k, epoch_p, _need(request, "position", op),
                                        _need(request, "velocity", op), request.get("jumps_position"),
                                        request.get("jumps_velocity"))
    elif op == "release":
        name = _need(request, "name", op)
        reply["removed"] = manager.release(name, client_id)
        reply["name"] = name
        reply["frame"] = None
        reply["topology_version"] = tree.topology_version
        return reply
    else:  # pragma: no cover - the schema's enum refuses it first
        raise InvalidMessageError(f"unknown intermediate op {op!r}")
    m = manager.motion(name)
    f = tree.frame(name)
    reply["name"] = name
    reply["parent"] = f.parent
    reply["critical_position"] = m.critical_position.tolist()  # type: ignore[union-attr]
    reply["critical_velocity"] = m.critical_velocity.tolist()  # type: ignore[union-attr]
    t0, e, p, v = m.last
    kk = _tfac(tree, f.parent)  # type: ignore[arg-type]
    reply["segment"] = {"t": t0 / kk, "epoch": (e / kk).tolist(), "position": p.tolist(), "velocity": v.tolist()}
    reply["segments"] = len(m)
    reply["topology_version"] = tree.topology_version
    if op == "create":
        reply["frame"] = frame_dict(tree, name)
    return reply


def frame_dict(tree: FrameTree, name: str, last: int | None = None) -> dict[str, Any]:
    """The ``frame`` map of ``name`` as events and replies carry it: its definition, ``stale``
    and ``depth``; an intermediate frame's motion cut to its newest ``last`` segments."""
    d = tree.frame_to_dict(name)
    f = tree.frame(name)
    if last is not None and isinstance(f.motion, IntermediateMotion):
        d["motion"] = f.motion.to_dict(last=last)
    d["stale"] = f.stale
    d["depth"] = f.depth
    return d
