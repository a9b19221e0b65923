"""The snapshot on disk: the file store of :class:`~rfm_server.protocol.handlers.FrameService`.

File format (version 2). One header line, then the body::

    RFMSNAP 2 sha256=<64 hex digits of the body> bytes=<body length>\\n
    <body: one msgpack map, FrameService.snapshot_data()>

A file without the header whose first byte opens a msgpack map is a version-1 snapshot (written
before the header existed): it is loaded, with a log line saying it has no checksum, and the
next save writes version 2.

Writing is atomic and keeps the last good state: the new snapshot goes to a temporary file in the
same folder (fsync), the current snapshot becomes ``<file>.prev`` (a hard link, so ``<file>`` is
never missing), the temporary file is renamed over ``<file>``, and the folder is fsynced. A crash
leaves the old snapshot or the new one, never a mixture; a failed write removes its temporary
file and leaves both files as they were.

Loading checks, in order: the header (magic, version, length: a truncated file is named as
such), the sha256 of the body (a flipped bit anywhere is caught), that the body is msgpack, that
it is a map with ``kind`` ``rfm-snapshot``, a ``root`` map and a ``frames`` list of maps each
with a ``name``, and that the frames rebuild a tree. Any failure is a :class:`SnapshotError`
naming the file and the problem. **Recovery rule**: a damaged ``<file>`` is never replaced
automatically, not even by an intact ``<file>.prev``: the server refuses to start and the message
says whether ``<file>.prev`` is intact and the command that starts from it
(``mv <file>.prev <file>``), so that no state is silently rolled back.
"""

from __future__ import annotations

import glob
import hashlib
import os
import re
from typing import Any

from rfm_server.frames import errors
from rfm_server.frames.tree import FrameTree
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import tree_from_snapshot

__all__ = ["FileStore", "SnapshotError", "FORMAT_VERSION", "encode_snapshot", "decode_snapshot"]

#: the snapshot file format written (see the module docstring)
FORMAT_VERSION = 2
_MAGIC = b"RFMSNAP "
_HEADER_RE = re.compile(rb"RFMSNAP (\d+) sha256=([0-9a-f]{64}) bytes=(\d+)\n")
_MAX_HEADER = 160


class SnapshotError(ValueError):
    """A snapshot file that cannot be used; the message names the file and the problem."""


def encode_snapshot(data: dict[str, Any]) -> bytes:
    """The bytes of a version-2 snapshot file for the snapshot map ``data``."""
    body = codec.encode(data)
    head = f"RFMSNAP {FORMAT_VERSION} sha256={hashlib.sha256(body).hexdigest()} bytes={len(body)}\n"
    return head.encode("ascii") + body


def decode_snapshot(raw: bytes, where: str = "<snapshot>") -> tuple[FrameTree, dict[str, Any], int]:
    """The tree, the snapshot map and the format version of a snapshot file's bytes.

    Raises
    ------
    SnapshotError
        Anything wrong with it (header, length, checksum, msgpack, structure, frames); the
        message starts with ``where``.
    """
    if raw.startswith(_MAGIC):
        m = _HEADER_RE.match(raw[:_MAX_HEADER])
        if m is None:
            first = raw[:_MAX_HEADER].split(b"\n")[0][:80]
            raise SnapshotError(f"{where}: damaged header {first!r}")
        version, digest, size = int(m.group(1)), m.group(2).decode(), int(m.group(3))
        if version != FORMAT_VERSION:
            raise SnapshotError(f"{where}: snapshot format version {version}; this server reads version "
                                f"{FORMAT_VERSION} (and 1)")
        body = raw[m.end():]
        if len(body) != size:
            raise SnapshotError(f"{where}: truncated or extended: the header says {size} bytes of body, "
                                f"the file has {len(body)}")
        if hashlib.sha256(body).hexdigest() != digest:
            raise SnapshotError(f"{where}: checksum mismatch: the content was altered or damaged after it "
                                "was written")
    elif raw[:1] and (0x80 <= raw[0] <= 0x8F or raw[0] in (0xDE, 0xDF)):
        version, body = 1, raw  # written before the header existed: no checksum to check
    elif not raw:
        raise SnapshotError(f"{where}: empty file")
    else:
        raise SnapshotError(f"{where}: not an RFM snapshot (no 'RFMSNAP' header and not a msgpack map)")
    try:
        data = codec.unpack(body)
    except errors.FrameError as exc:
        raise SnapshotError(f"{where}: body is not msgpack: {exc.message}") from None
    if not isinstance(data, dict):
        raise SnapshotError(f"{where}: holds a {type(data).__name__}, not a snapshot map")
    if data.get("kind", "rfm-snapshot") != "rfm-snapshot":
        raise SnapshotError(f"{where}: kind is {data.get('kind')!r}, not 'rfm-snapshot'")
    root, frames = data.get("root"), data.get("frames")
    if not isinstance(root, dict):
        raise SnapshotError(f"{where}: no 'root' map (got {type(root).__name__})")
    if not isinstance(frames, list):
        raise SnapshotError(f"{where}: no 'frames' list (got {type(frames).__name__})")
    for i, d in enumerate(frames):
        if not isinstance(d, dict) or not isinstance(d.get("name"), str):
            raise SnapshotError(f"{where}: frames[{i}] is not a frame map with a name")
    since = data.get("stale_since", {})
    if not isinstance(since, dict):
        raise SnapshotError(f"{where}: 'stale_since' is a {type(since).__name__}, not a map")
    try:
        tree = tree_from_snapshot(data)
    except errors.FrameError as exc:
        raise SnapshotError(f"{where}: its frames do not form a valid tree: {exc.message}") from None
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
        raise SnapshotError(f"{where}: malformed frame definitions ({type(exc).__name__}: {exc})") from None
    return tree, data, version


