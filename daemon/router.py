"""``slopemap router``: zenoh's own router, run from the pip build, for many sites and operators.

Many sites report to one office: each site daemon connects *out* to a router (client or peer mode,
``zenoh.connect = ["tcp/office.example:7447"]``), and operators connect to the same router. The
router is zenoh's, not a relay of ours: this command only opens a zenoh session in ``router`` mode
with the given listen endpoints (and an optional zenoh JSON5 config file applied first: TLS,
``transport/auth``, ``access_control``), then waits for SIGTERM/SIGINT. Routing, the results' caches
(kept by the daemons' advanced publishers) and access control are all zenoh's. ``zenohd`` (not on PyPI)
does the same job where it is installed; this command exists so that a pip install is enough.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Iterable
from pathlib import Path

from slopemap.core.errors import SlopemapError

from .stopping import stop_on

DEFAULT_LISTEN = ("tcp/127.0.0.1:7447",)


class RouterError(SlopemapError):
    """The router could not start; the message names the endpoint or the config file."""


def router_config(listen: Iterable[str], *, config_file: Path | None = None, connect: Iterable[str] = ()):
    """A ``zenoh.Config`` for a router: `config_file` first, then mode, endpoints and scouting off
    written over it (a router found by multicast would let anyone on the LAN join unasked)."""
    import zenoh

    try:
        conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
        conf.insert_json5("mode", '"router"')
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        conf.insert_json5("scouting/multicast/enabled", "false")
    except zenoh.ZError as e:
        where = f" (from {config_file})" if config_file else ""
        raise RouterError(f"zenoh router configuration refused{where}: {e}") from e
    return conf


def open_router(listen: Iterable[str], *, config_file: Path | None = None, connect: Iterable[str] = ()):
    """Open the router's zenoh session; raises `RouterError` (e.g. the port is taken)."""
    import zenoh

    listen = tuple(listen)
    if config_file is not None and not Path(config_file).is_file():
        raise RouterError(f"router config file {config_file} is not a readable file")
    conf = router_config(listen, config_file=config_file, connect=connect)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        raise RouterError(f"cannot open a zenoh router on {', '.join(listen) or '(no endpoint)'}: {e}") from e


def run_router(listen: Iterable[str], *, config_file: Path | None = None, connect: Iterable[str] = (),
               stop: threading.Event | None = None, out=None) -> int:
    """Serve until `stop` is set (SIGTERM/SIGINT in `router_command`); prints one ready line."""
    out = out or sys.stdout
    stop = stop or threading.Event()
    listen = tuple(listen)
    session = open_router(listen, config_file=config_file, connect=connect)
    try:
        zid = str(session.info.zid())
        print(f"router {zid} listening on {', '.join(listen)}", file=out, flush=True)
        stop.wait()
    finally:
        session.close()
    print("router stopped", file=out, flush=True)
    return 0


def router_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = p or argparse.ArgumentParser(prog="slopemap router")
    p.description = ("Run zenoh's router (a router-mode session of the pip build) that site daemons and "
                     "operators connect to. Runs until SIGTERM/SIGINT.")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on; repeatable (default {DEFAULT_LISTEN[0]}); "
                        "use tls/ with certificates from --config beyond loopback")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", default=[],
                   help="another router to connect to (a chain of routers); repeatable")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="zenoh JSON5 config applied first (TLS, transport/auth, access_control)")
    return p


def router_command(args: argparse.Namespace) -> int:
    """`slopemap router` from arguments a `router_parser` parsed."""
    stop = threading.Event()
    try:
        with stop_on(stop, signal.SIGTERM, signal.SIGINT):
            return run_router(args.listen or DEFAULT_LISTEN, config_file=args.config, connect=args.connect, stop=stop)
    except RouterError as e:
        print(e, file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    return router_command(router_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
