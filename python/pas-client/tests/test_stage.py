"""The Stage class against a real daemon: every command, its typed result, the lease."""

import json
import time

import pytest

import pas_client
from pas_client import Stage

#: The default stage's settle window: two encoder counts of 0.061 µm.
WINDOW_UM = 0.122


def wait_until(cond, timeout_s=10.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"{what} not within {timeout_s} s"
        time.sleep(0.02)


def test_hello_and_status_are_typed(daemon):
    with Stage(daemon.addr) as stage:
        assert stage.hello["protocol"] == "pas"
        assert stage.hello["protocol_version"] == 1
        assert stage.workspace_um == ((0.5, 0.5), (18.0, 18.0))
        st = stage.status()
        assert isinstance(st, pas_client.Status)
        assert st.servo is False and st.fault is None and st.activity == "idle"
        assert st.plant == "sim" and len(st.position_um) == 2
        assert st.loop_["rate_hz"] == 10000.0
        assert "notes" in st.rt


def test_move_waits_until_on_target(daemon):
    with Stage(daemon.addr) as stage:
        assert stage.servo(True) is True
        moved = stage.move(10.0, 5.0, timeout_s=5)
        assert isinstance(moved, pas_client.MoveResult)
        assert moved.settled, moved
        assert moved.target_um == (10.0, 5.0)
        for p, t in zip(moved.position_um, moved.target_um):
            assert abs(p - t) <= WINDOW_UM, moved
        assert 0 < moved.settle_s <= moved.elapsed_s + 0.01, moved
        # The position may step out of the window by a count after settling (noise).
        assert stage.wait_on_target(timeout_s=5.0)
        # One axis; the other keeps its target.
        moved = stage.move(y_um=12.0)
        assert moved.settled and moved.target_um == (10.0, 12.0), moved
        # Not waiting: answered as soon as it is accepted, then polled like waitontarget.
        stage.move(9.0, 9.0, wait=False)
        assert stage.wait_on_target(timeout_s=5.0)
        pos = stage.position_um()
        assert abs(pos[0] - 9.0) <= WINDOW_UM and abs(pos[1] - 9.0) <= WINDOW_UM, pos


def test_move_relative_adds_to_the_target(daemon):
    with Stage(daemon.addr) as stage:
        stage.servo(True)
        stage.move(9.0, 9.0)
        moved = stage.move_relative(0.5, -1.0)
        assert moved.settled and moved.target_um == (9.5, 8.0), moved
        # Two relative moves back to back add up; Y alone keeps X's target.
        stage.move_relative(dy_um=1.0, wait=False)
        moved = stage.move_relative(dy_um=1.0)
        assert moved.target_um == (9.5, 10.0), moved
        with pytest.raises(pas_client.OutOfRange, match="y target 30"):
            stage.move_relative(dy_um=20.0)
        assert stage.status().target_um == (9.5, 10.0)


def test_mode_drive_stop_reset(daemon):
    with Stage(daemon.addr) as stage:
        assert stage.mode("pi") == "pi"
        assert stage.status().mode == "pi"
        stage.servo(True)
        assert stage.servo(False) is False
        assert stage.drive(0.25, 0.75) == (0.25, 0.75)
        assert stage.status().servo is False
        # The duty slews to the request (a rate limit protects the piezo).
        wait_until(lambda: stage.status().duty == (0.25, 0.75), what="duty reached")
        stage.servo(True)
        stage.move(12.0, 12.0, wait=False)
        held = stage.stop()
        assert len(held) == 2
        assert stage.status().activity == "idle"
        assert stage.reset() == {"fault": None}


def test_track_circle_and_sine(daemon):
    with Stage(daemon.addr) as stage:
        stage.servo(True)
        done = stage.track_circle(radius_um=2.0, frequency_hz=5.0, cycles=1,
                                  center_um=(9.0, 9.0))
        assert isinstance(done, pas_client.TrackResult)
        assert all(0 < e < 2.0 for e in done.max_error_um), done
        assert all(0 < r <= m for r, m in zip(done.rms_error_um, done.max_error_um)), done
        started = stage.track_sine(amplitude_um=1.0, frequency_hz=5.0, axes=["x"], cycles=2,
                                   wait=False)
        assert started["started"] is True and started["duration_s"] == pytest.approx(0.4)
        ev = stage.next_event(timeout_s=10.0, name="track_done")
        assert ev is not None and len(ev["max_error_um"]) == 2


def test_subscribe_delivers_status_events(daemon):
    with Stage(daemon.addr) as stage:
        assert stage.subscribe(50) == 50.0
        ev = stage.next_event(timeout_s=5.0, name="status")
        assert ev is not None and ev.t_s is not None and "position_um" in ev.raw
        stage.unsubscribe()
        # Drain what was in flight, then no more status events.
        while stage.next_event(timeout_s=0.3, name="status") is not None:
            pass
        assert stage.next_event(timeout_s=0.5, name="status") is None


def test_context_manager_closes_and_releases_the_lease(daemon):
    observer = Stage(daemon.addr)
    with Stage(daemon.addr) as holder:
        holder.servo(True)
        st = holder.status()
        assert st.lease_held and st.lease_yours
        assert observer.status().lease_held
        with pytest.raises(pas_client.Busy):
            observer.move(9.0, 9.0)
    assert holder.closed
    with pytest.raises(pas_client.ConnectionLost):
        holder.status()
    wait_until(lambda: not observer.status().lease_held, what="lease released")
    observer.servo(True)
    assert observer.status().lease_yours
    observer.close()


def test_train_reports_progress_and_weights_round_trip(start_daemon, tmp_path):
    # An SSE report every 50 measurements (the first comes about 1 s in, after the approach; the paper's 500 take longer than the budget).
    from conftest import TEST_CONFIG
    daemon = start_daemon(config=TEST_CONFIG + "[stage.train]\nsse_window = 50\n")
    with Stage(daemon.addr) as stage:
        with pytest.raises(pas_client.NotTrained):
            stage.save_weights(tmp_path / "untrained.json")
        assert not (tmp_path / "untrained.json").exists()
        stage.servo(True)
        seen = []
        done = stage.train(budget_s=2.0, progress=seen.append)
        assert isinstance(done, pas_client.TrainResult)
        assert done.reason == "budget", done
        assert len(seen) >= 2 and all(isinstance(p, pas_client.TrainProgress) for p in seen)
        assert [p.measurements for p in seen] == sorted(p.measurements for p in seen)
        assert all(len(p.sse) == 2 for p in seen)
        st = stage.status()
        assert st.trained and not st.training
        path = stage.save_weights(tmp_path / "w.json")
        doc = json.loads(path.read_text())
        assert doc == stage.weights_get()
        assert stage.load_weights(path) == {"trained": True, "learned": False, "hysteresis": False}
        saved = stage.save()
        assert saved.endswith("weights.json") and str(daemon.state_dir) in saved
        assert stage.mode("pi-nn") == "pi-nn"


def test_calibrate(daemon):
    with Stage(daemon.addr) as stage:
        stage.servo(True)
        cal = stage.calibrate()
        assert isinstance(cal, pas_client.CalibrateResult)
        assert cal.applied is True and len(cal.lffc) == 2


def test_token(start_daemon, tmp_path):
    token = tmp_path / "token"
    token.write_text("s3cret\n")
    token.chmod(0o600)
    d = start_daemon(extra=["--token-file", str(token)])
    with pytest.raises(pas_client.ProtocolError, match="requires a token"):
        Stage(d.addr)
    with pytest.raises(pas_client.Unauthorized):
        Stage(d.addr, token="wrong")
    with Stage(d.addr, token_file=token) as stage:
        assert stage.hello["auth_required"] is True
        assert stage.status().servo is False


def test_address_must_have_a_port():
    with pytest.raises(ValueError, match="HOST:PORT"):
        Stage("127.0.0.1")
    assert pas_client.parse_addr("[::1]:7700") == ("::1", 7700)
