"""A real headless Chromium (Debian's chromium + chromium-driver, through Selenium) and a
real ``pbd-robot serve`` process: what the station's browser tests and ``pbd-robot bench
station`` drive the page with. Chromium runs with a fresh profile and without its own
network services (no sync, no component updates, no background networking)."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
PKG_ROOT = str(Path(__file__).resolve().parents[2])      # the folder holding pbd_robot/


def browser_missing() -> str:
    """Why the browser cannot run here ('' when it can)."""
    import importlib.util
    if importlib.util.find_spec("selenium") is None:
        return "selenium is not installed (pip install '.[test]')"
    if not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)):
        return "chromium and chromium-driver are not installed (apt-get install -y chromium chromium-driver)"
    return ""


class Served:
    """``python3 -m pbd_robot serve --port 0`` in its own process; ``url`` is the printed address."""

    def __init__(self, data: Path, extra=()):
        env = dict(os.environ, PYTHONPATH=PKG_ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
                   PYTHONUNBUFFERED="1")
        self.log = open(data.parent / f"serve-{data.name}.log", "w+")
        self.proc = subprocess.Popen([sys.executable, "-m", "pbd_robot", "serve", "--port", "0", "--data", str(data),
                                      *extra], stdout=subprocess.PIPE, stderr=self.log, text=True, env=env)
        self.url = None
        self.lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            self.lines.append(line)
            m = re.search(r"open (http://\S+)", line)
            if m:
                self.url = m.group(1)
                break
        if self.url is None:
            self.stop()
            self.log.seek(0)
            raise AssertionError(f"pbd-robot serve did not print its address: {self.lines} {self.log.read()}")
        self.base = self.url.split("/?")[0]
        self.token = self.url.split("token=")[1]

    def api(self, method: str, path: str, body=None, timeout: float = 120.0):
        """One JSON API call as a script makes it (bearer token); the decoded answer."""
        import json
        import urllib.request
        req = urllib.request.Request(self.base + path, method=method,
                                     data=None if body is None else json.dumps(body).encode(),
                                     headers={"Authorization": f"Bearer {self.token}", "Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return json.load(r)

    def stop(self, sig=signal.SIGINT, timeout=20) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode


def chromium(width=1500, height=1100):
    """A fresh headless Chromium (own profile, no network services of its own)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    profile = tempfile.mkdtemp(prefix="pbd-chromium-")
    for a in ("--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
              "--disable-component-update", "--disable-sync", f"--user-data-dir={profile}",
              f"--window-size={width},{height}", "--enable-unsafe-swiftshader", "--use-angle=swiftshader"):
        opts.add_argument(a)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.profile_dir = profile
    return driver


def wait_for(fn, timeout_s=120.0, what="condition", every_s=0.1, diag=None):
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        last = fn()
        if last:
            return last
        time.sleep(every_s)
    extra = f"; {diag()}" if diag is not None else ""
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what} (last: {last!r}){extra}")


def children(pid: int) -> list[int]:
    """Process ids of ``pid``'s children (of any of its threads)."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def browser_pid(driver) -> int:
    """The Chromium process the driver started (to kill it as a crash would)."""
    kids = [k for k in children(driver.service.process.pid) if "chrom" in Path(f"/proc/{k}/comm").read_text()]
    if len(kids) != 1:
        raise RuntimeError(f"expected one browser process under chromedriver, found {kids}")
    return kids[0]
