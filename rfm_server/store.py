"""The snapshot on disk: the file store of :class:`~rfm_server.protocol.handlers.FrameService`.

A snapshot is one msgpack map (``FrameService.snapshot_data``) written atomically: a temporary
file in the same folder, fsync, rename over the old snapshot, fsync of the folder. A crash leaves
the old snapshot or the new one, never a mixture.
"""

from __future__ import annotations

import os
from typing import Any

from rfm_server.frames import errors
from rfm_server.frames.tree import FrameTree
from rfm_server.protocol import codec
from rfm_server.protocol.handlers import tree_from_snapshot

__all__ = ["FileStore"]


class FileStore:
    """Snapshots in the file ``path``.

    Parameters
    ----------
    path : str or os.PathLike
        The snapshot file; its folder must exist.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)

    @property
    def where(self) -> str:
        """The snapshot's path (for messages and the status reply)."""
        return self.path

    def exists(self) -> bool:
        """True if a snapshot file is there."""
        return os.path.exists(self.path)

    def load(self) -> tuple[FrameTree, dict[str, Any]]:
        """The tree of the snapshot on disk and the snapshot map.

        Raises
        ------
        OSError
            The file cannot be read.
        FrameError
            Its content is not a snapshot (``InvalidMessageError``) or its frames cannot be
            rebuilt.
        """
        with open(self.path, "rb") as fh:
            data = codec.unpack(fh.read())
        if not isinstance(data, dict):
            raise errors.InvalidMessageError(f"{self.path}: not a snapshot map", "<snapshot>")
        return tree_from_snapshot(data), data

    def save(self, data: dict[str, Any]) -> None:
        """Write the snapshot map ``data`` atomically (see the module docstring).

        Raises
        ------
        OSError
            The file or its folder could not be written; the previous snapshot is intact.
        """
        payload = codec.encode(data)
        folder = os.path.dirname(os.path.abspath(self.path))
        tmp = os.path.join(folder, f".{os.path.basename(self.path)}.tmp-{os.getpid()}")
        try:
            with open(tmp, "wb") as fh:
                fh.write(payload)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
        except OSError:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
