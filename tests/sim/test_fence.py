"""The sim autopilot's geofence: shapes from MAVLink items, the fence protocol, the actions."""

from __future__ import annotations

from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from companiond import geo
from companiond.sim.autopilot import MissionItem
from companiond.sim.fence import (
    CIRCLE_EXCLUSION,
    CIRCLE_INCLUSION,
    POLYGON_EXCLUSION,
    POLYGON_INCLUSION,
    Fence,
)
from tests.sim.gcs import Gcs, sim_and_gcs

ORIGIN = geo.Origin(34.05, -81.21)
FENCE = mavlink2.MAV_MISSION_TYPE_FENCE


def item(seq: int, command: int, param1: float, n: float, e: float) -> MissionItem:
    lat, lon = ORIGIN.to_geodetic(n, e)
    return MissionItem(
        seq, 6, command, param1, 0.0, 0.0, 0.0, round(lat * 1e7), round(lon * 1e7), 0.0
    )


def square(command: int, half: float, first_seq: int = 0) -> list[MissionItem]:
    corners = [(-half, -half), (-half, half), (half, half), (half, -half)]
    return [item(first_seq + k, command, 4, n, e) for k, (n, e) in enumerate(corners)]


def test_inside_means_in_some_inclusion_and_in_no_exclusion() -> None:
    items = [
        *square(POLYGON_INCLUSION, 50.0),
        item(4, CIRCLE_INCLUSION, 20.0, 100.0, 0.0),
        *square(POLYGON_EXCLUSION, 5.0, first_seq=5),
        item(9, CIRCLE_EXCLUSION, 3.0, 30.0, 30.0),
    ]
    fence = Fence.from_items(items, ORIGIN)
    assert len(fence) == 10
    assert fence.inside(20.0, -20.0)
    assert fence.inside(110.0, 0.0)  # the second inclusion
    assert not fence.inside(75.0, 0.0)  # between the two
    assert not fence.inside(0.0, 0.0)  # the square hole
    assert not fence.inside(30.0, 31.0)  # the rock
    assert fence.inside(30.0, 35.0)
    assert not fence.inside(0.0, 60.0)
    # Exclusions only: everything else is allowed.
    only_rock = Fence.from_items([item(0, CIRCLE_EXCLUSION, 3.0, 0.0, 0.0)], ORIGIN)
    assert only_rock.inside(500.0, 500.0)
    assert not only_rock.inside(1.0, 1.0)


@pytest.mark.parametrize(
    ("items", "why"),
    [
        ([item(0, 16, 0.0, 0.0, 0.0)], "not a fence item"),
        ([item(0, CIRCLE_INCLUSION, 0.0, 0.0, 0.0)], "radius"),
        (
            [item(0, POLYGON_INCLUSION, 2, 0.0, 0.0), item(1, POLYGON_INCLUSION, 2, 1.0, 0.0)],
            ">= 3",
        ),
        (square(POLYGON_INCLUSION, 10.0)[:3], "consecutive"),
        (
            [
                item(k, POLYGON_INCLUSION, 4, n, e)
                for k, (n, e) in enumerate([(0, 0), (10, 10), (0, 10), (10, 0)])
            ],
            "crosses itself",
        ),
        ([MissionItem(0, 6, CIRCLE_INCLUSION, 5.0, 0, 0, 0, 950_000_000, 0, 0.0)], "lat/lon"),
    ],
)
def test_bad_fences_are_refused_with_the_reason(items: list[MissionItem], why: str) -> None:
    with pytest.raises(ValueError, match=why):
        Fence.from_items(items, ORIGIN)


