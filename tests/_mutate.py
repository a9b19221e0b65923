"""Random damage for the tests that compare the codec's fast decoders with its general path."""

from __future__ import annotations

import copy
import random
from typing import Any

from rfm_server.protocol import codec


def mutate(rng: random.Random, holder: dict[str, Any], keys: list[str], values: list[Any]) -> None:
    """Damage ``holder`` once: one of its keys or of ``keys``, removed (a quarter of the time) or
    set to a copy of one of ``values``."""
    key = rng.choice(sorted(holder) + keys)
    if rng.random() < 0.25:
        holder.pop(key, None)
    else:
        holder[key] = copy.deepcopy(rng.choice(values))


def encoded(msg: Any) -> bytes | None:
    """``msg`` encoded, or None where the codec cannot encode it (a damage that does not reach the wire)."""
    try:
        return codec.encode(msg)
    except (TypeError, ValueError):
        return None
