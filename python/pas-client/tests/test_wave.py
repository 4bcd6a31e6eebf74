"""The wave generator from Python: a Lissajous pair of sines, a table, a continuous wave
ended by a stop from a second connection, and refusals that change nothing."""

import math

import pytest

import pas_client
from pas_client import Stage, sine, table, triangle


def test_a_lissajous_wave_reports_its_errors(daemon):
    with Stage(daemon.addr) as stage:
        stage.servo(True)
        r = stage.wave(x=sine(2.0, 5.0), y=sine(2.0, 10.0, phase_deg=90), cycles=1)
        assert isinstance(r, pas_client.WaveResult)
        assert not r.stopped and r.cycles == pytest.approx(1.0)
        assert all(0.0 < rms <= mx for rms, mx in zip(r.rms_error_um, r.max_error_um)), r
        # A table (numbers of any sequence type), its point rate.
        r = stage.wave(y=table((8.0, 9.0, 10.0, 9.0), 100.0), cycles=2)
        assert r.cycles == pytest.approx(2.0) and not r.stopped
        # Two full tables of 1024 points at full precision fit in one request line.
        pts = [9.0 + 1.5 * math.sin(2 * math.pi * k / 1024) + 1e-9 * k for k in range(1024)]
        r = stage.wave(x=table(pts, 10000.0), y=table(pts[::-1], 10000.0), cycles=1)
        assert r.cycles == pytest.approx(1.0)
        # A table faster than the 10 kHz loop (a point per tick at most) is refused.
        with pytest.raises(pas_client.OutOfRange, match="at most 10000 points/s"):
            stage.wave(x=table(pts, 10240.0), cycles=1)


def test_a_continuous_wave_ends_with_a_stop_from_another_connection(daemon):
    with Stage(daemon.addr) as stage, Stage(daemon.addr) as other:
        stage.servo(True)
        started = stage.wave(x=triangle(1.5, 20.0), continuous=True, wait=False)
        assert started["started"] and started["duration_s"] is None
        for _ in range(200):
            if other.status().raw["activity"] == "waving":
                break
        assert other.status().raw["activity"] == "waving"
        other.stop()
        ev = stage.next_event(timeout_s=10.0, name="wave_done")
        assert ev is not None and ev.raw["stopped"] is True, ev
        assert stage.status().raw["activity"] == "idle"


def test_refused_waves_change_nothing(daemon):
    with Stage(daemon.addr) as stage:
        stage.servo(True)
        before = stage.status().raw["target_um"]
        with pytest.raises(pas_client.OutOfRange, match="at most 97 Hz"):
            stage.wave(x=sine(5.0, 200.0))
        with pytest.raises(pas_client.BadRequest, match="2 to 1024 points"):
            stage.wave(x=table([9.0] * 1025, 1000.0))
        with pytest.raises(ValueError):
            stage.wave(x=sine(1.0, 1.0), cycles=2, continuous=True)
        st = stage.status().raw
        assert st["activity"] == "idle" and st["target_um"] == before


def test_the_default_wave_timeout_is_the_daemons():
    # The cases pas_protocol's unit test checks its own function against.
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[3] / "crates/pas-protocol/src/wave_timeouts.json"
    cases = json.loads(path.read_text())["cases"]
    assert len(cases) >= 5
    for c in cases:
        got = pas_client.default_wave_timeout_s(c["cycles"], c["period_s"], c["ramp_cycles"])
        assert got == pytest.approx(c["timeout_s"], rel=1e-12), c
    assert pas_client.wave_period_s(table([1.0, 2.0, 3.0, 2.0, 1.5], 50.0)) == pytest.approx(0.1)
    assert pas_client.wave_period_s(sine(1.0, 20.0)) == pytest.approx(0.05)
