"""The snapshot on disk: the file store of :class:`~rfm_server.protocol.handlers.FrameService`.

File format (version 2). One header line, then the body::

    RFMSNAP 2 sha256=<64 hex digits of the body> bytes=<body length>\\n
    <body: one msgpack map, FrameService.snapshot_data()>

A file without the header whose first byte opens a msgpack map is a version-1 snapshot (written
before the header existed): it is loaded, with a log line saying it has no checksum, and the
next save writes version 2.

Journal. Between two snapshots every acknowledged change is one record appended to
``<file>.journal`` (and fsynced) before the reply: the frames the change touched, as they are
after it, with a sequence number; so an acknowledgement costs in proportion to the change, not
to the whole state. Each record is framed as ``b"RJ"``, its length (uint32 LE), the CRC-32 of
its body (uint32 LE), then the msgpack body. When the journal has grown past the snapshot's
size (at least :data:`MIN_COMPACT_BYTES`), the next periodic write is a full snapshot
(compaction) that records the last sequence number it includes (``journal_seq``), and the
journal is emptied. At load the records after the snapshot's ``journal_seq`` are replayed in
order; a record cut short at the very end (a crash during its append: it was never
acknowledged) is dropped and the file truncated to the last whole record; any other damage, or
a record that does not follow the snapshot, is a :class:`SnapshotError`.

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
import struct
import zlib
from typing import Any

from rfm_server.frames import errors
from rfm_server.frames.tree import FrameTree
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import apply_journal_record, tree_from_snapshot

__all__ = ["FileStore", "SnapshotError", "FORMAT_VERSION", "MIN_COMPACT_BYTES", "encode_snapshot",
           "decode_snapshot", "encode_record", "read_journal"]

#: the journal is compacted once it is larger than the snapshot and than this many bytes
MIN_COMPACT_BYTES = 1 << 20
_REC = struct.Struct("<2sII")  # magic, body length, CRC-32 of the body


def encode_record(rec: dict[str, Any]) -> bytes:
    """The framed bytes of one journal record."""
    body = codec.encode(rec)
    return _REC.pack(b"RJ", len(body), zlib.crc32(body)) + body


def read_journal(raw: bytes, where: str = "<journal>") -> tuple[list[dict[str, Any]], int]:
    """The records of a journal's bytes and the length of its whole records (a record cut
    short at the end is left out: ``length < len(raw)`` then).

    Raises
    ------
    SnapshotError
        A damaged record that is not the last one, or a record that is not a map with ``seq``
        and ``frames``.
    """
    out: list[dict[str, Any]] = []
    pos = 0
    while pos < len(raw):
        if len(raw) - pos < _REC.size:
            break  # a header cut short: the last append did not finish
        magic, size, crc = _REC.unpack_from(raw, pos)
        body = raw[pos + _REC.size: pos + _REC.size + size]
        if magic != b"RJ":
            raise SnapshotError(f"{where}: damaged journal record {len(out) + 1} at byte {pos} (bad frame)")
        if len(body) < size:
            break  # cut short at the end
        if zlib.crc32(body) != crc:
            if pos + _REC.size + size == len(raw):
                break  # the last record, torn while written
            raise SnapshotError(f"{where}: journal record {len(out) + 1} at byte {pos} fails its checksum")
        try:
            rec = codec.unpack(body)
        except errors.FrameError as exc:
            raise SnapshotError(f"{where}: journal record {len(out) + 1} is not msgpack: {exc.message}") from None
        if not (isinstance(rec, dict) and isinstance(rec.get("seq"), int) and isinstance(rec.get("frames"), dict)):
            raise SnapshotError(f"{where}: journal record {len(out) + 1} is not a record (seq, frames)")
        out.append(rec)
        pos += _REC.size + size
    return out, pos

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
        self.journal = self.path + ".journal"
        #: the format version of the snapshot loaded (1: no checksum), None before a load
        self.loaded_version: int | None = None
        #: journal records replayed at the last load, and whether a torn last record was dropped
        self.replayed = 0
        self.torn_record_dropped = False
        self.journal_bytes = os.path.getsize(self.journal) if os.path.exists(self.journal) else 0
        self.snapshot_bytes = os.path.getsize(self.path) if os.path.exists(self.path) else 0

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
        self._replay(tree, data)
        return tree, data

    def _replay(self, tree: FrameTree, data: dict[str, Any]) -> None:
        """Apply the journal records after the snapshot's ``journal_seq`` to ``tree`` and
        ``data`` (its ``journal_seq`` and ``stale_since`` move with them)."""
        self.replayed, self.torn_record_dropped = 0, False
        if not os.path.exists(self.journal):
            self.journal_bytes = 0
            return
        with open(self.journal, "rb") as fh:
            raw = fh.read()
        records, whole = read_journal(raw, self.journal)
        base = data.get("journal_seq", 0)
        if not isinstance(base, int):
            raise SnapshotError(f"{self.path}: journal_seq is {base!r}, not an integer")
        seq = base
        for rec in records:
            if rec["seq"] <= base:
                continue  # already in the snapshot (compaction stopped before emptying the journal)
            if rec["seq"] != seq + 1:
                raise SnapshotError(
                    f"{self.journal}: record {rec['seq']} does not follow the snapshot {self.path} (journal_seq "
                    f"{seq}); if {self.path} was replaced by hand, move the journal away (mv {self.journal} "
                    f"{self.journal}.old) to start from the snapshot alone")
            try:
                apply_journal_record(tree, rec)
            except (errors.FrameError, KeyError, TypeError, ValueError, AttributeError) as exc:
                raise SnapshotError(f"{self.journal}: record {rec['seq']} cannot be replayed: {exc}") from None
            since = rec.get("stale_since")
            if isinstance(since, dict):  # the stale times of the frames in the record
                merged = data.setdefault("stale_since", {})
                for n, t in since.items():
                    if t is None:
                        merged.pop(n, None)
                    else:
                        merged[n] = t
            seq = rec["seq"]
            self.replayed += 1
        data["journal_seq"] = seq
        data["stale_since"] = {n: t for n, t in data.get("stale_since", {}).items() if n in tree}
        if whole < len(raw):  # a torn last record (never acknowledged): cut it off before appending
            os.truncate(self.journal, whole)
            self.torn_record_dropped = True
        self.journal_bytes = whole

    def append(self, rec: dict[str, Any]) -> None:
        """Append one journal record and fsync it (durable on return).

        Raises
        ------
        OSError
            It could not be written; the journal is cut back to what it was.
        """
        payload = encode_record(rec)
        created = not os.path.exists(self.journal)
        fd = os.open(self.journal, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            try:
                view = memoryview(payload)
                while view:  # a short write is retried: a full disk then raises its own error
                    view = view[os.write(fd, view):]
                os.fsync(fd)
            except OSError:
                os.ftruncate(fd, self.journal_bytes)  # no partial record stays behind
                raise
        finally:
            os.close(fd)
        self.journal_bytes += len(payload)
        if created:
            self._fsync_folder()

    def compaction_due(self) -> bool:
        """True once the journal is larger than the snapshot and :data:`MIN_COMPACT_BYTES`."""
        return self.journal_bytes > max(MIN_COMPACT_BYTES, self.snapshot_bytes)

    def _fsync_folder(self) -> None:
        dfd = os.open(os.path.dirname(os.path.abspath(self.path)), os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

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
                f"{data.get('saved_at')}): to start from it run 'mv {self.prev} {self.path}' and move "
                f"{self.journal} away if it is there (the changes after it are lost)")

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
        self._fsync_folder()
        self.snapshot_bytes = len(payload)
        # the snapshot holds every record up to its journal_seq: the journal starts again
        # (if emptying fails, those records are skipped at load by their seq)
        if self.journal_bytes or os.path.exists(self.journal):
            try:
                os.truncate(self.journal, 0)
                self.journal_bytes = 0
            except FileNotFoundError:
                self.journal_bytes = 0
            except OSError:
                pass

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
