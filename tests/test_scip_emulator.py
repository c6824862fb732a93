"""The URG-04LX emulator over a real pty, checked against the recorded device bytes."""

from __future__ import annotations

import errno
import itertools
import os
import select
import time

import numpy as np
import pytest

from drivers import scip
from drivers.sim.scip_emulator import ScipEmulator, default_scan_mm
from tests.hokuyo_fixtures import GD_CAPTURES, PtyClient, gd_capture, session_reply


@pytest.fixture
def emulator():
    em = ScipEmulator()
    yield em
    em.close()


@pytest.fixture
def client(emulator):
    with PtyClient(emulator.device_path) as c:
        yield c


def _assert_hung_up(fd: int) -> None:
    """The far end of the pty is gone: reading gives EIO or end of file."""
    readable, _, _ = select.select([fd], [], [], 1.0)
    assert readable
    try:
        data = os.read(fd, 100)
    except OSError as exc:
        assert exc.errno == errno.EIO
    else:
        assert data == b""


def _replies(blob: bytes) -> list[bytes]:
    return [part + b"\n\n" for part in blob.split(b"\n\n")[:-1]]


def test_identity_replies_are_byte_exact_with_the_session():
    clock = iter([0x6A5404, 0x6A55F8])
    with (
        ScipEmulator(clock_ms=lambda: next(clock), laser_on=True) as em,
        PtyClient(em.device_path) as c,
    ):
        assert c.ask(b"VV") == session_reply(b"VV\n")
        assert c.ask(b"PP") == session_reply(b"PP\n")
        assert c.ask(b"II") == session_reply(b"II\n", 0)
        assert c.ask(b"BM") == session_reply(b"BM\n")
        assert c.ask(b"CR00") == session_reply(b"CR00\n")
        assert c.ask(b"II") == session_reply(b"II\n", 1)


def test_gd_reply_is_byte_exact_with_the_capture():
    raw, expected = gd_capture(GD_CAPTURES[0])
    ranges = np.array(expected["ranges_mm"])
    with (
        ScipEmulator(lambda: (ranges, expected["timestamp_ms"]), laser_on=True) as em,
        PtyClient(em.device_path) as c,
    ):
        assert c.ask(b"GD0044072501") == raw


def test_default_scene_is_the_real_capture():
    _, expected = gd_capture(GD_CAPTURES[0])
    assert default_scan_mm().tolist() == expected["ranges_mm"]


def test_scip2_bm_qt_rs_and_unknown(client):
    assert client.ask(b"SCIP2.0") == b"SCIP2.0\n0Ee\n\n"
    assert client.ask(b"BM") == b"BM\n00P\n\n"
    assert client.ask(b"BM") == b"BM\n02R\n\n"
    assert client.ask(b"QT") == b"QT\n00P\n\n"
    assert client.ask(b"BM") == b"BM\n00P\n\n"
    assert client.ask(b"RS") == b"RS\n00P\n\n"
    assert client.ask(b"XY12") == b"XY12\n0Ee\n\n"
    assert client.ask(b"VV;tag") == session_reply(b"VV\n").replace(b"VV\n", b"VV;tag\n", 1)


def test_gd_needs_the_laser_and_valid_parameters(client):
    assert client.ask(b"GD0044072501") == b"GD0044072501\n10Q\n\n"
    client.ask(b"BM")
    assert client.ask(b"GDx044072501") == scip.encode_reply(b"GDx044072501", "01")
    assert client.ask(b"GD0044o72501") == scip.encode_reply(b"GD0044o72501", "02")
    assert client.ask(b"GD00440725") == scip.encode_reply(b"GD00440725", "03")
    assert client.ask(b"GD0044099901") == scip.encode_reply(b"GD0044099901", "04")
    assert client.ask(b"GD0400030001") == scip.encode_reply(b"GD0400030001", "05")
    assert client.ask(b"MD0044072501x00") == scip.encode_reply(b"MD0044072501x00", "06")
    assert client.ask(b"MD00440725010x0") == scip.encode_reply(b"MD00440725010x0", "07")


def test_gd_answers_at_the_next_mirror_turn(client, emulator):
    client.ask(b"BM")
    stamps = []
    t0 = time.monotonic()
    for _ in range(3):
        stamps.append(scip.parse_scan(client.ask(b"GD0044072501")).timestamp_ms)
    elapsed = time.monotonic() - t0
    assert 0.2 <= elapsed <= 0.45
    assert [b - a for a, b in itertools.pairwise(stamps)] == [100, 100]


