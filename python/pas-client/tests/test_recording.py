"""record_start/record_stop and read_recording on a real recording of a circle."""

import numpy as np

import pas_client
from pas_client import Stage, read_recording


def test_a_recorded_circle_reads_into_arrays(daemon):
    with Stage(daemon.addr) as stage:
        stage.servo(True)
        started = stage.record_start("circle")
        assert isinstance(started, pas_client.RecordResult)
        assert started.path.endswith("circle.mcap")
        done = stage.track_circle(radius_um=3.0, frequency_hz=5.0, cycles=2,
                                  center_um=(9.0, 9.0))
        rec = stage.record_stop()
        assert rec.path == started.path and rec.dropped_samples == 0
        assert stage.status().recording["path"] is None
    data = read_recording(rec.path)
    assert len(data) == rec.samples_written > 4000  # 0.4 s of circle at 10 kHz, + approach
    dt = np.diff(data.t_s)
    assert np.allclose(dt, 1e-4, atol=1e-9), (dt.min(), dt.max())
    for name in pas_client.recording.XY_FIELDS:
        assert getattr(data, name).shape == (len(data), 2), name
    assert data.servo.all() and not data.training.any()
    assert set(data.mode) == {"pi-lffc"}
    # The approach first, then the two cycles on the circle (the reference stays at their
    # end point until record_stop): at least twice round at the radius from the centre (the
    # approach may join the circle a cycle early).
    rel = data.reference_um - 9.0
    off = np.abs(np.hypot(*rel.T) - 3.0) > 0.01
    start = np.flatnonzero(off)[-1] + 1
    assert len(data) - start >= 4000, (start, len(data))
    angle = np.unwrap(np.arctan2(rel[start:, 1], rel[start:, 0]))
    assert abs(angle[-1] - angle[0]) > 4 * np.pi - 0.01, angle[-1] - angle[0]
    # The tracking error the daemon reported is the recording's, within the encoder's count.
    err = np.abs(data.error_um)
    assert (err.max(axis=0) >= np.asarray(done.max_error_um) - 0.07).all()
    assert any(e.get("event") == "command" for e in data.events), data.events[:5]
