"""Framing and parsing: the real-world corpus, every error kind, and property-based fuzzing."""

from __future__ import annotations

import contextlib
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pynmeagps import NMEAReader

from companiond.geo import KMH_M_S, KNOT_M_S
from companiond.sensors.nmea import (
    MAX_LINE_BYTES,
    LineFramer,
    NmeaError,
    checksum,
    parse_sentence,
    with_checksum,
)
from companiond.sensors.readings import Depth, WaterSpeed, Wind
from tests.sensors.corpus import CORPUS, OTHER_SENTENCES, Expect

T, PORT = 123.5, "weathershield"


def _check(reading: object, exp: Expect) -> None:
    if exp.kind == "none":
        assert reading is None
        return
    if exp.kind == "wind":
        assert isinstance(reading, Wind)
        assert exp.angle_deg is not None
        assert exp.speed_m_s is not None
        assert math.degrees(reading.angle_rad) == pytest.approx(exp.angle_deg % 360.0)
        assert 0.0 <= reading.angle_rad < 2 * math.pi
        assert reading.speed_m_s == pytest.approx(exp.speed_m_s)
        assert reading.reference == exp.reference
    elif exp.kind == "water":
        assert isinstance(reading, WaterSpeed)
        assert reading.longitudinal_m_s == pytest.approx(exp.longitudinal_m_s)
        if exp.transverse_absent:
            assert reading.transverse_m_s is None
            assert reading.sentence == "VHW"
        else:
            assert reading.transverse_m_s == pytest.approx(exp.transverse_m_s)
            assert reading.sentence == "VBW"
    else:
        assert isinstance(reading, Depth)
        assert reading.depth_m == pytest.approx(exp.depth_m)
        if exp.offset_m is not None:
            assert reading.offset_m == pytest.approx(exp.offset_m)
    assert reading.t == T
    assert reading.port == PORT


@pytest.mark.parametrize(("sentence", "expect", "source"), CORPUS, ids=[c[0] for c in CORPUS])
def test_corpus_parses(sentence: str, expect: Expect, source: str) -> None:
    body, given_cs = sentence[1:].split("*")
    assert checksum(body) == int(given_cs, 16), f"corpus entry from {source} is mistyped"
    _check(parse_sentence(sentence, T, PORT), expect)
    # Bytes with each terminator parse the same as the str.
    for end in (b"", b"\r\n", b"\n"):
        _check(parse_sentence(sentence.encode() + end, T, PORT), expect)


_UNITS = {"N": KNOT_M_S, "M": 1.0, "K": KMH_M_S}


@pytest.mark.parametrize(("sentence", "expect", "source"), CORPUS, ids=[c[0] for c in CORPUS])
def test_corpus_agrees_with_pynmeagps(sentence: str, expect: Expect, source: str) -> None:
    """An independent, maintained parser reads the same numbers from each sentence."""
    msg = NMEAReader.parse(sentence)
    ours = parse_sentence(sentence, T, PORT)
    if isinstance(ours, Wind):
        assert math.degrees(ours.angle_rad) == pytest.approx(float(msg.angle) % 360.0)
        assert ours.speed_m_s == pytest.approx(float(msg.speed) * _UNITS[msg.speedu])
        assert ours.reference == msg.reference
    elif isinstance(ours, WaterSpeed) and ours.sentence == "VBW":
        assert ours.longitudinal_m_s == pytest.approx(float(msg.longwaterspd) * KNOT_M_S)
        assert ours.transverse_m_s == pytest.approx(float(msg.transwaterspd) * KNOT_M_S)
    elif isinstance(ours, WaterSpeed):
        assert ours.longitudinal_m_s == pytest.approx(float(msg.spdN) * KNOT_M_S)
    elif isinstance(ours, Depth) and msg.msgID == "DPT":
        assert ours.depth_m == pytest.approx(float(msg.depth))
    elif isinstance(ours, Depth) and msg.depthm != "":
        assert ours.depth_m == pytest.approx(float(msg.depthm))


