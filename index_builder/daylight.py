"""Whether a proposed reference was taken in daylight: the sun's elevation where and when it was taken.

The references a similar place prior averages are daytime frames (docs/METHOD.md). A frame taken after sunset
is not one, however it looks: on the ingestion protocol six real dusk frames passed every test of the picture
and of the network, and night queries retrieved them first (benchmarks/accuracy/TABLE.md, "The sixth gate").
Where a proposal carries its GPS position and a capture time with a UTC offset, the sun's position says so with
no statistics at all (``astral``, the NOAA solar equations).
"""

from __future__ import annotations

import datetime as _dt

from astral import Observer
from astral.sun import elevation


def sun_elevation(lat: float, lon: float, captured_at: str) -> float | None:
    """The sun centre's geometric elevation in degrees (no refraction) at ``lat``, ``lon`` and the ISO 8601
    time ``captured_at``; None where the time has no UTC offset (it cannot be placed on the clock)."""
    when = _dt.datetime.fromisoformat(captured_at)
    if when.tzinfo is None or when.utcoffset() is None:
        return None
    return float(elevation(Observer(lat, lon), when, with_refraction=False))


def daylight(
    lat: float | None, lon: float | None, captured_at: str, least: float | None
) -> tuple[bool, dict[str, object]]:
    """Whether a proposal passes the daylight test at ``least`` degrees (None: not taken), and what was measured.

    Untested (it passes) where the proposal has no GPS position or its time no UTC offset: the details say which.
    """
    if least is None:
        return True, {}
    if lat is None or lon is None:
        return True, {"daylight": "untested: no GPS position"}
    sun = sun_elevation(lat, lon, captured_at)
    if sun is None:
        return True, {"daylight": "untested: the capture time has no UTC offset"}
    return sun >= least, {"sun_elevation_deg": round(sun, 3), "min_sun_elevation_deg": least}
