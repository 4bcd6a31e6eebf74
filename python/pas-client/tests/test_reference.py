"""Referencing a simulated stage whose encoders start with an offset."""

import pytest

import pas_client
from conftest import TEST_CONFIG
from pas_client import Stage

#: The encoders read 3 µm (X) and -2 µm (Y) off until referenced; a short creep wait keeps
#: the runs brief.
CONFIG = TEST_CONFIG + """\
[plant.sim.x.encoder]
offset_um = 3.0
[plant.sim.y.encoder]
offset_um = -2.0
[stage.reference]
creep_wait_s = 0.5
"""


def test_reference_one_axis_then_the_other(start_daemon):
    d = start_daemon(config=CONFIG)
    with Stage(d.addr) as stage:
        stage.servo(True)
        assert stage.status().raw["referenced"] == [False, False]
        with pytest.raises(pas_client.BadRequest, match="not referenced"):
            stage.move(9.0, 9.0)
        done = stage.reference(axes=["x"])
        assert done["referenced"] == [True, False], done
        assert done["shift_um"][0] == pytest.approx(-3.0, abs=0.2), done
        stage.servo(True)
        assert stage.move(x_um=9.0).settled
        with pytest.raises(pas_client.BadRequest, match="not referenced"):
            stage.move(y_um=9.0)
        done = stage.reference()
        assert done["referenced"] == [True, True], done
        assert done["shift_um"][1] == pytest.approx(2.0, abs=0.2), done
        stage.servo(True)
        assert stage.move(9.0, 9.0).settled
