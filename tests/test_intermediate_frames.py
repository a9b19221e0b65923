"""Intermediate frames in the tree: motion model, manager, request handler (no network)."""

from __future__ import annotations

import numpy as np
import pytest

from rfm_server.protocol import codec
from rfm_server.frames import kepler
from rfm_server.frames.errors import InvalidDefinitionError, NotOwnerError, UnknownFrameError
from rfm_server.protocol.intermediate import IntermediateFrameManager, handle_intermediate_request
from rfm_server.precision.levels import auto_levels
from rfm_server.frames.motion import FixedMotion, IntermediateMotion, motion_from_dict
from rfm_server.frames.tree import FrameTree
from rfm_server.frames.units import TU_S


def _tree() -> FrameTree:
    tree = FrameTree("ssb", "AU", "s")
    tree.add("sun", "ssb", FixedMotion(), "AU", "day")
    tree.add("nav", "sun", FixedMotion([0.0, 0.0, 0.0], [np.cos(0.3), 0.0, 0.0, np.sin(0.3)]), "DU", "TU", owner="veh")
    return tree


def test_segments_answer_past_and_present_exactly():
    m = IntermediateMotion.start(0.0, [1.0, 2.0, 3.0], [0.5, 0.0, -0.25])
    assert m.append(10.0, [10.0, 8.0, 10.0], [6.0, 2.0, 0.5], [0.5, 0.125, -0.25])
    p, v = m.position_velocity(4.0)
    assert p.tolist() == [3.0, 2.0, 2.0] and v.tolist() == [0.5, 0.0, -0.25]
    p, v = m.position_velocity(12.0)  # element 1 anchored at 8
    assert p.tolist() == [7.0, 2.5, 0.0] and v.tolist() == [0.5, 0.125, -0.25]
    # at the start time itself the new segment is in force; before the history, the first one
    assert m.segment_at(10.0)[0] == 10.0
    assert m.position_velocity(-2.0)[0].tolist() == [0.0, 2.0, 3.5]
    # the same motion again adds nothing; a jump back in time is refused
    assert not m.append(11.0, [10.0, 8.0, 10.0], [6.0, 2.0, 0.5], [0.5, 0.125, -0.25])
    with pytest.raises(InvalidDefinitionError, match="before the last one"):
        m.append(9.0, [9.0] * 3, [0.0] * 3, [0.0] * 3)
    assert len(m) == 2


def test_history_window_and_round_trip_through_schema():
    m = IntermediateMotion.start(0.0, [0.0] * 3, [1.0] * 3, critical_position=[2.0**-18] * 3,
                                 critical_velocity=[2.0**-16] * 3, max_segments=5)
    for k in range(1, 10):
        m.append(float(k), [float(k)] * 3, [float(k)] * 3, [1.0] * 3)
    assert len(m) == 5 and m.window == (5.0, 9.0)
    d = m.to_dict()
    back = motion_from_dict(d)
    assert isinstance(back, IntermediateMotion) and back == m
    assert back.position_velocity(7.5)[0].tolist() == [7.5] * 3
    frame = {"name": "veh/if0", "parent": "nav", "motion": d, "owner": "c1"}
    codec.schemas().check("frame_definition", {"v": 1, "event": "defined", "name": "veh/if0", "seq": 1,
                                               "server_id": "x", "frame": frame})
    with pytest.raises(InvalidDefinitionError, match="powers of two"):
        IntermediateMotion.start(0.0, [0.0] * 3, [0.0] * 3, critical_position=[0.3] * 3)


@pytest.mark.shares("numba")  # the compiled kernels, on the worker of the other numba users
def test_integrator_state_in_the_if_transforms_to_the_nav_state():
    """The vehicle's IF-relative float32 state, transformed by the tree, equals the integrator's
    own float64 read-out at every reported time (jumps reported once per chunk)."""
    from rfm_server.precision import integrators
    from rfm_server.precision.levels import select_levels_for_orbit

    a, e, dt = 40.0, 0.2583, 2.0**-7
    r0, v0 = kepler.elements_to_state(a, e, 0.0, 0.0, 0.0, 0.7, 1.0)
    cp, cv = select_levels_for_orbit(a, e, 1.0, dt, dim=3)
    lanes = integrators.make_lanes(np.array([r0]), np.array([v0]), np.float32, cp, cv)
    tree = _tree()
    man = IntermediateFrameManager(tree)
    epoch = lambda: (lanes.n_anchor[0] * dt).astype(np.float64)  # noqa: E731
    name = man.create("nav", "veh", 0.0, lanes.p_if[0], lanes.v_if[0], "c1", cp, cv, epoch())
    assert name == "veh/if0"
    jumps = 0
    for chunk in range(40):
        integrators.integrate(lanes, dt, 250, 1.0, crit_pos=cp, crit_vel=cv)
        t_nav = lanes.n * dt
        jumps += man.jump(name, "c1", t_nav, epoch(), lanes.p_if[0], lanes.v_if[0])
        r, v = integrators.nav_state(lanes, dt)
        state = np.concatenate([lanes.x[0], lanes.u[0]])
        got = tree.transform_states("nav", name, t_nav * TU_S, state)
        np.testing.assert_allclose(got[:3], r[0], rtol=0, atol=1e-13)
        np.testing.assert_allclose(got[3:], v[0], rtol=0, atol=1e-15)
    assert jumps == 40 and int(lanes.k_vel.sum()) > 0
    # a past query uses the segment then in force
    assert len(man.motion(name)) == 41


