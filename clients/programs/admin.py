"""``rfm admin``: an operator's requests to the RFM server, and what an identity may do.

    rfm admin access                                 # this identity's role and actions
    rfm admin remove-stale NAME [NAME ...]           # remove stale frames whatever their owner

``remove-stale`` goes to ``P/admin/<client id>`` (:meth:`clients.client.RfmClient.remove_stale`):
with an access policy only an operator may send it; a frame that is not stale is refused. The
client id is ``--client-id``, else the identity ``--zenoh-config`` authenticates with (usrpwd
user or client certificate's common name), else ``admin-<pid>``. Exit codes are those of
:mod:`clients.programs._run` (an access refusal is one line and exit 2; a name refused, e.g.
not stale, is one line each and exit 2 at the end).
"""

from __future__ import annotations

import argparse
import sys
import threading

from clients.programs._run import (HelpFormatter, add_connection_args, connect_program, program_parser, refused_each,
                                   run_program)


def build_parser() -> argparse.ArgumentParser:
    p = program_parser("rfm admin", "Operator requests to the RFM server.")
    add_connection_args(p, wait_s=10.0, client_id="admin-<pid>")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("access", help="print this identity's role and the actions it may take",
                   formatter_class=HelpFormatter)
    rs = sub.add_parser("remove-stale", help="remove stale frames (and the stale frames below them), whatever their owner",
                        formatter_class=HelpFormatter)
    rs.add_argument("names", nargs="+", metavar="NAME", help="a stale frame to remove")
    return p


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    with connect_program(args, "admin", stop) as client:
        if args.command == "access":
            a = client.access
            if a is None:
                print(f"identity {client.client_id}: the server did not say (no access answer)")
            elif not a["enforced"]:
                print(f"identity {client.client_id}: no access policy on the server (every identity may do everything)")
            else:
                print(f"identity {client.client_id}: role {a['role'] or '(none)'}, "
                      f"actions {', '.join(a['actions']) or '(none)'}")
            return 0

        def remove_stale(name: str) -> None:
            print(f"removed {client.remove_stale(name)['name']} (and the stale frames below it)")

        return 2 if refused_each("admin", args.names, remove_stale) else 0


def main(argv: list[str] | None = None) -> int:
    return run_program("admin", run, build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