@pytest.mark.parametrize("sentence", OTHER_SENTENCES)
def test_other_real_sentences_are_unknown(sentence: str) -> None:
    with pytest.raises(NmeaError) as e:
        parse_sentence(sentence, T, PORT)
    assert e.value.kind == "unknown"


def test_statute_miles_and_lowercase_checksum() -> None:
    w = parse_sentence(with_checksum("WIMWV,90.0,R,10.0,S,A"), T, PORT)
    assert isinstance(w, Wind)
    assert w.speed_m_s == pytest.approx(4.4704)  # 10 mph, exact by definition
    # Some talkers send the checksum's hex digits in lower case.
    assert isinstance(parse_sentence("$IIMWV,074,T,05.85,N,A*2e", T, PORT), Wind)


def test_any_talker_id() -> None:
    for talker in ("WI", "II", "YX", "VW", "SD", "GP", "CC", "A1"):
        r = parse_sentence(with_checksum(f"{talker}DPT,3.5,0.2"), T, PORT)
        assert isinstance(r, Depth)
        assert r.depth_m == 3.5


def test_void_status_means_no_data() -> None:
    assert parse_sentence(with_checksum("WIMWV,214.8,R,0.1,K,V"), T, PORT) is None
    assert parse_sentence(with_checksum("VWVBW,1.0,0.2,V,,,V"), T, PORT) is None
    assert parse_sentence(with_checksum("WIMWV,,R,,N,A"), T, PORT) is None
    assert parse_sentence(with_checksum("SDDPT,,0.3"), T, PORT) is None


def test_vhw_km_h_when_knots_empty_and_vbw_without_transverse() -> None:
    r = parse_sentence(with_checksum("VWVHW,,T,,M,,N,7.2,K"), T, PORT)
    assert isinstance(r, WaterSpeed)
    assert r.longitudinal_m_s == pytest.approx(2.0)
    r = parse_sentence(with_checksum("VWVBW,2.0,,A,,,V"), T, PORT)
    assert isinstance(r, WaterSpeed)
    assert r.longitudinal_m_s == pytest.approx(2.0 * KNOT_M_S)
    assert r.transverse_m_s is None


def test_dbt_falls_back_to_fathoms() -> None:
    r = parse_sentence(with_checksum("SDDBT,,f,,M,2.0,F"), T, PORT)
    assert isinstance(r, Depth)
    assert r.depth_m == pytest.approx(3.6576)