def test_manager_names_owners_release():
    tree = _tree()
    man = IntermediateFrameManager(tree)
    kw = dict(critical_position=[0.5] * 3, critical_velocity=[2.0**-8] * 3)
    n0 = man.create("nav", "veh", 0.0, [1.0, 0, 0], [0, 1.0, 0], "c1", **kw)
    n1 = man.create("nav", "veh", 0.0, [1.0, 0, 0], [0, 1.0, 0], "c1", **kw)
    assert (n0, n1) == ("veh/if0", "veh/if1")
    assert man.frames() == ["veh/if0", "veh/if1"] and man.frames("c2") == []
    with pytest.raises(NotOwnerError):
        man.jump(n0, "c2", 1.0, [1.0] * 3, [0.0] * 3, [0.0] * 3)
    with pytest.raises(NotOwnerError):
        man.release(n0, "c2")
    # re-creation under a wanted name by its owner replaces the motion
    assert man.create("nav", "veh", 5.0, [2.0, 0, 0], [0, 1.0, 0], "c1", name=n0, **kw) == n0
    assert man.motion(n0).position_velocity(5.0)[0].tolist() == [2.0, 0.0, 0.0]
    assert man.release(n0, "c1") == [n0]
    assert n0 not in tree
    assert man.release_owner("c1") == [n1]
    with pytest.raises(UnknownFrameError):
        man.jump(n1, "c1", 1.0, [1.0] * 3, [0.0] * 3, [0.0] * 3)
    with pytest.raises(InvalidDefinitionError, match="needs critical_position"):
        man.create("nav", "veh", 0.0, [1.0, 0, 0], [0, 1.0, 0], "c1")


def test_auto_levels_are_single_bits_within_eq25():
    cp, cv = auto_levels([40.0, 0.0, 0.0], [0.0, 0.18, 0.0], 1.0 / 40.0**2, 0.01)
    for lv in (cp, cv):
        m, _ = np.frexp(lv)
        assert np.all(m == 0.5)
    assert np.all(cv > 0.01 / 1600.0) and np.all(cp > 2 * cv * 0.01)
    # above the LSB of the frame parameters (2x the current values)
    assert np.all(cp >= 2.0 ** (np.floor(np.log2(80.0)) - 23))


def test_handler_create_jump_release_in_tree_time():
    tree = _tree()
    man = IntermediateFrameManager(tree)
    t_tree = 3.0 * TU_S
    req = {"v": 1, "op": "create", "client_id": "c1", "parent": "nav", "vehicle": "veh", "t": t_tree,
           "position": [40.0, 0.0, 0.0], "velocity": [0.0, 0.15625, 0.0], "acceleration": 1 / 1600.0,
           "dt": 0.01 * TU_S}
    codec.schemas().check("intermediate_request", req)
    rep = handle_intermediate_request(tree, man, req, "c1")
    codec.schemas().check("intermediate_reply", codec.to_wire(rep))
    name = rep["name"]
    assert name == "veh/if0" and rep["parent"] == "nav" and rep["frame"]["owner"] == "c1"
    assert rep["segment"]["t"] == pytest.approx(t_tree)
    # the frame at t + 1 TU, in the nav frame (DU): anchor + v * 1 TU
    got = tree.transform_states("nav", name, t_tree + TU_S, [0.0] * 3)
    np.testing.assert_allclose(got, [40.0, 0.15625, 0.0], atol=1e-12)
    jreq = {"v": 1, "op": "jump", "client_id": "c1", "name": name, "t": 5.0 * TU_S, "epoch": [4.0 * TU_S] * 3,
            "position": [40.0, 0.125, 0.0], "velocity": [0.0, 0.15625, 0.0], "jumps_position": [0, 1, 0],
            "jumps_velocity": [0, 0, 0]}
    codec.schemas().check("intermediate_request", jreq)
    rep = handle_intermediate_request(tree, man, jreq, "c1")
    codec.schemas().check("intermediate_reply", codec.to_wire(rep))
    assert rep["changed"] and rep["segments"] == 2
    got = tree.transform_states("nav", name, 6.0 * TU_S, [0.0] * 3)
    np.testing.assert_allclose(got, [40.0, 0.125 + 2 * 0.15625, 0.0], atol=1e-12)
    # the past is unchanged
    got = tree.transform_states("nav", name, t_tree + TU_S, [0.0] * 3)
    np.testing.assert_allclose(got, [40.0, 0.15625, 0.0], atol=1e-12)
    with pytest.raises(NotOwnerError):
        handle_intermediate_request(tree, man, {**jreq, "client_id": "c2"}, "c2")
    rep = handle_intermediate_request(tree, man, {"v": 1, "op": "release", "client_id": "c1", "name": name}, "c1")
    assert rep["removed"] == [name] and name not in tree
