"""Answers that are not finite numbers, on a real server and its mirrors.

A definition that cannot be evaluated in float64 (a Chebyshev record so short or coefficients
so large that the series overflows) is refused when it is defined, naming the field. A frame
that is accepted but whose transform is not finite at some time (a sampled frame whose
interpolation overflows, or links whose sum overflows) is refused at lookup with a
``LimitExceededError`` (code 13) by the server, a full mirror and a partial mirror alike: the
same field and the same message, which names the cause; never a NaN or an infinity.
"""

from __future__ import annotations

import numpy as np
import pytest

from rfm_server.frames import errors


def _cheb(**kw):
    return {"kind": "chebyshev", "t_start": 0.0, "interval": 100.0, "n_coef": 2, "coefficients": [1, 0, 2, 0, 3, 0],
            **kw}


def test_degenerate_chebyshev_definitions_are_refused_naming_the_field(shared_server, client_factory):
    c = client_factory(shared_server, client_id="nf-define")
    for name, motion, field, said in [
        ("nf-tiny", _cheb(interval=1e-320), "chebyshev.interval", "at least 1e-150"),
        ("nf-huge", _cheb(coefficients=[1e308] * 6), "chebyshev.coefficients", "the series' value can reach"),
        ("nf-fast", _cheb(interval=1e-140, coefficients=[0.0, 1e300] * 3), "chebyshev.coefficients",
         "first derivative"),
    ]:
        with pytest.raises(errors.InvalidDefinitionError) as info:
            c.define(name, "ssb", motion)
        assert info.value.code == errors.InvalidDefinitionError.code and field in (info.value.field or ""), info.value
        assert said in info.value.message, info.value.message
        with pytest.raises(errors.UnknownFrameError):
            c.lookup("ssb", name, 0.0)  # nothing of it was kept


def test_a_non_finite_answer_is_refused_alike_by_the_server_and_the_mirrors(shared_server, client_factory):
    c = client_factory(shared_server, client_id="nf-lookup")
    big = {"kind": "chebyshev", "t_start": 0.0, "interval": 100.0, "n_coef": 1, "coefficients": [8e307, 0.0, 0.0]}
    c.define("nf-a", "ssb", big)  # each link finite (8e307), two of them too (1.6e308), three are not
    c.define("nf-b", "nf-a", big)
    c.define("nf-c", "nf-b", big)
    c.define("nf-s", "ssb", {"kind": "sampled", "t": [0.0, 1.0], "position": [[1e308, 0, 0], [-1e308, 0, 0]],
                             "velocity": [[1e308, 0, 0], [1e308, 0, 0]]})  # its interpolation overflows
    x = np.zeros((1, 6))
    with c.listener() as full, c.listener(frames=["nf-c", "nf-s"]) as pm:
        assert full.wait_for(lambda t: "nf-s" in t and "nf-c" in t, 10.0)
        cases = [("nf-c", 1.0, "composing them in these frames' units", "larger units"),
                 ("nf-s", 0.5, "the motion of frame 'nf-s' (sampled) has no finite state at time 0.5", "redefine")]
        for name, t, cause, advice in cases:
            for op, field in (("lookup", "offset"), ("transform", "states")):
                said = []
                for who in (c, full, pm):
                    with pytest.raises(errors.LimitExceededError) as info:
                        if op == "lookup":
                            who.lookup("ssb", name, t)
                        else:
                            who.transform("ssb", name, t, x)
                    e = info.value
                    assert e.code == 13 and e.field == field, (who, e)
                    assert cause in e.message and advice in e.message and "states states" not in e.message, e.message
                    said.append(e.message)
                assert said[0] == said[1] == said[2], said
        # at a time where the answer is finite, all three give the same bits
        want = c.lookup("ssb", "nf-b", 1.0).transform
        for who in (full, pm):
            got = who.lookup("ssb", "nf-b", 1.0).transform
            assert got.offset.tobytes() == want.offset.tobytes() and np.isfinite(got.offset).all()