BAD: list[tuple[bytes | str, str]] = [
    ("$WIMWV,214.8,R,0.1,K,A*29", "checksum"),
    ("$WIMWV,214.8,R,0.1,K,A", "checksum"),
    ("$WIMWV,214.8,R,0.1,K,A*2", "checksum"),
    ("$WIMWV,214.8,R,0.1,K,A*ZZ", "checksum"),
    ("$WIMWV,214.8,R,0.1,K,A*28*28", "checksum"),
    (with_checksum("GPGGA,1,2,3"), "unknown"),
    (with_checksum("PGRME,15.0,M,45.0,M,25.0,M"), "unknown"),
    (with_checksum("MWV,1,R,1,N,A"), "unknown"),
    (with_checksum("WIMWVX,1,R,1,N,A"), "unknown"),
    (b"$WIMWV,214.8,R,0.1,K,A*28\xb0", "non_ascii"),
    (b"$WIMWV,214\xb08,R,0.1,K,A*28", "non_ascii"),
    ("$WIMWV,214.8°,R,0.1,K,A*28", "non_ascii"),
    ("$" + "A" * MAX_LINE_BYTES, "overlong"),
    (b"$" + b"A" * MAX_LINE_BYTES, "overlong"),
    ("", "malformed"),
    ("WIMWV,214.8,R,0.1,K,A*28", "malformed"),
    (with_checksum("WIMWV,nan,R,0.1,K,A"), "malformed"),
    (with_checksum("WIMWV,inf,R,0.1,K,A"), "malformed"),
    (with_checksum("WIMWV,1e2,R,0.1,K,A"), "malformed"),
    (with_checksum("WIMWV,1_0,R,0.1,K,A"), "malformed"),
    (with_checksum("WIMWV,400,R,0.1,K,A"), "malformed"),
    (with_checksum("WIMWV,-361,R,0.1,K,A"), "malformed"),
    (with_checksum("WIMWV,10,R,-0.1,K,A"), "malformed"),
    (with_checksum("WIMWV,10,R,0.1,X,A"), "malformed"),
    (with_checksum("WIMWV,10,X,0.1,K,A"), "malformed"),
    (with_checksum("WIMWV,10,R,0.1,K,Q"), "malformed"),
    (with_checksum("WIMWV,10,R,0.1"), "malformed"),
    (with_checksum("IIVWR,063,X,04.6,N,,,,"), "malformed"),
    (with_checksum("IIVWR,190,L,04.6,N,,,,"), "malformed"),
    (with_checksum("IIVWR,063,L,-4.6,N,,,,"), "malformed"),
    (with_checksum("IIVWT,063"), "malformed"),
    (with_checksum("IIMWD,046.,M,046.,M,10.1,N,,"), "malformed"),
    (with_checksum("IIMWD,400,T,046.,M,10.1,N,,"), "malformed"),
    (with_checksum("IIMWD,046.,T,046."), "malformed"),
    (with_checksum("SDDBS,1,f"), "malformed"),
    (with_checksum("SDDBK,-1,f,,M,,F"), "malformed"),
    (with_checksum("WIMWV,10,R,900,M,A"), "malformed"),
    (with_checksum("VWVBW,1.0,0.2,X"), "malformed"),
    (with_checksum("VWVBW,1.0"), "malformed"),
    (with_checksum("VWVBW,abc,0.2,A"), "malformed"),
    (with_checksum("VWVHW,,T,,M"), "malformed"),
    (with_checksum("VWVHW,,T,,M,-3.0,N,,K"), "malformed"),  # VHW has no sign
    (with_checksum("VWVHW,,T,,M,,N,-5.4,K"), "malformed"),
    # The longest number a 256-byte line holds is finite, and far past plausible.
    (with_checksum("VWVHW,,T,,M,,N," + "9" * 200 + ",K"), "malformed"),
    (with_checksum("WIVWR,063,L,,N,,M," + "9" * 200 + ",K"), "malformed"),
    (with_checksum("WIVWR,063,L,,N,,M,inf,K"), "malformed"),
    (with_checksum("SDDPT,-3.0,0.0"), "malformed"),
    (with_checksum("SDDPT,3.0,500"), "malformed"),
    (with_checksum("SDDPT,99999,0"), "malformed"),
    (with_checksum("SDDBT,1,f"), "malformed"),
]


@pytest.mark.parametrize(("line", "kind"), BAD, ids=[repr(b[0])[:40] for b in BAD])
def test_bad_lines_raise_declared_kind(line: bytes | str, kind: str) -> None:
    with pytest.raises(NmeaError) as e:
        parse_sentence(line, T, PORT)
    assert e.value.kind == kind
    assert str(e.value)  # a message for people


# -- framing ---------------------------------------------------------------------------------

S1 = b"$WIMWV,214.8,R,0.1,K,A*28"
S2 = b"$IIDPT,4.1,0.0*45"


def test_framer_terminators_and_split_reads() -> None:
    f = LineFramer()
    stream = S1 + b"\r\n" + S2 + b"\n" + S1 + b"\r" + S2 + b"\r\n"
    out: list[bytes] = []
    for i in range(len(stream)):  # one byte per read: the worst a UART does
        out += f.feed(stream[i : i + 1])
    assert out == [S1, S2, S1, S2]


