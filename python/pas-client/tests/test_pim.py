"""Mode pi-pim through the Python package: the hysteresis sweep and fit
(``Stage.calibrate(hysteresis=True)``), the mode, and the model saved with the weights."""

import pytest

import pas_client
from pas_client import Stage


def test_calibrate_hysteresis_then_pi_pim_tracks_the_circle(start_daemon, tmp_path):
    d = start_daemon()
    with Stage(d.addr) as stage:
        stage.servo(True)
        # No model yet: refused, naming the command that makes one.
        with pytest.raises(pas_client.NotTrained, match="pas-cli calibrate --hysteresis"):
            stage.mode("pi-pim")
        assert stage.status().raw["hysteresis_model"] == [False, False]
        # Refused before anything is sent.
        with pytest.raises(ValueError, match="axis must be"):
            stage.calibrate(hysteresis=True, axis="z")
        with pytest.raises(ValueError, match="needs wait=True"):
            stage.calibrate(hysteresis=True, wait=False)

        r = stage.calibrate(hysteresis=True)
        assert isinstance(r, pas_client.HysteresisResult), r
        assert r.applied and r.held == (True, True), r
        assert r.sweep_samples >= 1000, r
        for fit in r.hysteresis:
            # About 0.17-0.29 µm RMS and 0.9-1.7 µm max from run to run.
            assert 0.0 < fit["rms_um"] <= fit["max_um"] < 3.0 and fit["rms_um"] < 0.5, r
        assert stage.status().raw["hysteresis_model"] == [True, True]

        assert stage.mode("pi-pim") == "pi-pim"
        t = stage.track_circle(7.5, 2.0, cycles=2)
        # pi alone: about 4.1 µm max per axis; pi-pim: about 0.6 µm.
        assert max(t.max_error_um) < 1.5, t

        # The model travels with the weights (the NN is untrained: the model alone).
        path = tmp_path / "pim.json"
        stage.save_weights(path)

    d2 = start_daemon()
    with Stage(d2.addr) as stage:
        stage.load_weights(path)
        assert stage.status().raw["hysteresis_model"] == [True, True]
        assert stage.mode("pi-pim") == "pi-pim"
