"""The NorthStar 2 codec: the protocol doc's frames, round trips, hostile streams, pose maths."""

from __future__ import annotations

import math

import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from drivers import ns2_protocol as p
from drivers.ns2_protocol import FrameDecoder, NorthStarError, Spot, Tlv

ENABLE = bytes.fromhex("aa 05 00 01 03 15 01 01 e0 ff")
DISABLE = bytes.fromhex("aa 04 00 01 02 15 00 e4 ff")


def test_doc_example_frames_are_what_the_codec_sends() -> None:
    assert p.encode_frame(p.set_auto_report_body(True)) == ENABLE
    assert p.encode_frame(p.set_auto_report_body(False)) == DISABLE


def test_doc_example_frames_decode_to_set_params_report_auto() -> None:
    on = p.decode_tlvs(p.decode_frame(ENABLE))
    assert on == (Tlv(p.SET_PARAMS, children=(Tlv(p.REPORT_AUTO, b"\x01"),)),)
    off = p.decode_tlvs(p.decode_frame(DISABLE))
    assert off == (Tlv(p.SET_PARAMS, children=(Tlv(p.REPORT_AUTO, b""),)),)
    # checksum by the doc's formula: 0x10000 - (05 + 00 + 01 + 03 + 15 + 01 + 01)
    assert p.checksum(bytes.fromhex("01 03 15 01 01")) == 0x10000 - 0x20 == 0xFFE0


def test_header_and_escape_bytes_in_length_body_and_checksum_are_escaped() -> None:
    body = bytes([0xAA, 0x55, 0x01])
    frame = p.encode_frame(body)
    assert frame[0] == 0xAA and 0xAA not in frame[1:]
    assert frame[3:7] == bytes([0x55, 0x8A, 0x55, 0x75])
    assert p.decode_frame(frame) == body
    # a body of 0xAA bytes has length 0xAA: the length byte itself is escaped
    long_body = bytes(0xAA)
    assert p.encode_frame(long_body)[1:3] == bytes([0x55, 0x8A])
    assert p.decode_frame(p.encode_frame(long_body)) == long_body


@given(st.binary(max_size=300))
def test_escape_round_trip_and_no_raw_header(data: bytes) -> None:
    esc = p.escape(data)
    assert 0xAA not in esc
    assert p.unescape(esc) == data
    assert len(esc) == len(data) + sum(b in (0xAA, 0x55) for b in data)


@given(st.lists(st.binary(max_size=120), max_size=8), st.data())
def test_frames_round_trip_through_the_streaming_decoder_in_any_chunks(
    bodies: list[bytes], data: st.DataObject
) -> None:
    stream = b"".join(p.encode_frame(b) for b in bodies)
    for b in bodies:
        assert p.decode_frame(p.encode_frame(b)) == b
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    dec = FrameDecoder()
    out: list[bytes] = []
    prev = 0
    for c in [*cuts, len(stream)]:
        out += dec.feed(stream[prev:c])
        prev = c
    assert out == bodies
    assert dec.stats.bad_frames == 0 and dec.stats.frames == len(bodies)


@given(st.lists(st.binary(max_size=40), min_size=1, max_size=6), st.lists(st.binary(max_size=30)))
def test_garbage_between_frames_never_loses_a_real_frame(
    bodies: list[bytes], garbage: list[bytes]
) -> None:
    stream = b""
    for i, b in enumerate(bodies):
        stream += garbage[i] if i < len(garbage) else b""
        stream += p.encode_frame(b)
    out = FrameDecoder().feed(stream)
    it = iter(out)  # the real bodies appear in order (garbage may add a valid frame of its own)
    assert all(any(o == b for o in it) for b in bodies)


def test_skipped_bytes_and_bad_frames_are_counted() -> None:
    good = p.encode_frame(b"\x07\x01\x00")
    bad = bytearray(good)
    bad[-1] ^= 0x01  # checksum
    dec = FrameDecoder()
    assert dec.feed(b"\x00\x11\x22" + bytes(bad) + good) == [b"\x07\x01\x00"]
    assert dec.stats.skipped_bytes == 3
    assert dec.stats.bad_frames == 1
    assert dec.stats.frames == 1


