"""Running the stand-in: :func:`serve` in the foreground (signals), and as a subprocess for
tests and benchmarks (:class:`ControllerProcess`, free-port helpers)."""

from __future__ import annotations

import json
import signal
import socket
import sys
import threading
import time
from typing import Callable

from ...errors import InputError
from .codes import PORTS, TEST_CONTROL_PORT
from .controller import URController
from .servers import check_loopback


def serve(robot: str = "ur5e", host: str = "127.0.0.1", unlock_delay_s: float = 5.0,
          on_ready: Callable[[URController], None] | None = None, T_flange_tcp=None) -> int:
    """Run the stand-in in the foreground until SIGINT/SIGTERM (or ``shutdown`` on the test
    channel); every port is closed before returning. SIGUSR1 injects a protective stop.
    ``T_flange_tcp`` (4, 4): its active TCP (default: the robot description's)."""
    ctl = URController(robot=robot, host=host, unlock_delay_s=unlock_delay_s, T_flange_tcp=T_flange_tcp)
    old = {}

    def _term(signum, frame):
        ctl.request_stop()

    def _pstop(signum, frame):
        threading.Thread(target=ctl.protective_stop, args=("SIGUSR1",), daemon=True).start()

    for sig, fn in ((signal.SIGINT, _term), (signal.SIGTERM, _term), (signal.SIGUSR1, _pstop)):
        old[sig] = signal.signal(sig, fn)
    try:
        ctl.start()
        if on_ready:
            on_ready(ctl)
        ctl.wait()
    finally:
        ctl.stop()
        for sig, fn in old.items():
            signal.signal(sig, fn)
        ctl.log("stopped; ports closed")
    return 0


# --- running the stand-in as a subprocess (tests, benchmarks) ----------------------------

def ports_free(host: str, ports=PORTS) -> list[int]:
    """Ports of ``ports`` that something still listens on at ``host`` (empty: all free)."""
    busy = []
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            busy.append(port)
        finally:
            s.close()
    return busy


def free_loopback_host(first: int = 100, count: int = 100, start: int | None = None) -> str:
    """A loopback address 127.0.0.N (first <= N < first + count) on which every stand-in port is
    free, probing from ``start`` (default: spread by process id) so that stand-ins of
    test runs going on at the same time do not collide."""
    import os
    k0 = (os.getpid() if start is None else start) % count
    for i in range(count):
        host = f"127.0.0.{first + (k0 + i) % count}"
        if not ports_free(host):
            return host
    raise InputError(f"no loopback address 127.0.0.{first}..{first + count - 1} has the stand-in ports free")


def send_test_control(host: str, command: str, timeout_s: float = 2.0) -> str:
    """Send one line to the stand-in's test-control channel; its one-line reply."""
    with socket.create_connection((host, TEST_CONTROL_PORT), timeout=timeout_s) as s:
        s.sendall((command + "\n").encode())
        return s.makefile("rb").readline().decode().strip()


class ControllerProcess:
    """The stand-in in its own process (``python -m pbd_robot sim-controller``), as a context
    manager: waits until every port accepts, and on exit stops it (SIGINT, then SIGKILL after
    ``stop_timeout_s``) and waits until its ports are free. The ur_rtde constructors hold the
    GIL, so the stand-in must never run in a thread of the client's process."""

    def __init__(self, robot: str = "ur5e", host: str = "127.0.0.1", unlock_delay_s: float = 0.5,
                 start_timeout_s: float = 30.0, stop_timeout_s: float = 5.0, log_path=None, tcp: str | None = None):
        self.robot, self.host = robot, check_loopback(host)
        self.tcp = tcp                      # its active TCP, "x,y,z,rx,ry,rz" [m, rad] (None: the description's)
        self.unlock_delay_s = unlock_delay_s
        self.start_timeout_s, self.stop_timeout_s = start_timeout_s, stop_timeout_s
        self.log_path = log_path
        self.proc = None
        self._log_file = None

    def start(self) -> "ControllerProcess":
        import subprocess
        busy = ports_free(self.host)
        if busy:
            raise InputError(f"{self.host}: ports {busy} are in use; is another controller stand-in running?")
        cmd = [sys.executable, "-m", "pbd_robot", "sim-controller", "--robot", self.robot, "--host", self.host,
               "--unlock-delay-s", str(self.unlock_delay_s)] + (["--tcp", self.tcp] if self.tcp else [])
        self._log_file = open(self.log_path, "w") if self.log_path else subprocess.DEVNULL
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=self._log_file,
                                     stderr=subprocess.STDOUT)
        deadline = time.monotonic() + self.start_timeout_s
        waiting = list(PORTS)
        while waiting:
            if self.proc.poll() is not None:
                raise RuntimeError(f"controller stand-in exited with code {self.proc.returncode} while starting"
                                   + (f" (log: {self.log_path})" if self.log_path else ""))
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"controller stand-in did not open ports {waiting} within {self.start_timeout_s:g} s")
            try:
                socket.create_connection((self.host, waiting[0]), timeout=0.2).close()
                waiting.pop(0)
            except OSError:
                time.sleep(0.05)
        return self

    def control(self, command: str) -> str:
        return send_test_control(self.host, command)

    def state(self) -> dict:
        return json.loads(self.control("state"))

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL (a crashed controller): nothing is closed cleanly."""
        if self.running:
            self.proc.kill()
            self.proc.wait(timeout=5.0)

    def stop(self) -> int | None:
        """Stop the process (idempotent); its exit code (None if it never started)."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=self.stop_timeout_s)
            except Exception:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        if self._log_file not in (None,) and hasattr(self._log_file, "close"):
            self._log_file.close()
            self._log_file = None
        deadline = time.monotonic() + 5.0
        while ports_free(self.host) and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.proc.returncode

    def __enter__(self) -> "ControllerProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
