"""One-sample updates, the message ``RfmClient.update`` sends for one sample: its byte layout
(``codec.OneSampleUpdate``), its numpy-free decoder, and the tree's one-sample append, each
checked against the general codec and tree it stands in for."""

from __future__ import annotations

import math
import random
import time

import numpy as np
import pytest

from rfm_server.frames import errors
from rfm_server.frames.tree import FrameTree
from rfm_server.protocol import codec

SESSION = "0123456789abcdef0123456789abcdef"
SEQS = [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63]


def _damaged(rng: random.Random, raw: bytes) -> bytes:
    """``raw`` with one to three of its bytes set to random values."""
    out = bytearray(raw)
    for _ in range(rng.randint(1, 3)):
        out[rng.randrange(len(out))] = rng.randrange(256)
    return bytes(out)


def _message(name, cid, session, seq, t, p, sent):
    msg = {"v": 1, "name": name, "client_id": cid, "session": session, "seq": seq,
           "samples": {"t": np.atleast_1d(np.asarray(t, dtype=np.float64)),
                       "position": np.atleast_2d(np.asarray(p, dtype=np.float64))}}
    if sent is not None:
        msg["sent"] = sent
    return msg


@pytest.mark.parametrize("with_sent", [True, False])
def test_the_layout_writes_the_bytes_the_codec_writes_and_reads_them_back(with_sent):
    rng = random.Random(7)
    for k in range(400):
        name = rng.choice(["a", "latprobe", "sat/leo-1", "x" * 60])
        cid = f"client-{rng.randrange(10**6)}"
        session = f"{rng.getrandbits(128):032x}"
        seq = SEQS[k % len(SEQS)]
        t = rng.uniform(-1e12, 1e12)
        p = [rng.uniform(-1e12, 1e12) for _ in range(3)]
        sent = time.time() if with_sent else None
        form = codec.OneSampleUpdate(name, cid, session, with_sent)
        tb, pb = codec.one_sample_bytes(t, p)
        raw = form.encode(seq, tb, pb, sent)
        assert raw == codec.encode(_message(name, cid, session, seq, t, p, sent))
        assert form.match(raw) == (seq, t, tb, pb)
        other = codec.OneSampleUpdate(name, cid, session, not with_sent)
        assert other.match(raw) is None  # the other layout (with or without sent) is not this one


def test_whatever_the_layout_matches_the_codec_decodes_to_the_same_message():
    """Damaged copies of real messages (one to three bytes changed, seeded): every one the
    layout matches is a message the codec accepts, with the same sequence number, sample and
    identity; the ones it does not match are left to the codec."""
    rng = random.Random(11)
    form = codec.OneSampleUpdate("latprobe", "owner-1", SESSION, True)
    matched = 0
    for k in range(20_000):
        tb, pb = codec.one_sample_bytes(rng.uniform(0, 1e6), [rng.uniform(-1, 1) for _ in range(3)])
        raw = _damaged(rng, form.encode(SEQS[k % len(SEQS)], tb, pb, 1.7e9))
        got = form.match(raw)
        if got is None:
            continue
        matched += 1
        msg = codec.decode(raw, "frame_update")
        s = msg["samples"]
        assert (msg["seq"], float(s["t"][0]), s["t"].tobytes(), s["position"].tobytes()) == got
        assert (msg["name"], msg["client_id"], msg["session"]) == ("latprobe", "owner-1", SESSION)
    assert matched > 1000  # damage inside the numbers themselves is common: the check is exercised


