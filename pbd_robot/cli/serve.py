"""``pbd-robot serve``: the operator's station (a local web service and page)."""

from __future__ import annotations

import sys


def register(commands, groups) -> None:
    p = commands.add_parser("serve", help="the operator's station: a local web page for teach, check, rehearse and "
                                          "replay (prints its address with a fresh token)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this computer only)")
    p.add_argument("--port", type=int, default=8765, help="port (default 8765; 0: any free port, printed)")
    p.add_argument("--data", default="pbd_station", help="folder of the station's database and files "
                                                         "(default ./pbd_station)")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow a --host other than loopback (other computers can then reach the token prompt; "
                        "the token stays required)")
    p.add_argument("--cell", default="default", help="the cell whose calibration files the station uses "
                                                     "(default: 'default', made from the shipped files)")
    p.set_defaults(run=_serve)
    register_bench(groups)


def _serve(args) -> int:
    from ..errors import InputError
    from ..station import EXTRA_HINT, missing_dependencies
    missing = missing_dependencies()
    if missing:
        raise InputError(f"{EXTRA_HINT} (missing: {', '.join(missing)})")
    from ..station.server import check_bind, serve
    check_bind(args.host, args.allow_remote)
    if not (0 <= args.port < 65536):
        raise InputError(f"--port must be within 0..65535 (0: any free port), got {args.port}")
    return serve(args.host, args.port, args.data, cell=args.cell, allow_remote=args.allow_remote,
                 out=sys.stdout)


def register_bench(groups) -> None:
    p = groups["bench"].add_parser("station", help="the station through a real pbd-robot serve: live view frame "
                                                   "rate and latency in a headless Chromium, Stop timings")
    p.add_argument("--live-s", type=float, default=20.0, help="seconds of live view to measure (default 20)")
    p.add_argument("--stops", type=int, default=10, help="Stop trials per robot (default 10)")
    p.add_argument("--standin", action="store_true", help="also through the UR controller stand-in: Stop, the "
                                                          "keep-alive dead-man, the page killed mid-replay")
    p.add_argument("--supersample", type=int, choices=(1, 2), default=2,
                   help="the synthetic rig's rendering for the live view: 2 (default, as teach) or 1 (4x cheaper)")
    p.add_argument("--newest-pair", action="store_true",
                   help="the tracker takes the newest of the pairs the rig renders, at most 2 ahead of it, as from "
                        "cameras (default: every pair tracked and recorded, as teach --source sim and the station)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", dest="output", help="JSON file (default bench_results/station.json)")
    p.set_defaults(run=_bench)


def _bench(args) -> int:
    from ..errors import InputError
    from ..station import EXTRA_HINT, missing_dependencies
    if missing_dependencies():
        raise InputError(EXTRA_HINT)
    from ..bench.station import run
    run(args.live_s, args.stops, args.standin, args.output, args.seed, args.supersample, not args.newest_pair)
    return 0
