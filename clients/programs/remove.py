"""``rfm remove NAME [NAME ...]``: remove frames, each the way its kind of owner allows.

    rfm remove lidar                       # a static frame (rfm static): an operator's request
    rfm remove --client-id leo leo/cam     # a frame of client 'leo', as 'leo' (its owner)

For each NAME the program reads the server's listing and then:

- a frame this client owns (``--client-id`` is its owner): the owner's remove (op ``remove`` on
  ``P/define/<client id>``). A live owner holds its client id: run this as that id once the
  owner has stopped, or have the owner remove it (a stale frame of an owner gone for good:
  ``rfm admin remove-stale NAME``);
- a static frame (``rfm static``, owned by the server): an operator's ``remove_static`` on
  ``P/admin/<client id>`` (with an access policy only a role with the ``admin`` action);
- anything else is refused here with one line: a frame of another owner ("not yours", naming
  the owner), one of the server configuration's frames ("not static"), an unknown name (with
  the closest names), an unsafe name.

A frame with frames below it is refused by the server (remove those first). Exit codes are
those of :mod:`clients.programs._run`: 0 every frame removed, 2 one was refused (one line each,
the others still removed), 3 no server answered within ``--wait`` (naming the endpoint tried).
"""

from __future__ import annotations

import argparse
import sys
import threading
from types import SimpleNamespace
from typing import Any

from clients.mirror import closest_frames
from clients.programs._run import (EXIT_USAGE, add_connection_args, connect_program, one_line_errors, plain,
                                   program_parser, refused_each, run_program)
from rfm_server.frames import errors


def build_parser() -> argparse.ArgumentParser:
    p = program_parser(
        "rfm remove",
        description="Remove frames: the owner's own frames (run as the owner: --client-id), and static frames "
                    "(rfm static) as an operator (the 'admin' action where the server has an access policy).")
    p.add_argument("names", nargs="+", metavar="NAME", help="the frames to remove")
    add_connection_args(p, wait_s=10.0, client_id="remove-<pid>")
    return one_line_errors(p)


def refusal(name: str, fd: dict[str, Any] | None, names: list[str], client_id: str, prefix: str) -> str | None:
    """Why ``name`` cannot be removed by ``client_id`` (one line), or None when it can."""
    from rfm_server.protocol.handlers import is_static

    if fd is None:
        close = closest_frames(name, names)
        hint = f"; did you mean {', '.join(close)}?" if close else f" ({len(names)} frames known)"
        return f"unknown frame {name!r}{hint}"
    owner = fd.get("owner")
    if owner == client_id:
        return None
    if owner is None:
        if is_static(SimpleNamespace(owner=None, metadata=fd.get("metadata") or {})):
            return None
        return (f"frame {name!r} is not static: it is one of the server configuration's frames (its --network file); "
                "only frames made with rfm static are removed this way")
    return (f"frame {name!r} is not yours: it is owned by {owner!r} (you are {client_id!r}); its owner removes it "
            f"(rfm remove --client-id {owner} {name}, once that client has stopped), or, if {owner!r} is gone for good, "
            f"an operator: rfm admin remove-stale {name}")


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    from rfm_server.frames.names import validate_frame_name

    for name in args.names:  # unsafe names: refused before connecting
        try:
            validate_frame_name(name)
        except errors.InvalidNameError as exc:
            raise errors.InvalidNameError(f"NAME {name!r}: {plain(str(exc))}", "NAME") from None
    with connect_program(args, "remove", stop) as client:
        def remove_one(name: str) -> bool:
            by_name = {fd["name"]: fd for fd in client.frames()["frames"]}
            why = refusal(name, by_name.get(name), list(by_name), client.client_id, client.prefix)
            if why is not None:
                print(f"rfm remove: {why}", file=sys.stderr)
                return False
            if by_name[name].get("owner") == client.client_id:
                client.remove(name)
                print(f"removed {name} (owner {client.client_id})")
            else:
                client.remove_static(name)
                print(f"removed static frame {name}")
            return True

        failed = refused_each("remove", args.names, remove_one)
    return EXIT_USAGE if failed else 0


def main(argv: list[str] | None = None) -> int:
    return run_program("remove", run, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
