"""Runtime parameters against a real daemon: list, get, set (lease, range, busy), save."""

import json
import math
import re

import pytest

import pas_client
from pas_client import Stage


def test_list_get_set_and_save(daemon):
    with Stage(daemon.addr) as stage:
        params = stage.param_list()
        by_name = {p["name"]: p for p in params}
        kp = by_name["x.pi.kp"]
        assert kp["value"] == 0.004 and kp["unit"] == "duty/µm"
        assert kp["range"] == "[0, 0.1]" and (kp["min"], kp["max"]) == (0.0, 0.1)
        assert "training" in kp["blocked_by"] and kp["doc"]
        assert by_name["shaper.kind"]["choices"] == ["off", "zv", "zvd", "ei"]
        assert stage.param_get("move.speed_um_s")["value"] == 50.0

        r = stage.param_set("x.pi.kp", 0.006)
        assert (r["name"], r["old"], r["new"]) == ("x.pi.kp", 0.004, 0.006)
        assert r["t_s"] > 0
        assert stage.param_set("shaper.kind", "ei")["new"] == "ei"
        assert stage.param_set("x.notch.enabled", True)["new"] is True
        assert stage.param_get("x.pi.kp")["value"] == 0.006

        saved = stage.param_save()
        assert saved["params"] == 3, "the values set, not every parameter"
        on_disk = json.loads((daemon.state_dir / "params.json").read_text())
        assert sorted(on_disk["params"]) == ["shaper.kind", "x.notch.enabled", "x.pi.kp"]
        assert on_disk["params"]["x.pi.kp"] == 0.006
        assert on_disk["params"]["shaper.kind"] == "ei"


def test_refusals_change_nothing(daemon):
    with Stage(daemon.addr) as stage, Stage(daemon.addr) as other:
        before = stage.param_list()
        with pytest.raises(pas_client.BadRequest, match=r"takes \[0, 0\.1\] duty/µm"):
            stage.param_set("x.pi.kp", 0.5)
        with pytest.raises(pas_client.BadRequest, match=r"NaN refused"):
            stage.param_set("x.pi.kp", math.nan)
        with pytest.raises(pas_client.BadRequest, match=re.escape("off | zv | zvd | ei")):
            stage.param_set("shaper.kind", "fast")
        with pytest.raises(pas_client.NotFound, match="x.pi.kd"):
            stage.param_get("x.pi.kd")
        assert stage.param_list() == before
        # The first set takes the lease; the other connection may only read.
        stage.param_set("move.speed_um_s", 100)
        assert other.param_get("move.speed_um_s")["value"] == 100.0
        with pytest.raises(pas_client.Busy, match="lease"):
            other.param_set("move.speed_um_s", 200)


def test_a_set_is_busy_while_an_activity_depends_on_it(daemon):
    with Stage(daemon.addr) as stage:
        stage.servo(True)
        stage.train(60, wait=False)
        with pytest.raises(pas_client.Busy, match="x.pi.kp cannot change while training"):
            stage.param_set("x.pi.kp", 0.005)
        assert stage.param_set("move.speed_um_s", 80)["new"] == 80.0
        stage.train_stop()
