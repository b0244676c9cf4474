"""Real-world NMEA 0183 sentences with their published checksums, and what they must parse to.

None of these checksums is computed here: each sentence is copied as published, and the
tests verify it. Talker ids: WI (weather instrument: Airmar WeatherStation and similar
anemometers), II (integrated instrumentation: Raymarine SeaTalk/NMEA bridges, NKE, B&G),
SD (depth sounder: Garmin, Lowrance and most echo sounders), CC (a computer re-sending).

Sources (each sentence is tagged with one):
- [brief] the issue brief (Airmar WeatherStation apparent wind, km/h).
- [signalk] SignalK/nmea0183-signalk, test/MWV.js, test/VHW.js, test/DBT.js, test/DPT.js.
- [pynmea2] Knio/pynmea2, test/test_types.py.
- [capture-2010] an on-board capture of 21 Nov 2010 (II instruments bridged to a PC as CC)
  quoted as `NMEA_AS_IS` in a boat-overview web component's documentation.
- [capture-bus] a ship's-bus capture quoted in an NMEA-0183-to-MQTT bridge's README (SD
  sounder, WI anemometer, II speed log reporting a void water status).
- [nasa] lines from a NASA Marine wind meter quoted in an Arduino wind-instrument README.
- [cpp-bench] the sentence table of a C++ NMEA library's benchmark.
- [java-vbw] the VBW example in a Java NMEA library's `VBWSentence` javadoc.
- [rust-vbw] the empty-VBW case of a Rust NMEA crate's tests.
- [dpt-arduino] test data of an Arduino RS-485 depth sounder bridge (NMEA 3.0 DPT with the
  empty max-range field).
- [stalk] a SeaTalk-to-NMEA bridge's test; [c-vhw] a C NMEA parser's full-data VHW test.
"""

from __future__ import annotations

from dataclasses import dataclass

from companiond.geo import KMH_M_S, KNOT_M_S


@dataclass(frozen=True)
class Expect:
    """What a corpus sentence must parse to; None fields are not checked."""

    kind: str  # "wind", "water", "depth" or "none" (valid, no data)
    angle_deg: float | None = None
    speed_m_s: float | None = None
    reference: str | None = None
    longitudinal_m_s: float | None = None
    transverse_m_s: float | None = None
    transverse_absent: bool = False
    depth_m: float | None = None
    offset_m: float | None = None


NONE = Expect("none")