def test_framer_keeps_a_partial_line_until_its_end() -> None:
    f = LineFramer()
    assert f.feed(S1[:10]) == []
    assert f.feed(S1[10:]) == []
    assert f.feed(b"\r\n") == [S1]


def test_framer_drops_leading_garbage_and_reboot_halves() -> None:
    f = LineFramer()
    out = f.feed(b"\x00\xff noise " + S1 + b"\r\n")
    assert out == [S1]
    assert f.garbage_bytes == 9
    # An instrument rebooted mid-sentence: the half before the fresh '$' is noise.
    out = f.feed(b"$WIMWV,21" + S1 + b"\r\n" + b"junk only\r\n")
    assert out == [S1]
    assert f.cut_short == 1  # that half was a sentence lost, counted; the noise was not
    # Cut across two reads (the fuzzer's `$WIMWV,999…` then a whole sentence), and twice.
    cut: list[int] = []
    f = LineFramer(on_cut_short=cut.append)
    assert f.feed(b"$WIMWV," + b"9" * 120) == []
    assert f.feed(b"$IIDPT,4.1" + S2 + b"\r\n") == [S2]
    assert f.cut_short == 2
    assert cut == [127, 10]


def test_framer_caps_lines_and_recovers() -> None:
    seen: list[int] = []
    f = LineFramer(on_overlong=seen.append)
    long_line = b"$" + b"X" * 300
    out = f.feed(long_line + b"\r\n" + S1 + b"\r\n")
    assert out == [S1]
    assert f.overlong == 1
    # A runaway line with no end, across many reads, is counted once and skipped.
    assert f.feed(b"$GPTXT," + b"Y" * 100) == []
    for _ in range(20):
        assert f.feed(b"Y" * 100) == []
    assert f.feed(b"tail\r\n" + S2 + b"\r\n") == [S2]
    assert f.overlong == 2
    assert len(seen) == 2
    exact = b"$" + b"Z" * (MAX_LINE_BYTES - 1)
    assert f.feed(exact + b"\n") == [exact]


def test_framer_reset_forgets_partial_line() -> None:
    f = LineFramer()
    f.feed(b"$WIMWV,214")
    f.reset()
    assert f.feed(b".8,R,0.1,K,A*28\r\n") == []


# -- property-based fuzzing ------------------------------------------------------------------


@settings(max_examples=400, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=20))
def test_fuzz_framing_and_parsing_arbitrary_bytes(chunks: list[bytes]) -> None:
    f = LineFramer()
    for chunk in chunks:
        for line in f.feed(chunk):
            assert len(line) <= MAX_LINE_BYTES
            assert line[:1] in (b"$", b"!")
            with contextlib.suppress(NmeaError):
                parse_sentence(line, T, PORT)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=400), st.text(max_size=400)))
def test_fuzz_parse_any_input(line: bytes | str) -> None:
    kind = "none"
    try:
        parse_sentence(line, T, PORT)
    except NmeaError as e:
        kind = e.kind
    assert kind in ("none", "checksum", "unknown", "overlong", "non_ascii", "malformed")


_FIELD = st.one_of(
    st.text(alphabet="0123456789.-+ARTKMNSVfFeE", max_size=8),
    st.sampled_from(["", "nan", "inf", "-0", "1e309", "360.0", "99999999", "A", "V", "R"]),
    st.text(
        alphabet=st.characters(min_codepoint=32, max_codepoint=126, exclude_characters="$!*,"),
        max_size=6,
    ),
)


