"""The SCIP 2.0 codec against real URG-04LX bytes, round trips and hostile input."""

from __future__ import annotations

import contextlib
import hashlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import scip
from tests.hokuyo_fixtures import (
    GD_CAPTURES,
    SHA256,
    fixture_path,
    gd_capture,
    session_exchanges,
    session_reply,
)

# ---------------------------------------------------------------- fixtures are what they say


def test_fixtures_are_the_captured_bytes():
    for name, digest in SHA256.items():
        assert hashlib.sha256(fixture_path(name).read_bytes()).hexdigest() == digest, name
    assert sorted(p.name for p in fixture_path("").iterdir()) == sorted(SHA256)


# ---------------------------------------------------------------- primitives


def test_checksums_of_known_lines():
    assert chr(scip.checksum(b"00")) == "P"
    assert chr(scip.checksum(b"99")) == "b"
    assert chr(scip.checksum(b"02")) == "R"
    assert chr(scip.checksum(b"0E")) == "e"
    # time stamp line of the fw 3.1.04 capture: "JUGnD"
    assert chr(scip.checksum(b"JUGn")) == "D"


def test_six_bit_encoding_examples_from_the_specification():
    assert scip.decode_int(b"CB") == 1234
    assert scip.decode_int(b"1Dh") == 5432
    assert scip.encode_int(1234, 2) == b"CB"
    assert scip.encode_int(5432, 3) == b"1Dh"
    assert scip.decode_int(b"JUGn") == 6968830
    assert scip.encode_int(0, 4) == b"0000"


def test_encoding_out_of_range_or_bad_characters_raises():
    with pytest.raises(scip.ScipError):
        scip.encode_int(64**2, 2)
    with pytest.raises(scip.ScipError):
        scip.encode_int(-1, 3)
    with pytest.raises(scip.ScipError):
        scip.decode_int(b"0p")
    with pytest.raises(scip.ScipError):
        scip.decode_int(b"")
    with pytest.raises(scip.ScipError):
        scip.decode_ints(b"0000", 3)
    with pytest.raises(scip.ScipError):
        scip.decode_ints(b"00/", 3)


@given(st.integers(1, 4).flatmap(lambda w: st.tuples(st.just(w), st.integers(0, 64**w - 1))))
def test_int_round_trip(width_value):
    width, value = width_value
    chars = scip.encode_int(value, width)
    assert len(chars) == width
    assert all(0x30 <= c <= 0x6F for c in chars)
    assert scip.decode_int(chars) == value


@given(
    st.integers(2, 3).flatmap(
        lambda w: st.tuples(st.just(w), st.lists(st.integers(0, 64**w - 1), max_size=800))
    )
)
def test_array_round_trip_agrees_with_scalar_encoding(width_values):
    width, values = width_values
    chars = scip.encode_ints(values, width)
    assert chars == b"".join(scip.encode_int(v, width) for v in values)
    np.testing.assert_array_equal(scip.decode_ints(chars, width), np.array(values, np.int64))


# ---------------------------------------------------------------- real GD captures


@pytest.mark.parametrize("stem", GD_CAPTURES)
def test_real_gd_capture_decodes_exactly(stem):
    raw, expected = gd_capture(stem)
    scan = scip.parse_scan(raw)
    assert scan.command == "GD"
    assert (scan.first_step, scan.last_step, scan.cluster) == (44, 725, 1)
    assert scan.timestamp_ms == expected["timestamp_ms"]
    assert scan.ranges_mm.dtype == np.int64
    assert scan.ranges_mm.tolist() == expected["ranges_mm"]
    assert scan.remaining is None


def test_capture_expectations_hold_known_values():
    _, fw31 = gd_capture(GD_CAPTURES[0])
    _, ug01 = gd_capture(GD_CAPTURES[1])
    assert fw31["timestamp_ms"] == 6968830 and fw31["ranges_mm"][:3] == [392, 392, 391]
    assert ug01["timestamp_ms"] == 11149560
    assert len(fw31["ranges_mm"]) == len(ug01["ranges_mm"]) == 682


