"""One exception class per error code, each raised by the daemon's real refusal; the
package's command and code tables match the daemon's and the protocol crate's."""

import os
import re
import signal
import threading
import time

import pytest

import pas_client
from conftest import REPO, TEST_CONFIG, fake_device_tree
from pas_client import Stage


def wait_until(cond, timeout_s=10.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"{what} not within {timeout_s} s"
        time.sleep(0.02)


def test_error_classes_match_the_protocol_crate():
    source = (REPO / "crates/pas-protocol/src/error.rs").read_text()
    as_str = source[source.index("pub const fn as_str"):]
    as_str = as_str[: as_str.index("\n    }\n")]
    codes = set(re.findall(r'ErrorCode::\w+ => "(\w+)"', as_str)) - {"unknown"}
    assert len(codes) >= 11, codes
    assert set(pas_client.ERRORS) == codes
    for code, cls in pas_client.ERRORS.items():
        assert issubclass(cls, pas_client.DaemonError) and cls.code_name == code
    e = pas_client.errors.error_for("something_new", "from a newer daemon", "move")
    assert type(e) is pas_client.DaemonError and e.code == "something_new"


def test_every_command_of_the_daemon_has_a_method(daemon):
    with Stage(daemon.addr) as stage:
        with pytest.raises(pas_client.UnknownCommand) as e:
            stage.request("no_such_command")
    listed = e.value.message.split("commands: ", 1)[1].split(", ")
    assert set(listed) == set(pas_client.COMMANDS), listed
    for method in pas_client.COMMANDS.values():
        assert callable(getattr(Stage, method)), method


def test_refusals_raise_their_class(daemon):
    with Stage(daemon.addr) as stage, Stage(daemon.addr) as other:
        with pytest.raises(pas_client.BadRequest, match="servo is off"):
            stage.move(10.0, 5.0)
        stage.servo(True)
        with pytest.raises(pas_client.OutOfRange) as e:
            stage.move(40.0, 5.0)
        assert e.value.code == "out_of_range" and e.value.cmd == "move"
        with pytest.raises(pas_client.Busy, match="lease"):
            other.servo(True)
        with pytest.raises(pas_client.NotTrained):
            stage.mode("pi-nn")
        with pytest.raises(pas_client.NotTrained):
            stage.save()
        stage.record_start("once")
        stage.record_stop()
        with pytest.raises(pas_client.IoError):
            stage.record_start("once")
        with pytest.raises(pas_client.TooLarge):
            stage.request("status", pad="x" * pas_client.stage.MAX_LINE_BYTES)
        # The connection stays usable after each refusal.
        assert stage.status().servo is True


def test_fault_raises_fault_and_reset_clears_it(start_daemon, tmp_path):
    tree = fake_device_tree(tmp_path / "tree")
    d = start_daemon(config=TEST_CONFIG
                     + f'[plant]\nbackend = "device"\n[plant.device]\nroot = "{tree}"\n')
    with Stage(d.addr) as stage:
        stage.servo(True)
        # The counter's next read fails to parse: the stage latches encoder_read.
        with open(tree / "sys/bus/counter/devices/counter0/count1/count", "r+b") as f:
            f.write(b"xyz")
        wait_until(lambda: stage.status().fault is not None, what="fault latched")
        assert stage.status().fault == "encoder_read"
        with pytest.raises(pas_client.Fault):
            stage.servo(True)
        with open(tree / "sys/bus/counter/devices/counter0/count1/count", "r+b") as f:
            f.write(b"200")
        assert stage.reset() == {"fault": None}
        assert stage.servo(True) is True


def test_shutdown_ends_a_waiting_request_with_shutting_down(daemon):
    with Stage(daemon.addr) as stage, Stage(daemon.addr) as observer:
        stage.servo(True)
        caught = []

        def track():
            try:
                stage.track_circle(radius_um=2.0, frequency_hz=1.0, cycles=30)
            except pas_client.PasError as e:
                caught.append(e)

        t = threading.Thread(target=track)
        t.start()
        wait_until(lambda: observer.status().activity == "tracking", what="tracking")
        os.kill(daemon.proc.pid, signal.SIGTERM)
        t.join(timeout=20)
        assert not t.is_alive()
    assert len(caught) == 1 and isinstance(caught[0], pas_client.ShuttingDown), caught