def test_the_layout_refuses_non_finite_numbers_and_cut_or_padded_payloads():
    form = codec.OneSampleUpdate("a", "c", SESSION, True)
    good_t, good_p = codec.one_sample_bytes(1.0, [1.0, 2.0, 3.0])
    for t, p, sent in [(math.nan, [0, 0, 0], 1.0), (1.0, [0, math.inf, 0], 1.0), (1.0, [0, 0, 0], -1.0),
                       (1.0, [0, 0, 0], math.nan), (math.inf, [0, 0, 0], 1.0)]:
        tb, pb = codec.one_sample_bytes(t, p)
        raw = form.encode(5, tb, pb, sent)
        assert form.match(raw) is None
        with pytest.raises(errors.FrameError):
            codec.decode(raw, "frame_update")
    for seq in SEQS:
        raw = form.encode(seq, good_t, good_p, 1.0)
        assert all(form.match(raw[:n]) is None for n in range(len(raw)))
        assert form.match(raw + b"\x00") is None


def test_a_layout_is_made_only_of_names_the_contract_allows():
    for name, cid, session, field in [("bad name", "c", SESSION, "name"), ("a", "bad id", SESSION, "client_id"),
                                      ("a", "c", "not-hex", "session")]:
        with pytest.raises(errors.InvalidMessageError) as e:
            codec.OneSampleUpdate(name, cid, session)
        assert e.value.field == field


def test_the_numpy_free_decoder_agrees_with_the_codec():
    """Damaged copies (seeded) of a one-sample update: whatever the numpy-free decoder accepts,
    the codec accepts with the same content; the rest it leaves to the codec (None)."""
    rng = random.Random(5)
    raw0 = codec.encode(_message("latprobe", "owner-1", SESSION, 300, 2.5, [1.0, 2.0, 3.0], 1.7e9))
    got = codec.decode_one_sample_update(raw0)
    assert got is not None and got[1] == 2.5 and got[0]["session"] == SESSION
    accepted = 0
    for _ in range(20_000):
        raw = _damaged(rng, raw0)
        one = codec.decode_one_sample_update(raw)
        if one is None:
            continue
        accepted += 1
        msg = codec.decode(raw, "frame_update")
        assert msg["samples"]["t"].tobytes() == one[2] and msg["samples"]["position"].tobytes() == one[3]
        assert {k: v for k, v in msg.items() if k != "samples"} == {k: v for k, v in one[0].items() if k != "samples"}
    assert accepted > 1000


@pytest.mark.parametrize("t, p", [(1.5, [1, 2, 3]), (2, (1.0, 2.5, -3e300)), (np.float64(3.25), np.array([1.0, 2.0, 3.0])),
                                  (1.0, np.array([[1.0, 2.0, 3.0]])), (-0.0, [0.0, -0.0, 5e-324])])
def test_one_sample_bytes_are_the_float64_conversions(t, p):
    tb, pb = codec.one_sample_bytes(t, p)
    assert tb == np.atleast_1d(np.asarray(t, dtype=np.float64)).tobytes()
    assert pb == np.atleast_2d(np.asarray(p, dtype=np.float64)).tobytes()


@pytest.mark.parametrize("t, p", [(True, [1, 2, 3]), (1.0, [1, 2]), (1.0, ["a", 1, 2]), (10**400, [1, 2, 3]),
                                  (1.0, np.zeros(3, dtype=np.float32)), ("1", [1, 2, 3]), (1.0, np.zeros((3, 1))),
                                  (np.array([1.0]), [1, 2, 3]), (1.0, [[1, 2, 3]])])
def test_anything_else_is_left_to_the_general_conversion(t, p):
    assert codec.one_sample_bytes(t, p) is None


def _sampled_tree():
    tree = FrameTree("root")
    tree.add_from_dict({"name": "s", "parent": "root",
                        "motion": {"kind": "sampled", "t": [0.0], "position": [[0.0, 0.0, 0.0]], "max_samples": 4}})
    tree.add_from_dict({"name": "f", "parent": "root", "motion": {"kind": "fixed", "position": [1.0, 0.0, 0.0]}})
    return tree


