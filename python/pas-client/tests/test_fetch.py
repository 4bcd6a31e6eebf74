"""Recordings over the protocol: list, fetch in chunks (byte-identical), delete; the live
sample stream."""

import pytest

import pas_client
from pas_client import Stage, read_recording


def test_fetch_is_byte_identical_and_reads(daemon, tmp_path):
    with Stage(daemon.addr) as stage:
        stage.servo(True)
        stage.record_start("fetched")
        stage.track_circle(radius_um=2.0, frequency_hz=5.0, cycles=1, center_um=(9.0, 9.0))
        rec = stage.record_stop()
        listed = {r["name"]: r for r in stage.record_list()}
        assert listed["fetched.mcap"]["recording"] is False
        # Small chunks: many round trips, the last one short.
        local = stage.record_fetch("fetched", tmp_path / "local.mcap", max_bytes=4096)
        # Compared with the daemon's file only after the fetch.
        remote = (daemon.record_dir / "fetched.mcap").read_bytes()
        assert listed["fetched.mcap"]["size_bytes"] == len(remote) > 3 * 4096
        assert (tmp_path / "local.mcap").read_bytes() == remote
        assert len(read_recording(local)) == rec.samples_written
        assert stage.record_delete("fetched")["name"] == "fetched.mcap"
        assert "fetched.mcap" not in {r["name"] for r in stage.record_list()}
        with pytest.raises(pas_client.DaemonError):
            stage.record_fetch("fetched", tmp_path / "gone.mcap")
        assert not (tmp_path / "gone.mcap").exists()
        assert not list(tmp_path.glob("*.part*"))


def test_stream_sends_the_selected_fields(daemon):
    with Stage(daemon.addr) as stage:
        started = stage.stream_start(decimation=10, fields=["position_um"])
        assert started["decimation"] == 10 and started["fields"] == ["position_um"]
        batch = stage.next_samples(timeout_s=5.0)
        assert batch is not None
        assert len(batch["t_s"]) == len(batch["position_um"]) > 0
        assert "duty" not in batch
        if len(batch["t_s"]) > 1:
            assert batch["t_s"][1] - batch["t_s"][0] == pytest.approx(10 * 1e-4)
        # Other events that arrive meanwhile wait for their reader.
        stage.mode("pi")
        for _ in range(3):
            assert stage.next_samples(timeout_s=5.0) is not None
        changed = stage.next_event(timeout_s=5.0, name="mode_changed")
        assert changed is not None and changed.raw["mode"] == "pi"
        stopped = stage.stream_stop()
        assert stopped["delivered"] >= len(batch["t_s"])