@pytest.mark.parametrize("stem", GD_CAPTURES)
def test_encoder_rebuilds_the_real_capture_byte_for_byte(stem):
    raw, expected = gd_capture(stem)
    request = scip.parse_scan_command(b"GD0044072501")
    assert scip.encode_scan_reply(request, expected["timestamp_ms"], expected["ranges_mm"]) == raw


@pytest.mark.parametrize("stem", GD_CAPTURES)
def test_every_truncation_of_a_capture_is_rejected(stem):
    raw, _ = gd_capture(stem)
    for cut in range(len(raw) - 1):
        with pytest.raises(scip.ScipError):
            scip.parse_scan(raw[:cut])


def test_any_single_changed_byte_in_a_data_line_is_rejected():
    raw, _ = gd_capture(GD_CAPTURES[0])
    data_start = raw.index(b"\n", raw.index(b"00P\n") + 4) + 1
    for pos in range(data_start, len(raw) - 2):
        if raw[pos] == 0x0A:
            continue
        damaged = raw[:pos] + bytes((raw[pos] ^ 0x01,)) + raw[pos + 1 :]
        with pytest.raises(scip.ScipError):
            scip.parse_scan(damaged)


def test_failure_status_raises_status_error_with_code():
    with pytest.raises(scip.ScipStatusError) as info:
        scip.parse_scan(b"GD0044072501\n10Q\n\n")
    assert info.value.status == "10"


# ---------------------------------------------------------------- the recorded session


def test_session_version_reply():
    raw = session_reply(b"VV\n")
    v = scip.ScipVersion.from_reply(raw)
    assert v == scip.ScipVersion(
        vendor="Hokuyo Automatic Co.,Ltd.",
        product="SOKUIKI Sensor URG-04LX",
        firmware="3.1.04(02/Aug./2007)",
        protocol="SCIP 2.0",
        serial="H0706400",
    )
    assert v.to_reply() == raw


def test_session_parameters_reply():
    raw = session_reply(b"PP\n")
    p = scip.ScipParameters.from_reply(raw)
    assert (p.dmin_mm, p.dmax_mm, p.ares, p.amin, p.amax, p.afrt, p.scan_rpm) == (
        20,
        5600,
        1024,
        44,
        725,
        384,
        600,
    )
    assert p.model == "URG-04LX(Hokuyo Automatic Co.,Ltd.)"
    assert p.scan_period_s == pytest.approx(0.1)
    assert p.to_reply() == raw


@pytest.mark.parametrize(("index", "time_ms"), [(0, 0x6A5404), (1, 0x6A55F8)])
def test_session_status_reply(index, time_ms):
    raw = session_reply(b"II\n", index)
    s = scip.ScipStatusInfo.from_reply(raw)
    assert s.laser_on is True
    assert s.time_ms == time_ms
    assert s.measurement_mode == "CLASSIC"
    assert s.sensor_status == "Sensor works well."
    assert s.scan_speed == "Initial(600[rpm])<-Default setting by user"
    assert s.bit_rate == "19200[bps]<-Default setting by user"
    assert s.to_reply() == raw


def test_session_statuses():
    statuses = [scip.split_reply(dev).status for _, dev in session_exchanges()]
    assert statuses == ["00", "00", "00", "00", "02", "03", "00", "00", "00", "00"]
    assert scip.encode_reply(b"BM", "02") == session_reply(b"BM\n")
    assert scip.encode_reply(b"CR00", "03") == session_reply(b"CR00\n")


def test_session_gd_reply_is_the_capture():
    raw, _ = gd_capture(GD_CAPTURES[0])
    assert session_reply(b"GD0044072501\n") == raw