async def upload_fence(gcs: Gcs, items: list[MissionItem]) -> Any:
    """Upload fence items by the MISSION_INT protocol (mission_type 1); the MISSION_ACK."""
    gcs.mav.mission_count_send(1, 1, len(items), FENCE)
    for _ in items:
        req = await gcs.recv("MISSION_REQUEST_INT", mission_type=FENCE)
        if req is None:
            break
        it = items[req.seq]
        gcs.mav.mission_item_int_send(
            1, 1, req.seq, it.frame, it.command, 0, 1, it.param1, 0.0, 0.0, 0.0, it.x, it.y,
            0.0, FENCE,
        )  # fmt: skip
    return await gcs.recv("MISSION_ACK")


async def text_while_driving(gcs: Gcs, n: float, e: float) -> Any:
    """Stream a setpoint at 10 Hz until a STATUSTEXT comes (10 s at most); that text."""
    for _ in range(100):
        gcs.setpoint_local(n, e)
        text = await gcs.recv("STATUSTEXT", timeout_s=0.1)
        if text is not None:
            return text
    raise AssertionError("no STATUSTEXT in 10 s")


async def test_fence_protocol_refuses_bad_uploads_downloads_and_warns_on_a_breach() -> None:
    async with sim_and_gcs(gps_sigma_m=0.0) as (boat, gcs):
        bad = [item(0, 16, 0.0, 1.0, 1.0)]  # a waypoint in a fence upload
        ack = await upload_fence(gcs, bad)
        assert ack.type == mavlink2.MAV_MISSION_UNSUPPORTED
        assert ack.mission_type == FENCE
        ack = await upload_fence(gcs, square(POLYGON_INCLUSION, 5.0)[:3])
        assert ack.type == mavlink2.MAV_MISSION_ERROR  # 3 of 4 vertices
        assert boat.status()["fence"]["items"] == 0
        fence = [
            item(0, CIRCLE_INCLUSION, 100.0, 0.0, 0.0),
            item(1, CIRCLE_EXCLUSION, 1.5, 5.0, 0.0),  # a rock
        ]
        ack = await upload_fence(gcs, fence)
        assert ack.type == mavlink2.MAV_MISSION_ACCEPTED
        assert boat.world.autopilot.mission == []  # the mission is another list
        gcs.mav.mission_request_list_send(1, 1, FENCE)
        count = await gcs.recv("MISSION_COUNT", mission_type=FENCE)
        assert count.count == 2
        gcs.mav.mission_request_int_send(1, 1, 1, FENCE)
        got = await gcs.recv("MISSION_ITEM_INT", mission_type=FENCE)
        assert (got.command, got.param1) == (CIRCLE_EXCLUSION, 1.5)
        assert (got.x, got.y) == (fence[1].x, fence[1].y)
        gcs.mav.mission_request_int_send(1, 1, 2, FENCE)
        nack = await gcs.recv("MISSION_ACK", mission_type=FENCE)
        assert nack.type == mavlink2.MAV_MISSION_INVALID_SEQUENCE
        # Drive through the rock in OFFBOARD: the default action only warns.
        await gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        gcs.setpoint_local(10.0, 0.0)
        ack = await gcs.command(mavlink2.MAV_CMD_DO_SET_MODE, 129.0, 6.0, 0.0)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        text = await text_while_driving(gcs, 10.0, 0.0)
        assert text.text == "Geofence violated"
        assert text.severity == mavlink2.MAV_SEVERITY_WARNING
        assert boat.truth().mode == "OFFBOARD"  # a warning only (GF_ACTION 1)
        assert boat.status()["fence"]["breached"]
        assert boat.truth().n > 3.0
        # Out of the rock on the far side: an INFO text, and the breach is over.
        text = await text_while_driving(gcs, 10.0, 0.0)
        assert text.text == "Geofence: back inside"
        assert not boat.status()["fence"]["breached"]
        assert boat.status()["fence"]["breaches"] == 1
        gcs.mav.mission_clear_all_send(1, 1, FENCE)
        ack = await gcs.recv("MISSION_ACK", mission_type=FENCE)
        assert ack.type == mavlink2.MAV_MISSION_ACCEPTED
        assert boat.status()["fence"]["items"] == 0
