"""RFM clients: the client library and the programs built on it.

``from clients import connect`` opens a connection to the RFM server (:mod:`clients.client`);
:meth:`RfmClient.listener` makes its local mirror (:mod:`clients.mirror`). Both answer the one
lookup interface, :class:`FrameLookup` (:mod:`clients.lookup`).
"""

from clients.client import DEFAULT_ENDPOINT, RfmClient, connect
from clients.lookup import FrameLookup, MirrorFirst, TransformResult
from clients.mirror import TreeListener

__all__ = ["connect", "RfmClient", "TreeListener", "FrameLookup", "MirrorFirst", "TransformResult",
           "DEFAULT_ENDPOINT"]
