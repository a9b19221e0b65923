"""The frame-name rule, written once: tree, codec and ``schemas/common.json`` all use it.

A frame name is one or more chunks of letters, digits and ``_ . + = ~ : -`` separated by single
``/``, at most :data:`MAX_NAME_LENGTH` characters: usable as the tail of a zenoh key expression
(no ``*``, ``$``, ``?``, ``#``, ``@``, whitespace, empty chunk, leading or trailing ``/``).
``tests/test_core_api.py`` checks that the schema's ``frame_name`` carries this very pattern and
length.
"""

from __future__ import annotations

import re
from typing import Any

from rfm_server.frames import errors

__all__ = ["FRAME_NAME_PATTERN", "MAX_NAME_LENGTH", "is_frame_name", "validate_frame_name"]

#: the rule as a regular expression that means the same in Python and in JSON Schema (ECMA-262):
#: it ends with "no character follows", because Python's ``$`` also matches before a trailing
#: newline and ECMA's does not
FRAME_NAME_PATTERN = r"^[A-Za-z0-9_.+=~:\-]+(/[A-Za-z0-9_.+=~:\-]+)*(?![\s\S])"
#: the longest name accepted, in characters
MAX_NAME_LENGTH = 200

_NAME_RE = re.compile(FRAME_NAME_PATTERN)
_SEEN: set[str] = set()  # names that passed, bounded: frame names recur in every message
_SEEN_LIMIT = 4096


def is_frame_name(x: Any) -> bool:
    """True if ``x`` is a string that follows the rule (a set lookup for names seen before)."""
    if type(x) is not str:
        return False
    if x in _SEEN:
        return True
    if not 1 <= len(x) <= MAX_NAME_LENGTH or _NAME_RE.match(x) is None:
        return False
    if len(_SEEN) < _SEEN_LIMIT:
        _SEEN.add(x)
    return True


def validate_frame_name(name: Any, field: str | None = None) -> str:
    """Return ``name`` if it follows the rule, else raise
    :class:`~rfm_server.frames.errors.InvalidNameError` saying which part it breaks."""
    if is_frame_name(name):
        return name
    if not isinstance(name, str):
        raise errors.InvalidNameError(f"frame name must be a string, got {type(name).__name__}", field)
    if not name:
        raise errors.InvalidNameError("frame name is empty", field)
    if len(name) > MAX_NAME_LENGTH:
        raise errors.InvalidNameError(f"frame name is {len(name)} characters long, the limit is {MAX_NAME_LENGTH}", field)
    bad = sorted({c for c in name if c in "*$?#@ \t\r\n"}
                 | ({"/"} if "//" in name or name[0] == "/" or name[-1] == "/" else set()))
    detail = f"characters {''.join(bad)!r} are not allowed" if bad else "only letters, digits and _ . + = ~ : - are allowed"
    raise errors.InvalidNameError(
        f"frame name {name!r} is not a safe zenoh key: {detail}; "
        "use chunks of letters, digits and _ . + = ~ : - separated by single '/'", field)