@settings(max_examples=1500, deadline=None)
@given(
    # Any talker but P, which marks proprietary sentences.
    st.text(alphabet="ABCDEFGHIJKLMNOQRSTUVWXYZ0123456789", min_size=2, max_size=2),
    st.sampled_from(["MWV", "VBW", "VHW", "DPT", "DBT"]),
    st.lists(_FIELD, max_size=12),
)
def test_fuzz_valid_checksum_reaches_every_handler(
    talker: str, kind: str, fields: list[str]
) -> None:
    """With a correct checksum the fuzz gets past framing into each sentence's field parser."""
    line = with_checksum(",".join([talker + kind, *fields]))
    try:
        r = parse_sentence(line, T, PORT)
    except NmeaError as e:
        kind = e.kind
    else:
        kind = "ok"
    assert kind in ("ok", "malformed", "overlong")
    if kind != "ok":
        return
    if r is None:
        return
    for a in ("angle_rad", "speed_m_s", "longitudinal_m_s", "depth_m"):
        v = getattr(r, a, None)
        if isinstance(v, float):
            assert math.isfinite(v)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.sampled_from([S1, S2, with_checksum("VWVBW,1.2,0.1,A,,,V").encode()]), max_size=15),
    st.lists(st.sampled_from([b"\r\n", b"\n", b"\r"]), min_size=15, max_size=15),
    st.lists(st.integers(min_value=1, max_value=40), min_size=1, max_size=50),
)
def test_framer_returns_exactly_the_sentences_sent(
    sentences: list[bytes], ends: list[bytes], cuts: list[int]
) -> None:
    stream = b"".join(s + e for s, e in zip(sentences, ends, strict=False))
    f = LineFramer()
    out: list[bytes] = []
    i = 0
    for n in cuts * (len(stream) // max(1, sum(cuts)) + 1):
        out += f.feed(stream[i : i + n])
        i += n
        if i >= len(stream):
            break
    out += f.feed(stream[i:])
    assert out == sentences


@pytest.mark.parametrize(
    ("body", "angle_deg"),
    [
        ("WIMWV,-12.0,R,5.0,M,A", 348.0),  # port side sent negative by some gateways
        ("02MWV,327.6,R,1.89,N", 327.6),  # no status field (NMEA < 2.0, n2kd)
        ("WIMWV,45.0,R,5.0,M,", 45.0),  # an empty status
    ],
)
def test_mwv_dialects_are_read(body: str, angle_deg: float) -> None:
    w = parse_sentence(with_checksum(body) + " ", T, PORT)  # and a space after the checksum
    assert isinstance(w, Wind)
    assert math.degrees(w.angle_rad) == pytest.approx(angle_deg)
    assert w.sentence == "MWV"


def test_vwr_vwt_mwd_dbs_dbk_map_to_readings() -> None:
    vwr = parse_sentence("$IIVWR,063,L,04.6,N,,,,*78", T, PORT)
    assert isinstance(vwr, Wind)
    assert (vwr.reference, vwr.sentence) == ("R", "VWR")
    assert math.degrees(vwr.angle_rad) == pytest.approx(297.0)  # 63° off the port bow
    assert vwr.speed_m_s == pytest.approx(4.6 * KNOT_M_S)
    vwt = parse_sentence(with_checksum("IIVWT,030.,R,10.1,N,05.2,M,018.7,K"), T, PORT)
    assert isinstance(vwt, Wind)
    assert (vwt.reference, vwt.speed_m_s) == ("T", 5.2)  # m/s preferred: no conversion
    mwd = parse_sentence("$WIMWD,125.3,T,124.6,M,5.6,N,2.9,M*56", T, PORT)
    assert isinstance(mwd, Wind)
    assert (mwd.reference, mwd.speed_m_s) == ("N", 2.9)
    assert math.degrees(mwd.angle_rad) == pytest.approx(125.3)
    dbs = parse_sentence("$23DBS,01.9,f,0.58,M,00.3,F*21", T, PORT)
    assert isinstance(dbs, Depth)
    assert (dbs.depth_m, dbs.datum, dbs.sentence) == (0.58, "surface", "DBS")
    dbk = parse_sentence(with_checksum("IIDBK,035.53,f,,M,,F"), T, PORT)
    assert isinstance(dbk, Depth)
    assert dbk.datum == "keel"
    assert dbk.depth_m == pytest.approx(35.53 * 0.3048)  # feet when metres are empty
