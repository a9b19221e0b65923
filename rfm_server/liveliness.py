"""Liveliness tokens as the server and the client library follow them: a token's key ends in the
id of the session that declared it, and a sample is the token's arrival (PUT) or its end."""

from __future__ import annotations

import zenoh

__all__ = ["track"]


def track(live: set[str], sample: zenoh.Sample) -> bool:
    """Add the id at the end of the token's key to ``live`` when ``sample`` is its arrival (True),
    else remove it (False). The caller holds whatever lock guards ``live``."""
    sid = str(sample.key_expr).rsplit("/", 1)[-1]
    if sample.kind == zenoh.SampleKind.PUT:
        live.add(sid)
        return True
    live.discard(sid)
    return False
