"""A Zenoh router process for fleets too large for a full mesh of peers (``blf-fleet run``).

    python -m blf_companion.tools.router --listen tcp/127.0.0.1:7447 [--zenoh-config FILE]

Every companion connects to it in client mode.  Runs until SIGINT/SIGTERM, then exits 0.
"""
from __future__ import annotations

import argparse
import logging
import signal
import threading

import zenoh

from ..bus import BusConfig, build_zenoh_config

log = logging.getLogger("blf_companion.tools.router")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m blf_companion.tools.router", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE",
                        help="zenoh JSON5 config (TLS, authentication, access control), passed through")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    config = BusConfig(listen=args.listen, mode="router", zenoh_config_file=args.zenoh_config)
    with zenoh.open(build_zenoh_config(config)):
        log.info("zenoh router listening on %s", ", ".join(args.listen))
        stop.wait()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