class FileStore:
    """Snapshots in the file ``path`` (and the last good one before it in ``<path>.prev``).

    Parameters
    ----------
    path : str or os.PathLike
        The snapshot file; its folder must exist.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self.prev = self.path + ".prev"
        #: the format version of the snapshot loaded (1: no checksum), None before a load
        self.loaded_version: int | None = None

    @property
    def where(self) -> str:
        """The snapshot's path (for messages and the status reply)."""
        return self.path

    def exists(self) -> bool:
        """True if a snapshot file is there (or only its ``.prev``: :meth:`load` then says what to do)."""
        return os.path.exists(self.path) or os.path.exists(self.prev)

    def _tmp(self) -> str:
        folder = os.path.dirname(os.path.abspath(self.path))
        return os.path.join(folder, f".{os.path.basename(self.path)}.tmp-{os.getpid()}")

    def remove_leftovers(self) -> list[str]:
        """Remove temporary files a killed server left beside the snapshot; their names."""
        folder = os.path.dirname(os.path.abspath(self.path))
        pattern = os.path.join(glob.escape(folder), f".{glob.escape(os.path.basename(self.path))}.tmp-*")
        gone = []
        for p in glob.glob(pattern):
            try:
                os.unlink(p)
                gone.append(p)
            except OSError:
                pass
        return gone

    def _read(self, path: str) -> tuple[FrameTree, dict[str, Any], int]:
        with open(path, "rb") as fh:
            raw = fh.read()
        return decode_snapshot(raw, path)

    def load(self) -> tuple[FrameTree, dict[str, Any]]:
        """The tree of the snapshot on disk and the snapshot map (see the module docstring for
        the checks and the recovery rule).

        Raises
        ------
        OSError
            The file cannot be read.
        SnapshotError
            It is damaged or not a snapshot, or only ``<path>.prev`` is there; the message says
            what is wrong and how to recover.
        """
        if not os.path.exists(self.path):
            raise SnapshotError(
                f"{self.path} is missing but {self.prev} is there: to start from it run "
                f"'mv {self.prev} {self.path}'; to start afresh remove {self.prev}")
        try:
            tree, data, version = self._read(self.path)
        except SnapshotError as exc:
            raise SnapshotError(f"{exc}; {self._prev_advice()}") from None
        self.loaded_version = version
        return tree, data

    def _prev_advice(self) -> str:
        """What the refusal of a damaged snapshot tells the operator about ``.prev``."""
        if not os.path.exists(self.prev):
            return (f"no previous snapshot {self.prev} is kept; move {self.path} away to start from the "
                    "frames file (its state is lost)")
        try:
            tree, data, _ = self._read(self.prev)
        except (SnapshotError, OSError) as exc:
            return f"the previous snapshot is damaged too ({exc}); move both away to start afresh"
        return (f"the previous snapshot {self.prev} is intact ({len(tree)} frames, saved at "
                f"{data.get('saved_at')}): to start from it run 'mv {self.prev} {self.path}' (the changes "
                "after it are lost)")

    def save(self, data: dict[str, Any]) -> None:
        """Write the snapshot map ``data`` atomically, the current one kept as ``.prev`` (see the
        module docstring).

        Raises
        ------
        OSError
            The file or its folder could not be written; the previous snapshot is intact and no
            temporary file is left.
        """
        payload = encode_snapshot(data)
        folder = os.path.dirname(os.path.abspath(self.path))
        tmp = self._tmp()
        try:
            with open(tmp, "wb") as fh:
                fh.write(payload)
                fh.flush()
                os.fsync(fh.fileno())
            if os.path.exists(self.path):
                self._keep_previous()
            os.replace(tmp, self.path)
        except OSError:
            for p in (tmp, tmp + ".prev"):
                try:
                    os.unlink(p)
                except FileNotFoundError:
                    pass
            raise
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

    def _keep_previous(self) -> None:
        """``<path>`` becomes ``<path>.prev`` too (a hard link: ``<path>`` stays in place)."""
        link = self._tmp() + ".prev"
        try:
            os.unlink(link)
        except FileNotFoundError:
            pass
        try:
            os.link(self.path, link)
        except OSError:  # a file system without hard links: copy
            with open(self.path, "rb") as src, open(link, "wb") as dst:
                dst.write(src.read())
                dst.flush()
                os.fsync(dst.fileno())
        os.replace(link, self.prev)  # an OSError here: save() removes the link