CORPUS: list[tuple[str, Expect, str]] = [
    # -- MWV ------------------------------------------------------------------------------
    ("$WIMWV,214.8,R,0.1,K,A*28", Expect("wind", 214.8, 0.1 * KMH_M_S, "R"), "brief"),
    ("$IIMWV,074,T,05.85,N,A*2E", Expect("wind", 74.0, 5.85 * KNOT_M_S, "T"), "signalk"),
    ("$IIMWV,336,R,13.41,N,A*22", Expect("wind", 336.0, 13.41 * KNOT_M_S, "R"), "signalk"),
    ("$IIMWV,074,T,05.85,K,A*2B", Expect("wind", 74.0, 5.85 * KMH_M_S, "T"), "signalk"),
    ("$IIMWV,074,T,05.85,M,A*2D", Expect("wind", 74.0, 5.85, "T"), "signalk"),
    ("$IIMWV,,,,*4C", NONE, "signalk"),
    ("$IIMWV,271.0,R,000.2,N,A*3B", Expect("wind", 271.0, 0.2 * KNOT_M_S, "R"), "pynmea2"),
    ("$WIMWV,20.4,R,3.19,N,A*2E", Expect("wind", 20.4, 3.19 * KNOT_M_S, "R"), "capture-bus"),
    ("$CCMWV,230.0,T,018.5,N,A*36", Expect("wind", 230.0, 18.5 * KNOT_M_S, "T"), "capture-2010"),
    ("$WIMWV,65.0,R,0.0,N,A*10", Expect("wind", 65.0, 0.0, "R"), "nasa"),
    ("$WIMWV,103.0,R,0.0,N,A*21", Expect("wind", 103.0, 0.0, "R"), "nasa"),
    ("$WIMWV,122.0,R,0.0,N,A*22", Expect("wind", 122.0, 0.0, "R"), "nasa"),
    # -- VBW ------------------------------------------------------------------------------
    (
        "$IIVBW,1.0,-1.5,A,1.0,0.5,A*6F",
        Expect("water", longitudinal_m_s=1.0 * KNOT_M_S, transverse_m_s=-1.5 * KNOT_M_S),
        "cpp-bench",
    ),
    (
        "$IIVBW,11.0,02.0,A,06.0,03.0,A,05.3,A,01.0,A*43",
        Expect("water", longitudinal_m_s=11.0 * KNOT_M_S, transverse_m_s=2.0 * KNOT_M_S),
        "java-vbw",
    ),
    ("$IIVBW,,,V,-0,-0.01,A,,V,0,A*5C", NONE, "capture-bus"),  # water status V: void
    ("$IIVBW,,,,,,,,,*6F", NONE, "rust-vbw"),
    # -- VHW ------------------------------------------------------------------------------
    (
        "$IIVHW,,T,,M,06.12,N,11.33,K*50",
        Expect("water", longitudinal_m_s=6.12 * KNOT_M_S, transverse_absent=True),
        "signalk",
    ),
    (
        "$SDVHW,182.5,T,181.8,M,0.0,N,0.0,K*4C",
        Expect("water", longitudinal_m_s=0.0, transverse_absent=True),
        "signalk",
    ),
    ("$IIVHW,327,T,308.4,M,,N,,K*42", NONE, "capture-bus"),  # heading only, no speed
    (
        "$IIVHW,,,213,M,07.1,N,,*62",
        Expect("water", longitudinal_m_s=7.1 * KNOT_M_S, transverse_absent=True),
        "capture-2010",
    ),
    (
        "$IIVHW,,T,211.0,M,0.00,N,0.00,K*79",
        Expect("water", longitudinal_m_s=0.0, transverse_absent=True),
        "cpp-bench",
    ),
    (
        "$IIVHW,13.0,T,13.0,M,5.4,N,9.9,K*54",
        Expect("water", longitudinal_m_s=5.4 * KNOT_M_S, transverse_absent=True),
        "stalk",
    ),
    (
        "$IIVHW,245.1,T,243.8,M,047.01,N,087.04,K*53",
        Expect("water", longitudinal_m_s=47.01 * KNOT_M_S, transverse_absent=True),
        "c-vhw",
    ),
    # -- DPT ------------------------------------------------------------------------------
    ("$IIDPT,4.1,0.0*45", Expect("depth", depth_m=4.1, offset_m=0.0), "signalk"),
    ("$IIDPT,4.1,*6B", Expect("depth", depth_m=4.1, offset_m=0.0), "signalk"),
    ("$IIDPT,4.1,1.0*44", Expect("depth", depth_m=4.1, offset_m=1.0), "signalk"),
    ("$IIDPT,4.1,-1.0*69", Expect("depth", depth_m=4.1, offset_m=-1.0), "signalk"),
    ("$IIDPT,,,*6C", NONE, "signalk"),
    ("$IIDPT,001.3,+0.7,*42", Expect("depth", depth_m=1.3, offset_m=0.7), "capture-2010"),
    ("$SDDPT,10.1,-1.5,*62", Expect("depth", depth_m=10.1, offset_m=-1.5), "dpt-arduino"),
    ("$SDDPT,100.7,-1.7,*56", Expect("depth", depth_m=100.7, offset_m=-1.7), "dpt-arduino"),
    # -- DBT ------------------------------------------------------------------------------
    ("$IIDBT,035.53,f,010.83,M,005.85,F*23", Expect("depth", depth_m=10.83), "signalk"),
    ("$IIDBT,432.8,f,,M,,F*1C", Expect("depth", depth_m=131.91744), "signalk"),  # feet only
    ("$IIDBT,,,,,,*52", NONE, "signalk"),
    ("$SDDBT,347.24,f,105.84,M,57.87,F*05", Expect("depth", depth_m=105.84), "capture-bus"),
]

# Real sentences of other types (must be "unknown", not errors of another kind).
OTHER_SENTENCES: list[str] = [
    "$GPGGA,184353.07,1929.045,S,02410.506,E,1,04,2.6,100.00,M,-33.9,M,,0000*6D",  # pynmea2
    "$GPRMC,225446,A,4916.45,N,12311.12,W,000.5,054.7,191194,020.3,E*68",  # pynmea2
    "$GNTXT,01,01,02,ROM BASE 2.01 (75331) Oct 29 2013 13:28:17*44",  # pynmea2
    "$STALK,9C,C1,2A,E5*4A",  # pynmea2 (SeaTalk over NMEA)
    "$YXXDR,A,-64.437,M,N,A,054.454,D,E,C,17.09,C,T-N1052*46",  # pynmea2
    "$IIVLW,03013,N,012.2,N*53",  # capture-2010
    "$IIRMC,220747,A,0906.502,S,14012.560,W,06.9,215,211110,10,E,A*00",  # capture-2010
    "!AIVDM,1,1,,B,177KQJ5000G?tO`K>RA1wUbN0TKH,0*5C",  # cpp-bench (AIS)
]
