"""The shared force map: trained from every boat's logs, sent with `forcemap.set`, flown."""

from __future__ import annotations

import base64
import hashlib
from pathlib import Path
from typing import Any

import pytest

from companiond.boat.daemon import FlightAdapter
from companiond.config import FleetConfig, MqttConfig, load_settings
from companiond.control.predictive import PredictiveCorrector
from companiond.fleet.forcemap import forcemap_command, send_forcemap, train_shared
from companiond.maps.forcemap import MapParams, load_forcemap
from companiond.messages import CommandError, ForceMapSet, parse_command
from tests.control.test_forcemap import write_log
from tests.daemon.broker import Broker, needs_mosquitto
from tests.fleet.fakeboat import FakeBoat, fake_boats
from tests.support.forcemap import MAP_ORIGIN, survey_samples

FAST = MapParams(hyper_subset=400, block_samples=100)


@pytest.fixture(scope="module")
def shared_map(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    """Two boats' logs (the west and the east half of the water), one map from both."""
    tmp = tmp_path_factory.mktemp("fleetmap")
    west = survey_samples(mission_origin=MAP_ORIGIN, east_range=(-100.0, -10.0), seed=1)
    east = survey_samples(mission_origin=MAP_ORIGIN, east_range=(10.0, 100.0), seed=2, mono0=5e4)
    write_log(tmp / "b1", "b1", west)
    write_log(tmp / "b2", "b2", east)
    said: list[str] = []
    out = tmp / "shared.skops"
    report = train_shared([tmp / "b1", tmp / "b2"], out, progress=said.append, params=FAST)
    assert report["file"] == str(out)
    return out, said


def test_one_map_is_trained_from_every_boats_logs(shared_map: tuple[Path, list[str]]) -> None:
    out, said = shared_map
    assert any("[2/2]" in m for m in said)
    fmap = load_forcemap(out)
    q = fmap.predict([MAP_ORIGIN.lat], [MAP_ORIGIN.lon])
    assert q.current is not None


class _Flight:
    """The part of Flight that forcemap.set touches (a stub: no vehicle needed for it)."""

    def __init__(self) -> None:
        self.predictive = PredictiveCorrector.from_file(None, None)  # type: ignore[arg-type]

    def note_operator(self) -> None:
        """Heard from the operator."""


async def test_forcemap_set_swaps_the_map_predictive_flies(
    shared_map: tuple[Path, list[str]],
) -> None:
    out, _ = shared_map
    body = forcemap_command(out, "fm-1")
    cmd = parse_command(__import__("json").dumps(body).encode())
    assert isinstance(cmd, ForceMapSet)
    adapter = FlightAdapter(load_settings(None))
    flight = _Flight()
    assert flight.predictive.forcemap is None
    adapter.flight = flight  # type: ignore[assignment]
    res = await adapter.handle(cmd)
    assert res.ok
    extra: dict[str, Any] = res.model_dump()
    assert extra["bytes"] == out.stat().st_size
    assert flight.predictive.forcemap is not None
    assert flight.predictive.describe()["loaded"] is True


async def test_forcemap_set_refuses_a_cut_or_foreign_payload(
    shared_map: tuple[Path, list[str]],
) -> None:
    out, _ = shared_map
    adapter = FlightAdapter(load_settings(None))
    adapter.flight = _Flight()  # type: ignore[assignment]
    data = out.read_bytes()
    cut = ForceMapSet(id="c", command="forcemap.set",
                      map_b64=base64.b64encode(data[:-100]).decode(),
                      sha256=hashlib.sha256(data).hexdigest())  # fmt: skip
    with pytest.raises(CommandError, match="SHA-256") as e:
        await adapter.handle(cut)
    assert e.value.code == "invalid_forcemap"
    junk = b"not a map at all"
    foreign = ForceMapSet(id="f", command="forcemap.set", map_b64=base64.b64encode(junk).decode(),
                          sha256=hashlib.sha256(junk).hexdigest())  # fmt: skip
    with pytest.raises(CommandError) as e:
        await adapter.handle(foreign)
    assert e.value.code == "invalid_forcemap"
    with pytest.raises(CommandError, match="sha256"):
        parse_command(b'{"id": "x", "command": "forcemap.set", "map_b64": "AAAA", "sha256": "1"}')


@needs_mosquitto
async def test_the_supervisor_sends_the_map_to_every_boat(
    broker: Broker, shared_map: tuple[Path, list[str]]
) -> None:
    out, _ = shared_map
    boats = [FakeBoat("b1", broker.port), FakeBoat("b2", broker.port)]
    async with fake_boats(boats):
        res = await send_forcemap(out, ["b1", "b2", "gone"], MqttConfig(port=broker.port),
                                  FleetConfig(), timeout_s=3.0)  # fmt: skip
    assert res["b1"]["ok"]
    assert res["b2"]["ok"]
    assert res["gone"]["error"]["code"] == "timeout"
    for b in boats:
        (cmd,) = b.commands
        assert cmd["command"] == "forcemap.set"
        assert cmd["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()


def test_the_replan_reads_the_maps_current_where_it_has_one(
    shared_map: tuple[Path, list[str]], tmp_path: Path
) -> None:
    from companiond import geo
    from companiond.fleet.forcemap import current_from_map
    from companiond.fleet.model import FleetError

    out, _ = shared_map
    frame = geo.Origin(MAP_ORIGIN.lat, MAP_ORIGIN.lon)
    current = current_from_map(out, frame)
    q = load_forcemap(out).predict([MAP_ORIGIN.lat], [MAP_ORIGIN.lon])
    assert q.current is not None
    assert current((0.0, 0.0)) == pytest.approx(
        (float(q.current.north[0]), float(q.current.east[0]))
    )
    assert current((50_000.0, 0.0)) == (0.0, 0.0)  # off the map: still water
    bad = tmp_path / "not.skops"
    bad.write_bytes(b"not a map")
    with pytest.raises(FleetError, match="cannot load the force map"):
        current_from_map(bad, frame)
