"""Edges of input that must be refused naming what was wrong: a frames file's ``base`` that is
a folder or the file itself, ``?ancestors`` values on a frames query, a list over msgpack's
container limit, and an update's ``sent`` far from the server's clock (on a real server)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
import zenoh

from clients.client import connect
from clients.processes import free_port
from rfm_server.frames import errors
from rfm_server.protocol import codec
from rfm_server.service import RfmService, ServiceConfig, load_frames_file

FRAME = '[[frames]]\nname = "x"\nparent = "ssb"\nmotion = {kind = "fixed", position = [0.0, 0.0, 0.0]}\n'


@pytest.fixture
def service():
    srv = RfmService(ServiceConfig(listen=[f"tcp/127.0.0.1:{free_port()}"])).open()
    try:
        yield srv
    finally:
        srv.close()


# ------------------------------------------------------------------ frames file base


@pytest.mark.parametrize("base, said", [
    ("sub", "base 'sub' is a folder, not a frames file"),
    ("net.toml", "base 'net.toml' names this file itself"),
    ("bad.toml", "base 'bad.toml' is not valid TOML"),
    ("missing.toml", "base 'missing.toml': no such file next to it"),
])
def test_a_frames_file_base_that_is_no_other_frames_file_is_named(tmp_path, base, said):
    (tmp_path / "sub").mkdir()
    (tmp_path / "bad.toml").write_text("[[frames]\n")
    path = tmp_path / "net.toml"
    path.write_text(f'base = "{base}"\n' + FRAME)
    with pytest.raises(errors.InvalidDefinitionError) as info:
        load_frames_file(path)
    assert info.value.field == "base" and said in info.value.message, info.value.message
    assert str(path) in info.value.message


def test_a_frames_file_with_a_good_base_still_loads(tmp_path):
    (tmp_path / "other.toml").write_text(FRAME.replace('"x"', '"y"'))
    path = tmp_path / "net.toml"
    path.write_text('base = "other.toml"\n' + FRAME)
    tree = load_frames_file(path)
    assert tree.frame("x").parent == tree.frame("y").parent == "ssb"


# ------------------------------------------------------------------ ?ancestors


def _frames_get(session: zenoh.Session, selector: str) -> tuple[list[str], list[errors.FrameError]]:
    names, errs = [], []
    for r in session.get(selector, timeout=5.0, accept_replies=zenoh.ReplyKeyExpr.ANY):
        if r.ok is not None:
            names.append(str(r.ok.key_expr)[len("rfm/frames/"):])
        else:
            errs.append(codec.error_from_wire(r.err.payload.to_bytes()))
    return sorted(names), errs


def test_ancestors_takes_yes_or_no_values_and_refuses_others(service):
    """``?ancestors`` alone or =1/true/yes/on: the frame and its ancestors; =0/false/no/off:
    the frame alone; another value: one error reply naming ``ancestors``, no snapshot."""
    with connect(service.cfg.listen[0], client_id="anc", wait_s=5.0) as c:
        c.define("a", "ssb", {"kind": "fixed", "position": [0.0, 0.0, 0.0]})
        c.define("a/b", "a", {"kind": "fixed", "position": [0.0, 0.0, 0.0]})
        s = c.session
        with_ancestors = sorted(["a/b", "a", "ssb"])
        for q in ("ancestors", "ancestors=1", "ancestors=true", "ancestors=YES", "ancestors=on", "ancestors;x=1"):
            names, errs = _frames_get(s, f"rfm/frames/a/b?{q}")
            assert not errs and names == with_ancestors, (q, names, errs)
        for q in ("ancestors=0", "ancestors=false", "ancestors=No", "ancestors=off", "x=1"):
            names, errs = _frames_get(s, f"rfm/frames/a/b?{q}")
            assert not errs and names == ["a/b"], (q, names, errs)
        for q in ("ancestors=2", "ancestors=maybe"):
            names, errs = _frames_get(s, f"rfm/frames/a/b?{q}")
            assert names == [] and len(errs) == 1, (q, names, errs)
            assert isinstance(errs[0], errors.InvalidMessageError) and errs[0].field == "ancestors"
            assert q.partition("=")[2] in errs[0].message


# ------------------------------------------------------------------ msgpack container limit


@pytest.mark.parametrize("obj, said", [
    ([0.0] * ((1 << 20) + 1), "a list of 1048577 items; the server's limit is 1048576 items"),
    ({"k": "x" * ((1 << 20) + 1)}, "a string of 1048577 bytes; the server's limit is 1048576 bytes"),
])
def test_a_container_over_the_decoding_limit_is_a_limit_naming_it(obj, said):
    raw = msgpack.packb({"v": 1, "op": "define", "client_id": "c", "frame": {
        "name": "big", "parent": "ssb", "motion": {"kind": "chebyshev", "coefficients": obj}}})
    for decode in (codec.unpack, lambda p: codec.decode(p, "define_request")):
        with pytest.raises(errors.LimitExceededError) as info:
            decode(raw)
        assert said in info.value.message and info.value.field == "<payload>", info.value.message


# ------------------------------------------------------------------ sent far from the server's clock


def test_a_send_time_far_from_the_servers_clock_reaches_its_sender(service):
    """A batch whose ``sent`` is 1e300 is refused (field sent) to its sender, which then
    publishes without ``sent``; its next updates are applied."""
    with connect(service.cfg.listen[0], client_id="skew", wait_s=5.0) as rfm:
        rfm.define("k", "ssb", {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]]})
        raw = codec.encode({"v": 1, "client_id": rfm.client_id, "session": rfm.session_id, "seq": 1, "sent": 1e300,
                            "updates": [{"name": "k", "samples": {"t": np.array([1.0]), "position": np.zeros((1, 3))}}]})
        rfm.session.put(f"rfm/updates/{rfm.client_id}", raw)
        with rfm._flow:  # a raw put: the library did not count it
            rfm._sent += 1
        assert rfm.wait_refusals(1, 5.0)
        [r] = list(rfm.refusals)
        assert isinstance(r, errors.InvalidMessageError) and r.field == "sent" and "server's clock" in str(r)
        assert rfm.send_time is False
        rfm.update("k", 2.0, [1.0, 0.0, 0.0])
        counts = rfm.flush(5.0)
    assert (counts["applied"], counts["refused"]) == (1, 1), counts
    assert service.tree.frame("k").motion.window == (0.0, 2.0)