def test_a_frame_cut_by_a_new_header_is_dropped_and_the_next_one_kept() -> None:
    first = p.encode_frame(bytes(range(20)))
    second = p.encode_frame(b"\x19\x02ab")
    dec = FrameDecoder()
    assert dec.feed(first[:9] + second) == [b"\x19\x02ab"]
    assert dec.stats.bad_frames == 1


def test_invalid_escape_and_oversized_length_are_bad_frames() -> None:
    dec = FrameDecoder()
    assert dec.feed(bytes([0xAA, 0x02, 0x00, 0x55, 0x00])) == []
    assert dec.stats.bad_frames == 1
    assert dec.feed(bytes([0xAA, 0xFF, 0xFF])) == []  # 65535 > MAX_BODY
    assert dec.stats.bad_frames == 2
    assert dec.feed(p.encode_frame(b"ok")) == [b"ok"]


@given(st.binary(max_size=400))
@example(bytes.fromhex("d10b 0080 ff7f ffff"))  # x = -32768: the int16 minimum
@settings(max_examples=300)
def test_random_bytes_raise_only_northstar_error(data: bytes) -> None:
    # whatever decodes is canonical: re-encoding gives the same bytes back
    codecs = (
        (p.decode_frame, p.encode_frame),
        (p.decode_tlvs, p.encode_tlvs),
        (p.unescape, p.escape),
        (lambda d: p.decode_spots(Tlv(p.MEAS_SPOT_POSITION, d)), _spot_bytes),
    )
    for decode, encode in codecs:
        try:
            value = decode(data)
        except NorthStarError:
            continue
        assert encode(value) == data
    dec = FrameDecoder()
    for i in range(0, len(data), 7):
        for body in dec.feed(data[i : i + 7]):
            assert len(body) <= p.MAX_BODY


def _spot_bytes(spots: tuple[Spot, ...]) -> bytes:
    return p.spot_position_tlv(spots).value


def test_every_truncation_of_a_frame_is_rejected_and_does_not_block_the_next() -> None:
    body = p.encode_tlvs([p.container(p.REPORT, p.spot_position_tlv([Spot(3025, 0.5, -0.5, 999)]))])
    frame = p.encode_frame(body)
    for n in range(len(frame)):
        with pytest.raises(NorthStarError):
            p.decode_frame(frame[:n])
        dec = FrameDecoder()
        assert dec.feed(frame[:n]) == []
        assert dec.feed(frame) == [body]
    for n in range(len(body)):
        try:
            p.decode_tlvs(body[:n])
        except NorthStarError:
            continue
        assert n == 0  # only the empty prefix is a (empty) TLV list


LEAF_TAGS = st.integers(0, 255).filter(lambda t: t not in p.CONTAINER_TAGS)


def tlv_trees() -> st.SearchStrategy[Tlv]:
    leaves = st.builds(Tlv, LEAF_TAGS, st.binary(max_size=12))
    return st.recursive(
        leaves,
        lambda kids: st.builds(
            lambda tag, ch: Tlv(tag, children=tuple(ch)),
            st.sampled_from(sorted(p.CONTAINER_TAGS)),
            st.lists(kids, max_size=4),
        ),
        max_leaves=12,
    )


@given(st.lists(tlv_trees(), max_size=5))
def test_tlv_round_trip_with_nested_containers(tlvs: list[Tlv]) -> None:
    try:
        body = p.encode_tlvs(tlvs)
    except NorthStarError:
        assume(False)
    assert p.decode_tlvs(body) == tuple(tlvs)
    assert p.decode_tlvs(p.decode_frame(p.encode_frame(body))) == tuple(tlvs)


def test_tlv_value_over_255_bytes_is_refused() -> None:
    with pytest.raises(NorthStarError):
        p.encode_tlvs([Tlv(p.SW_VERSION, bytes(256))])


