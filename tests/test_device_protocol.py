"""HBCP/1 packets, the resynchronizing decoder, OSC messages, device specs, frame readings."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from hiball_graph import lepd
from hiball_graph.device import protocol as P
from hiball_graph.device.readings import average_burst, frame_reading_one, frame_readings
from hiball_graph.device.spec import parse_device_spec
from hiball_graph.osc import decode_message, encode_message


def _frames(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f = np.zeros(n, dtype=P.FRAME_DTYPE)
    f["tag"] = np.arange(n) + 7
    f["repeat"] = rng.integers(0, 100, n)
    f["led"] = rng.integers(0, 2800, n)
    f["sensor"] = rng.integers(0, 6, n)
    f["time_us"] = np.arange(n) * 500 + 2**40
    for name in ("dark1", "light", "dark2"):
        f[name] = rng.integers(0, 65536, (n, 4))
    return f


def test_packet_layout_and_crc():
    pkt = P.encode_packet(P.PacketType.STATUS, 0xDEADBEEF, b"abc")
    assert pkt[:2] == b"HB" and pkt[2] == P.PROTOCOL_MAJOR and pkt[3] == P.PacketType.STATUS
    assert int.from_bytes(pkt[4:8], "little") == 0xDEADBEEF
    assert int.from_bytes(pkt[8:10], "little") == 3
    assert int.from_bytes(pkt[-4:], "little") == zlib.crc32(pkt[:-4])
    (out,) = P.StreamDecoder().feed(pkt)
    assert (out.ptype, out.seq, out.payload) == (P.PacketType.STATUS, 0xDEADBEEF, b"abc")


def test_vectorized_frames_equal_single_packets():
    f = _frames(5)
    data = P.encode_frames(41, f)
    singles = b"".join(
        P.encode_packet(P.PacketType.FRAME, 41 + k, f[k : k + 1].tobytes()) for k in range(5)
    )
    assert data == singles
    pkts = P.StreamDecoder().feed(data)
    back = P.frames_from_payloads([p.payload for p in pkts])
    assert [p.seq for p in pkts] == [41, 42, 43, 44, 45]
    assert back.tobytes() == f.tobytes()


def test_every_single_bit_flip_is_caught():
    data = P.encode_frames(0, _frames(1))
    for bit in range(len(data) * 8):
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert P.StreamDecoder().feed(bytes(bad)) == [], bit


def test_decoder_resynchronizes_after_damage():
    f = _frames(6, seed=1)
    pkts = [P.encode_frames(k, f[k : k + 1]) for k in range(6)]
    stream = (
        b"garbage\x00HB"
        + pkts[0]
        + pkts[1][:25]  # truncated (short frame)
        + pkts[2]
        + bytes([pkts[3][0] ^ 0xFF])
        + pkts[3][1:]  # corrupted magic
        + pkts[4]
        + pkts[5]
    )
    dec = P.StreamDecoder()
    seqs = []
    for k in range(0, len(stream), 7):  # fed in small pieces, packets split across feeds
        seqs += [p.seq for p in dec.feed(stream[k : k + 7])]
    assert seqs == [0, 2, 4, 5]
    assert dec.damaged == 3
    dec.feed(pkts[0][:20])
    assert dec.pending_bytes == 20
    dec.flush()
    assert dec.pending_bytes == 0 and dec.damaged == 4


def test_hello_reply_and_burst_round_trip():
    info = P.DeviceInfo(
        1,
        0,
        6,
        16,
        2800,
        255,
        100.0,
        400.0,
        5.0,
        200e-6,
        50e-6,
        1600e-6,
        100e-6,
        12.5,
        "SN-1",
        "fw 2",
    )
    (pkt,) = P.StreamDecoder().feed(P.encode_hello_reply(3, 99, info))
    cmd, back = P.decode_hello_reply(pkt.payload)
    assert cmd == 99 and back == info
    e = np.zeros(3, dtype=P.BURST_ENTRY_DTYPE)
    e["led"], e["sensor_mask"], e["repeat"], e["tag"] = [1, 2, 3], [1, 2, 63], 100, [5, 6, 7]
    (pkt,) = P.StreamDecoder().feed(P.encode_burst(4, e))
    assert P.decode_burst(pkt.payload).tobytes() == e.tobytes()
    with pytest.raises(ValueError, match="announces"):
        P.decode_burst(pkt.payload[:-1])


def test_frame_readings_match_lepd_and_the_scalar_path():
    """Host conversion of raw frames = lepd's DLD/rejection/centroid; the scalar fast path
    gives the same bits; a burst average equals lepd.average_readings of the same readings."""
    rng = np.random.default_rng(3)
    n = 4000
    u, v = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    raw = lepd.simulate_dld_readings(u, v, rng.uniform(0.3, 4, n), rng.uniform(0, 3, n), 1, rng)
    f = np.zeros(n, dtype=P.FRAME_DTYPE)
    f["dark1"], f["light"], f["dark2"] = (
        getattr(raw, k)[:, :, 0].T for k in ("dark1", "light", "dark2")
    )
    f["integration_us"] = rng.choice([100, 200, 400], n)
    fr = frame_readings(f, None, 200e-6)
    cur = lepd.dld_combine(raw)
    uu, _vv = cur.centroid()
    ok = lepd.reading_valid(raw)
    assert np.array_equal(fr.valid, ok[:, 0])
    assert np.array_equal(fr.u[ok[:, 0]], uu[ok].astype(float))
    assert 0.1 < fr.valid.mean() < 0.9 and fr.saturated.any()
    for i in range(0, n, 7):
        one = frame_reading_one(f[i], None, 200e-6)
        ref = (
            fr.u[i],
            fr.v[i],
            fr.signal[i],
            fr.valid[i],
            fr.saturated[i],
            fr.peak[i],
            fr.sigma[i],
        )
        assert all(a == b or (np.isnan(a) and np.isnan(b)) for a, b in zip(one, ref, strict=True))
    # sigma from the measured signal equals the distance law at nominal exposure
    s = lepd.signal_level(2.0, 1.0)
    assert np.isclose(lepd.sigma_from_signal(s), lepd.reading_sigma(2.0, 1.0), rtol=1e-12)
    burst = lepd.simulate_dld_readings([0.3], [-0.2], 1.5, 1.0, 100, rng)
    g = np.zeros(100, dtype=P.FRAME_DTYPE)
    g["dark1"], g["light"], g["dark2"] = (
        getattr(burst, k)[:, 0, :].T for k in ("dark1", "light", "dark2")
    )
    a = average_burst(g)
    c = lepd.dld_combine(burst)
    b = lepd.average_currents(c, lepd.reading_valid(burst), 10)
    assert a.u[0] == b.u[0] and a.sem_v[0] == b.sem_v[0] and a.n_used[0] == 100


def test_integration_time_scales_signal_and_noise():
    """tau = 2: twice the signal; the sigma from the signal accounts for the extra background."""
    rng = np.random.default_rng(5)
    r1 = lepd.simulate_dld_readings(np.zeros(2000), np.zeros(2000), 2.5, 1.0, 1, rng)
    r2 = lepd.simulate_dld_readings(
        np.zeros(2000), np.zeros(2000), 2.5, 1.0, 1, rng, integration_scale=2.0
    )
    s1 = lepd.dld_combine(r1)
    s2 = lepd.dld_combine(r2)
    sum1 = float(np.mean(s1.x_minus + s1.x_plus))
    sum2 = float(np.mean(s2.x_minus + s2.x_plus))
    assert sum2 / sum1 == pytest.approx(2.0, rel=0.01)
    u2 = s2.centroid()[0][:, 0]
    predicted = lepd.sigma_from_signal(sum2, None, 2.0)
    # sample sigma of 2000 values: relative standard error 1.6 %; 5 SE
    assert np.std(u2) == pytest.approx(predicted, rel=0.08)
    assert predicted < lepd.sigma_from_signal(sum1) < 2 * predicted


def test_osc_round_trip_and_errors():
    msg = encode_message("/hiball/pose", "idfs", 7, 1.25, 0.5, "ok")
    assert len(msg) % 4 == 0
    assert decode_message(msg) == ("/hiball/pose", [7, 1.25, 0.5, "ok"])
    with pytest.raises(ValueError):
        decode_message(msg[:-3])
    with pytest.raises(ValueError):
        encode_message("no-slash", "")


def test_device_specs():
    assert parse_device_spec("sim").seed == 1
    assert parse_device_spec("sim:42").seed == 42
    s = parse_device_spec("usb:1209:00ff:AB12")
    assert (s.kind, s.vid, s.pid, s.serial) == ("usb", 0x1209, 0xFF, "AB12")
    for bad in ("sim:x", "usb:12", "serial", "usb:zz:01"):
        with pytest.raises(ValueError, match="--device"):
            parse_device_spec(bad)
