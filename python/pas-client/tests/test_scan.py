"""Raster scans through the Python package."""

import pytest

import pas_client
from pas_client import Stage


def test_scan_reports_each_line_and_refuses_what_does_not_fit(start_daemon):
    d = start_daemon()
    with Stage(d.addr) as stage:
        stage.servo(True)
        stage.mode("pi")
        r = stage.scan([3.0, 15.0], [4.0, 14.0], lines=3, line_rate_hz=10.0, serpentine=True)
        assert [l["line"] for l in r["lines"]] == [0, 1, 2], r
        for l in r["lines"]:
            for axis in range(2):
                assert 0.0 <= l["rms_error_um"][axis] <= l["max_error_um"][axis], r
        assert r["line_speed_um_per_s"] == pytest.approx(12.0 / 0.085), r
        with pytest.raises(pas_client.OutOfRange, match="at most 108.0 lines/s at this size"):
            stage.scan([3.0, 15.0], [4.0, 14.0], lines=3, line_rate_hz=200.0)
        assert stage.status().raw["activity"] == "idle"


def test_a_learning_scan_reports_its_frames_and_the_last_frames_lines(start_daemon):
    d = start_daemon()
    with Stage(d.addr) as stage:
        stage.servo(True)
        stage.mode("pi")
        r = stage.scan([3.0, 15.0], [4.0, 14.0], lines=4, line_rate_hz=10.0, serpentine=True,
                       learn=6)
        frames = r["frames"]
        assert [f["frame"] for f in frames] == [1, 2, 3, 4, 5, 6], r
        # The answer's lines and errors are the last frame's.
        assert [l["line"] for l in r["lines"]] == [0, 1, 2, 3], r
        assert r["rms_error_um"] == frames[-1]["rms_error_um"], r
        # The correction grows from zero and the error along x falls with it.
        assert 0.0 < frames[0]["peak_correction_duty"][0] < frames[-1]["peak_correction_duty"][0]
        assert frames[-1]["rms_error_um"][0] < 0.85 * frames[0]["rms_error_um"][0], r
        # A plain scan has no frames.
        plain = stage.scan([3.0, 15.0], [4.0, 14.0], lines=2, line_rate_hz=10.0,
                           serpentine=True)
        assert "frames" not in plain, plain
        with pytest.raises(pas_client.BadRequest, match="learn"):
            stage.scan([3.0, 15.0], [4.0, 14.0], lines=4, line_rate_hz=10.0, learn=0)
        assert stage.status().raw["activity"] == "idle"
