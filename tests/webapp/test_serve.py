"""``hvslab serve``: loopback by default, a warning for all interfaces, the URL, a clean stop."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


class Served:
    def __init__(self, *args: str):
        self.proc = subprocess.Popen([sys.executable, "-m", "hvslab", "serve", "--port", "0", *args], cwd=ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.out: list[str] = []
        self.err: list[str] = []
        for stream, sink in ((self.proc.stdout, self.out), (self.proc.stderr, self.err)):
            threading.Thread(target=lambda s=stream, k=sink: k.extend(iter(s.readline, "")), daemon=True).start()

    def url(self, timeout: float = 60.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.out):
                m = re.search(r"ready: (http://\S+)", line)
                if m:
                    return m.group(1)
            if self.proc.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"no URL printed; stdout={self.out} stderr={self.err}")

    def stop(self, sig=signal.SIGINT) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                return self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
                raise
        return self.proc.returncode


def listen_addresses(port: int) -> set[str]:
    """Local IPv4 addresses listening on ``port`` (from /proc/net/tcp)."""
    found = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if int(p, 16) == port and state == "0A":
            found.add(".".join(str(int(addr[i:i + 2], 16)) for i in (6, 4, 2, 0)))
    return found


@pytest.fixture
def served():
    started: list[Served] = []

    def start(*args: str) -> Served:
        s = Served(*args)
        started.append(s)
        return s

    yield start
    for s in started:
        if s.proc.poll() is None:
            s.proc.kill()
            s.proc.wait(5)


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net/tcp")
def test_serve_binds_loopback_prints_the_url_and_stops_cleanly(served, tmp_path):
    s = served("--records", str(tmp_path / "runs"))
    url = s.url()
    port = int(url.rsplit(":", 1)[1])
    assert url.startswith("http://127.0.0.1:")
    assert listen_addresses(port) == {"127.0.0.1"}
    with urllib.request.urlopen(url, timeout=10) as r:
        assert r.status == 200
    assert s.stop(signal.SIGINT) == 0
    assert any("stopped" in line for line in s.out)
    assert any(f"records are saved to {tmp_path / 'runs'}/" in line for line in s.out)
    assert not any("Traceback" in line for line in s.err)


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net/tcp")
def test_serve_on_all_interfaces_warns(served):
    s = served("--host", "0.0.0.0")
    url = s.url()
    port = int(url.split("/?")[0].rsplit(":", 1)[1])
    assert listen_addresses(port) == {"0.0.0.0"}
    assert any("warning" in line and "all network interfaces" in line for line in s.err)
    base, _, token = url.partition("/?token=")
    assert len(token) >= 20, "the printed URL carries the access token"
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(base + "/", timeout=10)
    assert refused.value.code == 403
    with urllib.request.urlopen(url, timeout=10) as r:
        assert r.status == 200
    assert s.stop(signal.SIGTERM) == 0


def test_a_records_path_that_is_a_file_is_a_usage_error(tmp_path):
    (tmp_path / "f").write_text("x")
    r = subprocess.run([sys.executable, "-m", "hvslab", "serve", "--records", str(tmp_path / "f")], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a folder" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.skipif(not Path("/proc/self").exists(), reason="needs Linux /proc, where nothing can be created")
def test_a_records_folder_that_cannot_be_written_is_a_usage_error():
    r = subprocess.run([sys.executable, "-m", "hvslab", "serve", "--records", "/proc/hvslab-records"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot write there" in r.stderr and "Traceback" not in r.stderr


def test_bad_port_is_a_usage_error():
    r = subprocess.run([sys.executable, "-m", "hvslab", "serve", "--port", "70000"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "port" in r.stderr


def test_an_allow_origin_that_is_not_an_origin_is_a_usage_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hvslab", "serve", "--allow-origin", "lab.example",
                        "--records", str(tmp_path / "runs")], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--allow-origin lab.example" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "runs").exists()
