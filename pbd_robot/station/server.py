"""Running the station: bind, print the address with a fresh token, serve until Ctrl-C
(which stops any motion first, then the recording, then the server)."""

from __future__ import annotations

import contextlib
import ipaddress
import signal
import socket
import sys

from ..errors import InputError


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(host: str, allow_remote: bool) -> None:
    """Refuse a non-loopback address unless ``allow_remote``."""
    if not is_loopback(host) and not allow_remote:
        raise InputError(f"--host {host} would let other computers reach the station, which moves a robot; "
                         f"pass --allow-remote to mean it (the token stays required)")


def bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host.strip("[]"), port))
    except OSError as e:
        sock.close()
        raise InputError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
    sock.listen(64)
    sock.set_inheritable(True)
    return sock


def serve(host: str, port: int, data: str, *, cell: str = "default", allow_remote: bool = False,
          token: str | None = None, out=sys.stdout) -> int:
    import uvicorn

    from .app import create_app
    from .auth import login_url, new_token
    from .service import Station
    from .storage import Store

    check_bind(host, allow_remote)
    store = Store(data)
    rec = store.recovered
    station = Station(store, cell=cell)
    token = token or new_token()
    app = create_app(station, token, allow_remote=allow_remote)
    sock = bind(host, port)
    port = sock.getsockname()[1]
    shown = f"[{host.strip('[]')}]" if ":" in host.strip("[]") else host
    if rec["recordings"] or rec["runs"]:
        print(f"recovered after an unclean stop: {len(rec['recordings'])} recording(s) marked interrupted "
              f"({', '.join(str(r['samples']) + ' samples' for r in rec['recordings'])}), "
              f"{len(rec['runs'])} replay(s) marked interrupted", file=out)
    print(f"pbd-robot station: data in {store.root} (schema version {store.schema_version()})", file=out)
    print(f"open {login_url(f'http://{shown}:{port}', token)}", file=out)
    print("Ctrl-C stops the station (and any motion first)", file=out, flush=True)

    class Server(uvicorn.Server):
        def handle_exit(self, sig, frame):
            station.stop("the station is shutting down (Ctrl-C)")     # motion first
            super().handle_exit(sig, frame)

        @contextlib.contextmanager
        def capture_signals(self):
            # Ctrl-C / SIGTERM end the server cleanly, without re-raising the signal afterwards
            saved = {s: signal.signal(s, self.handle_exit) for s in (signal.SIGINT, signal.SIGTERM)}
            try:
                yield
            finally:
                for s, h in saved.items():
                    signal.signal(s, h)

    station.warm_up()               # render processes and tracker now, not at the first recording
    config = uvicorn.Config(app, log_level="warning", ws="auto", timeout_graceful_shutdown=3, lifespan="on")
    server = Server(config)
    try:
        server.run(sockets=[sock])
    finally:
        station.close()
        store.close()
    print("pbd-robot station stopped", file=out, flush=True)
    return 0
