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