def test_gs_with_clustering_sends_two_char_group_minima(client):
    client.ask(b"BM")
    scan = scip.parse_scan(client.ask(b"GS0044005303"))
    full = default_scan_mm()[:10]
    groups = [full[0:3], full[3:6], full[6:9], full[9:10]]
    assert scan.ranges_mm.tolist() == [int(g[g > 19].min()) for g in groups]
    raw = client.ask(b"GS0000000102")
    assert scip.parse_scan(raw).ranges_mm.tolist() == [1]


def test_md_finite_stream(client, emulator):
    t0 = time.monotonic()
    blob = client.ask(b"MD0044072501003", n=4, timeout_s=2.0)
    elapsed = time.monotonic() - t0
    ack, *scans = _replies(blob)
    assert ack == b"MD0044072501003\n00P\n\n"
    decoded = [scip.parse_scan(s) for s in scans]
    assert [s.remaining for s in decoded] == [2, 1, 0]
    assert [s[:16] for s in scans] == [b"MD0044072501%03d\n" % n for n in (2, 1, 0)]
    assert all(s.split(b"\n")[1] == b"99b" for s in scans)
    for s in decoded:
        np.testing.assert_array_equal(s.ranges_mm, default_scan_mm())
    stamps = [s.timestamp_ms for s in decoded]
    assert [b - a for a, b in itertools.pairwise(stamps)] == [100, 100]
    assert 0.2 <= elapsed <= 0.5
    assert b"LASR:OFF" in client.ask(b"II")


def test_md_interval_skips_turns_and_qt_stops(client):
    blob = client.ask(b"MS0044072501100", n=3, timeout_s=2.0)
    ack, *scans = _replies(blob)
    assert ack == b"MS0044072501100\n00P\n\n"
    stamps = [scip.parse_scan(s).timestamp_ms for s in scans]
    assert stamps[1] - stamps[0] == 200
    assert all(scip.parse_scan(s).remaining == 0 for s in scans)
    client.send(b"QT\n")
    tail = client.read_replies(1, timeout_s=1.0)
    while not tail.endswith(b"QT\n00P\n\n"):
        tail += client.read_replies(1, timeout_s=1.0)
    time.sleep(0.35)
    assert client.ask(b"VV") == session_reply(b"VV\n")


def test_custom_scan_source_with_error_codes():
    ranges = np.arange(682, dtype=np.int64) * 7 % 5000
    ranges[:5] = [0, 1, 16, 19, 20]
    stamp = scip.TIMESTAMP_MODULUS + 1234
    with (
        ScipEmulator(lambda: (ranges, stamp), laser_on=True) as em,
        PtyClient(em.device_path) as c,
    ):
        scan = scip.parse_scan(c.ask(b"GD0044072501"))
    np.testing.assert_array_equal(scan.ranges_mm, ranges)
    assert scan.timestamp_ms == 1234


def test_garbage_never_stops_the_emulator(client):
    rng = np.random.default_rng(7)
    for _ in range(20):
        client.send(rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
    client.send(b"\n" + b"Z" * 1000 + b"\n\r\n")
    time.sleep(0.2)
    os.read(client.fd, 1 << 20)
    assert client.ask(b"VV") == session_reply(b"VV\n")


def test_fault_hooks(client, emulator):
    client.ask(b"BM")
    emulator.corrupt_next_scans(1)
    with pytest.raises(scip.ScipError, match="checksum"):
        scip.parse_scan(client.ask(b"GD0044072501"))
    assert scip.parse_scan(client.ask(b"GD0044072501")).ranges_mm.size == 682
    emulator.inject(b"noise\xff\n")
    readable, _, _ = select.select([client.fd], [], [], 1.0)
    assert readable
    time.sleep(0.05)
    assert os.read(client.fd, 100) == b"noise\xff\n"


def test_received_log(client, emulator):
    client.ask(b"VV")
    client.ask(b"QT")
    assert emulator.received == [b"VV", b"QT"]


def test_unplug_and_replug_keep_the_link_path(tmp_path):
    link = tmp_path / "ttyACM0"
    with ScipEmulator(link_path=link) as em:
        first = em.slave_name
        assert em.device_path == str(link)
        assert os.path.realpath(link) == first
        with PtyClient(em.device_path) as c:
            c.ask(b"BM")
            em.unplug()
            assert not link.exists()
            assert not em.plugged
            _assert_hung_up(c.fd)
        em.replug()
        assert os.path.realpath(link) == em.slave_name
        with PtyClient(em.device_path) as c:
            assert c.ask(b"VV") == session_reply(b"VV\n")
            assert b"LASR:OFF" in c.ask(b"II")


def test_close_stops_the_thread_and_closes_the_pty():
    em = ScipEmulator()
    thread = em._thread
    with PtyClient(em.device_path) as c:
        em.close()
        assert thread is not None and not thread.is_alive()
        assert not em.plugged
        _assert_hung_up(c.fd)