def test_scip11_answer_and_bad_status_lines():
    assert scip.split_reply(b"SCIP2.0\n0\n\n").status == "0"
    assert scip.split_reply(b"SCIP2.0\n0Ee\n\n").status == "0E"
    for bad in (b"VV\n00Q\n\n", b"VV\n00\n\n", b"VV\n00P\n", b"\n00P\n\n", b"VV\n\n"):
        with pytest.raises(scip.ScipError):
            scip.split_reply(bad)


def test_field_with_bad_checksum_is_rejected():
    raw = session_reply(b"VV\n").replace(b";[\nPROD", b";Z\nPROD")
    with pytest.raises(scip.ScipError):
        scip.ScipVersion.from_reply(raw)


def test_missing_field_is_rejected():
    raw = session_reply(b"PP\n")
    without_afrt = b"".join(line for line in raw.splitlines(keepends=True) if b"AFRT" not in line)
    with pytest.raises(scip.ScipError, match="AFRT"):
        scip.ScipParameters.from_reply(without_afrt)


# ---------------------------------------------------------------- whole-frame round trips

_ascii_text = st.text(st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=40)


@given(st.tuples(*([_ascii_text] * 5)))
def test_version_reply_round_trip(texts):
    v = scip.ScipVersion(*texts)
    assert scip.ScipVersion.from_reply(v.to_reply()) == v


@given(
    st.builds(
        scip.ScipParameters,
        _ascii_text,
        *([st.integers(0, 10**6)] * 7),
    )
)
def test_parameters_reply_round_trip(p):
    assert scip.ScipParameters.from_reply(p.to_reply()) == p


@st.composite
def scan_requests(draw):
    command = draw(st.sampled_from(["GD", "GS", "MD", "MS"]))
    first = draw(st.integers(0, 768))
    last = draw(st.integers(first, 768))
    cluster = draw(st.integers(0, 99))
    continuous = command in ("MD", "MS")
    return scip.ScanCommand(
        command,
        first,
        last,
        cluster,
        draw(st.integers(0, 9)) if continuous else None,
        draw(st.integers(0, 99)) if continuous else None,
    )


@given(scan_requests())
def test_scan_command_round_trip(request):
    assert scip.parse_scan_command(request.encode()) == request


@settings(max_examples=60)
@given(scan_requests(), st.integers(0, scip.TIMESTAMP_MODULUS - 1), st.data())
def test_scan_reply_round_trip(request, stamp, data):
    top = 64**request.width - 1
    ranges = data.draw(
        st.lists(st.integers(0, top), min_size=request.n_values, max_size=request.n_values)
    )
    frame = scip.encode_scan_reply(request, stamp, ranges)
    lines = frame.split(b"\n")
    assert all(len(line) <= scip.BLOCK_SIZE + 1 for line in lines[3:])
    scan = scip.parse_scan(frame)
    assert scan.timestamp_ms == stamp
    assert scan.ranges_mm.tolist() == ranges
    assert (scan.first_step, scan.last_step, scan.cluster) == (
        request.first_step,
        request.last_step,
        request.cluster,
    )
    assert scan.remaining == request.count


# ---------------------------------------------------------------- hostile input

_parsers = [
    scip.parse_scan,
    scip.split_reply,
    scip.ScipVersion.from_reply,
    scip.ScipParameters.from_reply,
    scip.ScipStatusInfo.from_reply,
]


@settings(max_examples=300)
@given(st.binary(max_size=300))
def test_random_bytes_raise_only_scip_error(blob):
    for parse in _parsers:
        with contextlib.suppress(scip.ScipError):
            parse(blob)


@settings(max_examples=200)
@given(st.data())
def test_mutated_real_replies_raise_only_scip_error(data):
    raw = data.draw(st.sampled_from([dev for _, dev in session_exchanges()]))
    pos = data.draw(st.integers(0, len(raw) - 1))
    junk = data.draw(st.binary(max_size=8))
    mutated = raw[:pos] + junk + raw[pos + data.draw(st.integers(0, 8)) :]
    for parse in _parsers:
        with contextlib.suppress(scip.ScipError):
            parse(mutated)