def test_the_one_sample_append_holds_what_add_samples_holds():
    a, b = _sampled_tree(), _sampled_tree()
    for k in range(1, 7):
        row = np.frombuffer(np.array([k, -k, 2.0 * k]).tobytes())
        assert a.add_one_sample("s", float(k), row) == b.add_samples("s", [float(k)], [[k, -k, 2.0 * k]])
    state = np.array([0.5, 1.0, -2.0, 0.1, 0.0, 0.3])
    for tt in (3.0, 4.25, 6.0):
        np.testing.assert_array_equal(a.transform_states("root", "s", tt, state), b.transform_states("root", "s", tt, state))
    assert a.frame("s").motion.window == b.frame("s").motion.window == (3.0, 6.0)  # max_samples 4: the newest four
    assert a.frame_to_dict("s") == b.frame_to_dict("s")


def test_the_one_sample_append_keeps_nothing_for_a_time_not_after_the_last():
    tree = _sampled_tree()
    assert tree.add_one_sample("s", 2.0, np.zeros(3)) == 2
    assert tree.add_one_sample("s", 2.0, np.ones(3)) is None
    assert tree.add_one_sample("s", 1.0, np.ones(3)) is None
    assert tree.frame("s").motion.window == (0.0, 2.0)
    with pytest.raises(errors.InvalidDefinitionError):
        tree.add_one_sample("f", 3.0, np.zeros(3))
    assert tree.sampled_frame("f") is None and tree.sampled_frame("nope") is None and tree.sampled_frame("root") is None
    f, m = tree.sampled_frame("s")
    assert f.name == "s" and tree.append_checked_sample_to(m, 3.0, np.zeros(3)) == 3


@pytest.mark.parametrize("t, p", [(math.nan, np.zeros(3)), (math.inf, np.zeros(3)), (1.0, np.array([math.nan, 0.0, 0.0])),
                                  (1.0, np.zeros(2)), (1.0, [1.0, math.inf, 0.0]), ("x", np.zeros(3))])
def test_the_one_sample_append_refuses_what_add_samples_refuses_and_keeps_nothing(t, p):
    a, b = _sampled_tree(), _sampled_tree()
    with pytest.raises(errors.InvalidDefinitionError) as general:
        b.add_samples("s", [t], [p])
    with pytest.raises(errors.InvalidDefinitionError) as one:
        a.add_one_sample("s", t, p)
    assert one.value.field == general.value.field
    assert a.frame_to_dict("s") == b.frame_to_dict("s") == _sampled_tree().frame_to_dict("s")


@pytest.mark.parametrize("p", [[1.0, 2.0, 3.0], np.array([[1.0, 2.0, 3.0]]), np.array([1, 2, 3]), np.array([1.0, 2.0, 3.0], ">f8")])
def test_the_one_sample_append_takes_other_forms_as_add_samples_takes_them(p):
    a, b = _sampled_tree(), _sampled_tree()
    assert a.add_one_sample("s", 1.0, p) == b.add_samples("s", [1.0], np.atleast_2d(p)) == 2
    assert a.frame_to_dict("s") == b.frame_to_dict("s")
    state = np.array([0.5, 1.0, -2.0, 0.1, 0.0, 0.3])
    np.testing.assert_array_equal(a.transform_states("root", "s", 0.5, state), b.transform_states("root", "s", 0.5, state))


def test_an_update_of_a_name_that_is_no_frame_name_is_sent_and_refused_whatever_the_form_of_t(shared_server, client_factory):
    """One sample of a name the contract refuses: whether ``t`` is a number (the one-sample path)
    or a list (the general path), the update is published and the server refuses it naming
    ``name``; every sequence number is used (no gap: all are acknowledged)."""
    c = client_factory(shared_server)
    for t in (1.0, [1.0]):
        c.update("bad name", t, [1.0, 2.0, 3.0])
    flow = c.flush(10)
    assert flow["refused"] == 2 and flow["unacknowledged"] == 0, flow
    assert c.wait_refusals(2, 10)
    assert [r.field for r in c.refusals][-2:] == ["name", "name"]