def test_find_tag_searches_inside_containers() -> None:
    tlvs = (p.container(p.RESPONSE, p.ascii_tlv(p.HW_VERSION, "x"), p.status_tlv(0)),)
    found = p.find_tag(tlvs, p.STATUS)
    assert found is not None and p.decode_status(found) == 0
    assert p.find_tag(tlvs, p.SPOT_ID) is None


spot_coord = st.floats(-1.0, 1.0, allow_nan=False)


@given(
    st.lists(
        st.builds(Spot, st.integers(0, 0xFFFF), spot_coord, spot_coord, st.integers(0, 0xFFFF)),
        max_size=20,
    )
)
def test_spot_positions_round_trip_within_int16_quantization(spots: list[Spot]) -> None:
    tlv = p.spot_position_tlv(spots)
    assert len(tlv.value) == 8 * len(spots)
    back = p.decode_spots(p.decode_tlvs(p.encode_tlvs([tlv]))[0])
    assert [s.id for s in back] == [s.id for s in spots]
    assert [s.magnitude for s in back] == [s.magnitude for s in spots]
    for a, b in zip(back, spots, strict=True):
        assert abs(a.x - b.x) <= 0.5 / 32767 + 1e-12 and abs(a.y - b.y) <= 0.5 / 32767 + 1e-12


def test_spot_ids_and_typed_values() -> None:
    t = p.spot_id_tlv(p.DAEMON_SPOT_IDS)
    assert t.value[:2] == (3025).to_bytes(2, "little")
    assert p.decode_spot_ids(t) == p.DAEMON_SPOT_IDS
    assert p.decode_uint(p.u32(p.SERIAL_BAUDRATE, 115200)) == 115200
    assert p.decode_serial_number(Tlv(p.SERIAL_NUMBER, bytes.fromhex("0102030405aa"))) == (
        "0102030405aa"
    )
    with pytest.raises(NorthStarError):
        p.decode_spot_ids(Tlv(p.SPOT_ID, b"\x01"))
    with pytest.raises(NorthStarError):
        p.spot_position_tlv([Spot(1, 1.5, 0.0, 10)])


def test_pose_formula_on_a_hand_computed_pair() -> None:
    # k at 2.66 m = 77.0777 / 532 * 2.66 = 0.3853885; pair on the x axis centred at 0.1:
    # A = 0.1, B = 0 -> theta = 0; C = 0.2, D = 0 -> x = -0.1 / k, y = 0
    x, y, th = p.pose_from_spots(0.05, 0.0, 0.15, 0.0, 2.66)
    assert th == 0.0
    assert x == pytest.approx(-0.1 / 0.3853885, rel=1e-6) and y == pytest.approx(0.0)
    # pair pointing along -y: A = 0, B = -0.1 -> theta = +pi/2
    _, _, th = p.pose_from_spots(0.0, 0.05, 0.0, -0.05, 2.0)
    assert th == pytest.approx(math.pi / 2)


@given(
    st.floats(-1.5, 1.5),
    st.floats(-1.5, 1.5),
    st.floats(-math.pi + 1e-9, math.pi),
    st.floats(1.5, 3.0),
)
def test_inverse_pose_round_trip(x: float, y: float, theta: float, h: float) -> None:
    spots = p.spots_for_pose(x, y, theta, h)
    assert all(abs(v) <= 1.0 for v in spots)
    xr, yr, thr = p.pose_from_spots(*spots, h)
    assert xr == pytest.approx(x, abs=1e-9) and yr == pytest.approx(y, abs=1e-9)
    assert math.remainder(thr - theta, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_unrepresentable_pose_and_bad_ceiling_raise() -> None:
    with pytest.raises(NorthStarError):
        p.spots_for_pose(10.0, 0.0, 0.0, 2.8)
    with pytest.raises(NorthStarError):
        p.pose_from_spots(0.0, 0.0, 0.1, 0.0, 0.0)
