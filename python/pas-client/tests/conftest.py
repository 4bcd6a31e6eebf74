"""Fixtures: a real ``pas-daemon`` on a free loopback port, in a scratch directory.

The binary is ``$PAS_DAEMON`` when set, else built once per test session with
``cargo build -p pas-daemon`` in the repository this package sits in. Each daemon runs the
simulated stage with the end-to-end tests' tolerant loop settings (tests/common/mod.rs) and
is killed at the fixture's end. Every wait is bounded.
"""

import json
import os
import pathlib
import subprocess
import threading

import pytest

REPO = pathlib.Path(__file__).resolve().parents[3]

#: Longest time a daemon may take to say where it listens, s.
START_S = 30.0

#: The config of tests/common/mod.rs (TEST_CONFIG): no memory locking, a tolerant stall rule.
TEST_CONFIG = """\
stall_fault_ms = 1000.0
[rt]
mlockall = false
"""


def _build_daemon():
    env_bin = os.environ.get("PAS_DAEMON")
    if env_bin:
        return env_bin
    out = subprocess.run(
        ["cargo", "build", "--quiet", "-p", "pas-daemon", "--bin", "pas-daemon",
         "--message-format=json"],
        cwd=REPO, check=True, stdout=subprocess.PIPE, timeout=1800)
    for line in out.stdout.decode().splitlines():
        msg = json.loads(line)
        if msg.get("reason") == "compiler-artifact" and msg.get("executable") \
                and msg["target"]["name"] == "pas-daemon":
            return msg["executable"]
    raise RuntimeError("cargo build -p pas-daemon named no executable")


@pytest.fixture(scope="session")
def daemon_bin():
    return _build_daemon()


class Daemon:
    """A running daemon: ``addr`` (HOST:PORT), ``dir`` (its scratch directory)."""

    def __init__(self, binary, directory, config=TEST_CONFIG, extra=()):
        self.dir = pathlib.Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.record_dir = self.dir / "rec"
        self.state_dir = self.dir / "state"
        cfg = self.dir / "pas.toml"
        cfg.write_text(config)
        self._stderr = open(self.dir / "stderr.log", "wb")
        self.proc = subprocess.Popen(
            [binary, "--listen", "127.0.0.1:0", "--config", str(cfg),
             "--record-dir", str(self.record_dir), "--state-dir", str(self.state_dir),
             *extra],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=self._stderr)
        first = []
        got = threading.Event()

        def drain():
            first.append(self.proc.stdout.readline().decode())
            got.set()
            # Keep reading so that the daemon never blocks on a full pipe.
            for _ in iter(lambda: self.proc.stdout.read(65536), b""):
                pass

        threading.Thread(target=drain, daemon=True).start()
        got.wait(START_S)
        line = first[0].strip() if first else ""
        prefix = "pas-daemon listening on "
        if not line.startswith(prefix):
            self.stop()
            raise RuntimeError(f"daemon did not start (stdout {line!r}); stderr:\n"
                               f"{self.stderr()}")
        self.addr = line[len(prefix):]

    def stderr(self):
        return (self.dir / "stderr.log").read_text(errors="replace")

    def stop(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=20)
        self._stderr.close()


@pytest.fixture
def start_daemon(daemon_bin, tmp_path):
    """``start_daemon(config=..., extra=[...])``: a daemon, stopped at the test's end."""
    started = []

    def start(config=TEST_CONFIG, extra=()):
        d = Daemon(daemon_bin, tmp_path / f"d{len(started)}", config, extra)
        started.append(d)
        return d

    yield start
    for d in started:
        d.stop()


@pytest.fixture
def daemon(start_daemon):
    """One daemon on the simulated stage."""
    return start_daemon()


def fake_device_tree(root):
    """The sysfs files of the device backend (tests/common/mod.rs, fake_device_tree)."""
    root = pathlib.Path(root)
    chip = root / "sys/class/pwm/pwmchip0"
    for ch in range(2):
        d = chip / f"pwm{ch}"
        d.mkdir(parents=True)
        for f in ("duty_cycle", "period", "enable"):
            (d / f).write_text("0\n")
    (chip / "export").write_text("")
    for i, count in enumerate(("100", "200")):
        d = root / f"sys/bus/counter/devices/counter0/count{i}"
        d.mkdir(parents=True)
        (d / "count").write_text(f"{count}\n")
    return root
