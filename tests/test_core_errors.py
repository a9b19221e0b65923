"""The core's errors: every refusal out of the public API is a FrameError subclass that names
the field it is about; nothing bare (ValueError, TypeError, OverflowError, ZeroDivisionError,
KeyError) escapes, and the wire's InvalidMessageError never comes from the core."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from rfm_server import (
    FixedMotion,
    FrameError,
    FrameTree,
    InvalidDefinitionError,
    InvalidMessageError,
    IntermediateMotion,
    KeplerMotion,
    SampledMotion,
    StateTransform,
    UniformMotion,
    UnknownFrameError,
    motion_from_dict,
)
from rfm_server.frames import errors, kepler, rotations, units

FRAMES = Path(__file__).resolve().parents[1] / "rfm_server" / "frames"


def _tree() -> FrameTree:
    tree = FrameTree("w")
    tree.add("f", "w", FixedMotion([1.0, 0.0, 0.0]))
    return tree


def _lookup(motion, t: float = 1.0, order: int = 3):
    tree = _tree()
    tree.add("m", "w", motion)
    return tree.transform("w", "m", t, order)


# (what is refused, the call, the class expected, its field)
CASES = [
    # Kepler elements whose orbit is beyond float64 (a**3 overflowed, or underflowed to 0)
    ("kepler a=1e200", lambda: KeplerMotion(1.0, 1e200, 0.1), InvalidDefinitionError, "kepler.a"),
    ("kepler a=1e150", lambda: KeplerMotion(1.0, 1e150, 0.1), InvalidDefinitionError, "kepler.a"),
    ("kepler a=1e-110", lambda: KeplerMotion(1.0, 1e-110, 0.1), InvalidDefinitionError, "kepler.a"),
    ("kepler mu=1e300", lambda: KeplerMotion(1e300, 1e10, 0.1), InvalidDefinitionError, "kepler.a"),
    ("kepler e=1", lambda: KeplerMotion(1.0, 1.0, 1.0), InvalidDefinitionError, "kepler.e"),
    ("kepler mu text", lambda: KeplerMotion("x", 1.0, 0.1), InvalidDefinitionError, "kepler.mu"),
    ("kepler t far", lambda: _lookup(KeplerMotion(1.0, 1e-3, 0.1), 1e306), InvalidDefinitionError, "t"),
    # the kepler module's functions
    ("solve_kepler e=2", lambda: kepler.solve_kepler(0.0, 2.0), InvalidDefinitionError, "e"),
    ("solve_kepler M=inf", lambda: kepler.solve_kepler(math.inf, 0.1), InvalidDefinitionError, "M"),
    ("elements a<0", lambda: kepler.elements_to_state(-1.0, 0.1, 0, 0, 0, 0, 1.0), InvalidDefinitionError, "a"),
    ("propagate hyperbolic", lambda: kepler.propagate([1, 0, 0], [0, 2, 0], 1.0, 1.0), InvalidDefinitionError, "v0"),
    ("elements of hyperbolic", lambda: kepler.state_to_elements([1, 0, 0], [0, 2, 0], 1.0), InvalidDefinitionError, "v"),
    # quaternions
    ("quaternion text", lambda: rotations.as_unit_quaternion("abcd", "fixed.orientation"), InvalidDefinitionError, "fixed.orientation"),
    ("quaternion ragged", lambda: rotations.as_unit_quaternion([[1, 0, 0, 0], [1, 0]], "q"), InvalidDefinitionError, "q"),
    ("quaternion huge", lambda: rotations.as_unit_quaternion([1e200, 1e200, 0, 0], "q"), InvalidDefinitionError, "q"),
    ("quaternion norm 2", lambda: FixedMotion([0, 0, 0], [2.0, 0, 0, 0]), InvalidDefinitionError, "fixed.orientation"),
    # units
    ("length unit unknown", lambda: units.length_unit_m("parsec"), InvalidDefinitionError, None),
    ("time unit unhashable", lambda: units.time_unit_s([], "time_unit"), InvalidDefinitionError, "time_unit"),
    ("tree unit", lambda: FrameTree("w", "parsec"), InvalidDefinitionError, "length_unit"),
    ("add unit", lambda: _tree().add("g", "w", FixedMotion(), time_unit="fortnight"), InvalidDefinitionError, "time_unit"),
    # query arguments
    ("order 4", lambda: _tree().transform("w", "f", 0.0, 4), InvalidDefinitionError, "order"),
    ("order text", lambda: _tree().transform("w", "f", 0.0, "x"), InvalidDefinitionError, "order"),
    ("order unhashable", lambda: _tree().transform("w", "f", 0.0, [2]), InvalidDefinitionError, "order"),
    ("t text", lambda: _tree().transform("w", "f", "abc"), InvalidDefinitionError, "t"),
    ("t None", lambda: _tree().transform("w", "f", None), InvalidDefinitionError, "t"),
    ("t huge int", lambda: _tree().transform("w", "f", 10**400), InvalidDefinitionError, "t"),
    ("t nan", lambda: _tree().transform("w", "f", math.nan), InvalidDefinitionError, "t"),
    ("target unhashable", lambda: _tree().transform(["w"], "f", 0.0), UnknownFrameError, "target"),
    ("source unhashable", lambda: _tree().path("w", ["f"]), UnknownFrameError, "source"),
    ("states text", lambda: _tree().transform_states("w", "f", 0.0, ["a", "b", "c"]), InvalidDefinitionError, "states"),
    ("states ragged", lambda: _tree().transform_states("w", "f", 0.0, [[1, 2, 3], [1, 2]]), InvalidDefinitionError, "states"),
    ("states width", lambda: _tree().transform_states("w", "f", 0.0, [1, 2, 3, 4]), InvalidDefinitionError, "states"),
    ("compose orders", lambda: StateTransform.identity(1) @ StateTransform.identity(2), InvalidDefinitionError, None),
    # definitions
    ("parent unhashable", lambda: _tree().add("g", ["w"], FixedMotion()), UnknownFrameError, "parent"),
    ("reparent unhashable", lambda: _tree().reparent("f", ["w"]), UnknownFrameError, "parent"),
    ("not a motion", lambda: _tree().add("g", "w", {"kind": "fixed"}), InvalidDefinitionError, "motion"),
    ("samples text", lambda: SampledMotion(["a"], [[0, 0, 0]]), InvalidDefinitionError, "sampled.t"),
    ("sample position text", lambda: SampledMotion([0.0], [["a", 0, 0]]), InvalidDefinitionError, "sampled.position"),
    ("max_samples text", lambda: SampledMotion(max_samples="x"), InvalidDefinitionError, "sampled.max_samples"),
    ("max_samples fraction", lambda: SampledMotion(max_samples=2.5), InvalidDefinitionError, "sampled.max_samples"),
    ("samples to a fixed frame", lambda: _tree().add_samples("f", [0.0], [[0, 0, 0]]), InvalidDefinitionError, None),
    ("angular velocity beyond float64", lambda: UniformMotion(angular_velocity=[1e300, 1e300, 0]), InvalidDefinitionError,
     "uniform.angular_velocity"),
    ("rotation angle beyond float64", lambda: _lookup(UniformMotion(angular_velocity=[1e150, 0, 0]), 1e300),
     InvalidDefinitionError, "t"),
    ("intermediate not lists", lambda: IntermediateMotion(5, [0.0], [[0, 0, 0]], [[0, 0, 0]]), InvalidDefinitionError,
     "intermediate.t_start"),
    ("intermediate start text", lambda: IntermediateMotion(["x"], [0.0], [[0, 0, 0]], [[0, 0, 0]]),
     InvalidDefinitionError, "intermediate.t_start"),
    ("intermediate epoch shape", lambda: IntermediateMotion([0.0], [[0.0, 1.0]], [[0, 0, 0]], [[0, 0, 0]]),
     InvalidDefinitionError, "intermediate.epoch"),
    ("intermediate jumps text", lambda: IntermediateMotion([0.0], [0.0], [[0, 0, 0]], [[0, 0, 0]], jumps_position="x"),
     InvalidDefinitionError, "intermediate.jumps_position"),
    ("intermediate jumps fraction", lambda: IntermediateMotion([0.0], [0.0], [[0, 0, 0]], [[0, 0, 0]],
                                                               jumps_velocity=[0.5, 0, 0]),
     InvalidDefinitionError, "intermediate.jumps_velocity"),
    ("intermediate max_segments", lambda: IntermediateMotion([0.0], [0.0], [[0, 0, 0]], [[0, 0, 0]], max_segments="x"),
     InvalidDefinitionError, "intermediate.max_segments"),
    ("composed without edges", lambda: motion_from_dict({"kind": "composed"}), InvalidDefinitionError, "motion"),
    ("composed bad edge", lambda: motion_from_dict({"kind": "composed", "edges": [{}], "to_tree": 1.0}),
     InvalidDefinitionError, "motion"),
    ("unknown kind", lambda: motion_from_dict({"kind": ["fixed"]}), InvalidDefinitionError, "motion.kind"),
    ("frame dict without motion", lambda: FrameTree.from_dicts({"name": "w"}, [{"name": "a", "parent": "w"}]),
     InvalidDefinitionError, "motion"),
    ("root dict without name", lambda: FrameTree.from_dicts({}, []), InvalidDefinitionError, "root.name"),
]


@pytest.mark.parametrize("call, cls, field", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_refusals_are_frame_errors_naming_their_field(call, cls, field):
    with np.errstate(all="ignore"), pytest.raises(FrameError) as info:
        call()
    assert type(info.value) is cls, f"{type(info.value).__name__}: {info.value}"
    assert info.value.field == field
    assert not isinstance(info.value, InvalidMessageError)
    assert str(info.value)  # a message naming what was wrong


@pytest.mark.parametrize("a", [1e-100, 1e100])
def test_kepler_extremes_that_fit_float64_still_work(a):
    """Just inside the limits the orbit is computed, finite, on its ellipse."""
    T = _lookup(KeplerMotion(1.0, a, 0.5), 0.25 * 2 * math.pi * math.sqrt(a**3))
    r = float(np.linalg.norm(T.offset[0:3]))
    assert np.all(np.isfinite(T.offset)) and 0.5 * a * (1 - 1e-12) <= r <= 1.5 * a * (1 + 1e-12)


def test_from_code_survives_a_code_that_is_not_a_number():
    exc = errors.from_code("x", "odd")
    assert type(exc) is errors.FrameError and "x" in str(exc)
    assert type(errors.from_code(2, "m")) is errors.UnknownFrameError


def test_error_codes_are_unique_and_registered():
    with pytest.raises(TypeError, match="taken"):
        type("Clash", (errors.FrameError,), {}, code=3)
    assert errors.CODES[3] is errors.NotConnectedError


def test_the_core_raises_no_builtin_error_and_never_the_wire_error():
    """By inspection: no ``raise ValueError``/``TypeError``/... in rfm_server/frames, and only
    errors.py mentions InvalidMessageError."""
    builtin = {"ValueError", "TypeError", "OverflowError", "ZeroDivisionError", "KeyError", "IndexError"}
    for path in sorted(FRAMES.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Raise) and node.exc is not None:
                exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
                name = exc.id if isinstance(exc, ast.Name) else getattr(exc, "attr", None)
                # errors.py's own TypeError: a programming error when a code is defined twice
                assert name not in builtin or path.name == "errors.py", f"{path.name}:{node.lineno} raises {name}"
        if path.name != "errors.py":
            assert "InvalidMessageError" not in path.read_text(), path.name


def test_every_code_is_listed_where_readers_look():
    """The error_reply schema's code list, the errors module's tree and the design record name
    every code of errors.CODES, access refusals (18) included."""
    import json
    import re

    root = Path(__file__).resolve().parents[1]
    listed = json.loads((root / "schemas" / "error_reply.json").read_text())["properties"]["code"]["description"]
    assert dict((int(c), n) for c, n in re.findall(r"(\d+) ([A-Za-z]+Error)", listed)) == \
        {c: cls.__name__ for c, cls in errors.CODES.items()}
    doc = errors.__doc__ or ""
    design = (root / "docs" / "design.md").read_text()
    for code, cls in errors.CODES.items():
        assert f"{cls.__name__} ({code})" in doc
        assert re.search(rf"`{cls.__name__}`\s+\(?{code}\b", design), cls.__name__
    assert errors.AccessDeniedError.code == 18 and "AccessDeniedError" in errors.__all__
