"""companion.link.framing: the fast path gives the messages pymavlink's own parser gives, whatever the bytes."""

import os
import random
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from companion.link.dialect import MAVLink_esc_status_message  # noqa: E402
from companion.link.framing import FrameParser  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real-flights"


def reference():
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    return mav


def described(m) -> tuple:
    """Everything of a message the service reads or logs."""
    if m.get_type() == "BAD_DATA":
        return ("BAD_DATA", bytes(m.data), m.reason)
    h = m._header
    return (m.get_type(), str(m.to_dict()), bytes(m.get_msgbuf()), bytes(m._payload or b""), m._crc, m._signed,
            (h.msgId, h.incompat_flags, h.compat_flags, h.mlen, h.seq, h.srcSystem, h.srcComponent))


def frames(rng: random.Random, n: int) -> list[bytes]:
    """Frames of the messages a vehicle sends (and some it does not): random values, zeros that MAVLink 2
    truncates, strings and arrays, MAVLink 1, signed frames, two senders."""
    senders = []
    for sysid, signed in ((1, False), (7, True)):
        mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        if signed:
            mav.signing.secret_key = bytes(range(32))
            mav.signing.sign_outgoing = True
            mav.signing.timestamp = 1
        senders.append(mav)
    out = []
    for k in range(n):
        f = rng.random
        choice = rng.randrange(9)
        if choice == 0:
            m = mavlink.MAVLink_highres_imu_message(k * 5000, f(), f(), -9.8 * f(), f(), f(), f(), 0, 0, 0, 1013.0,
                                                    0, 0, 25.0, 0x3F, 0)
        elif choice == 1:
            m = mavlink.MAVLink_gps_raw_int_message(k * 100000, 3, 487677845 + k, 113368528, 376000, 100, 120, 500,
                                                    0, 12)
        elif choice == 2:
            m = mavlink.MAVLink_servo_output_raw_message(k, 0, 1100 + k % 800, 1200, 1300, 1400, 0, 0, 0, 0)
        elif choice == 3:
            m = mavlink.MAVLink_attitude_quaternion_message(k, 1.0, 0.0, 0.0, 0.0, f(), f(), f(), [1.0, 0, 0, 0])
        elif choice == 4:
            m = mavlink.MAVLink_heartbeat_message(2, 12, 81, 0, 4, 3)
        elif choice == 5:
            m = mavlink.MAVLink_statustext_message(6, f"status {k}".encode())
        elif choice == 6:
            m = MAVLink_esc_status_message(k % 2 * 4, k * 1000, [k, -k, 3, 4], [f()] * 4, [f()] * 4)
        elif choice == 7:
            m = mavlink.MAVLink_system_time_message(1_700_000_000_000_000 + k, k)
        else:
            m = mavlink.MAVLink_highres_imu_message(k, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)  # all zeros
        sender = senders[rng.randrange(2)]
        out.append(bytes(m.pack(sender, force_mavlink1=m.id < 256 and rng.random() < 0.05)))
    return out


def compare(datagrams: list[bytes]) -> int:
    fast, ref = FrameParser(), reference()
    got, want = [], []
    for d in datagrams:
        got += [described(m) for m in fast.feed(d)]
        want += [described(m) for m in (ref.parse_buffer(d) or [])]
    assert got == want
    return len(got)


def test_whole_frames_a_datagram_decode_as_pymavlink_decodes_them():
    rng = random.Random(1)
    singles = frames(rng, 3000)
    assert compare(singles) == 3000
    batches = [b"".join(singles[k:k + rng.randrange(1, 6)]) for k in range(0, 3000, 5)]  # several a datagram
    compare(batches)


def test_a_damaged_stream_gives_pymavlinks_bad_data_and_the_same_messages_after():
    rng = random.Random(2)
    stream = bytearray(b"".join(frames(rng, 2000)))
    for _ in range(150):  # flipped bytes, lost bytes, garbage
        at = rng.randrange(len(stream))
        kind = rng.randrange(3)
        if kind == 0:
            stream[at] ^= 1 << rng.randrange(8)
        elif kind == 1:
            del stream[at:at + rng.randrange(1, 30)]
        else:
            stream[at:at] = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 20)))
    cuts = sorted(rng.sample(range(1, len(stream)), 800))  # reads that cut frames anywhere
    datagrams = [bytes(stream[a:b]) for a, b in zip([0] + cuts, cuts + [len(stream)], strict=True)]
    n = compare(datagrams)
    assert n > 1500


@pytest.mark.skipif(not (REAL / "ardupilot-copter").is_dir(), reason="the real flights are not here")
def test_a_real_vehicles_frames_decode_as_pymavlink_decodes_them():
    """ArduPilot's own DataFlash log, its messages as MAVLink frames (what `companion import` logs)."""
    import tempfile

    from companion.importers import import_log
    from companion.logs.reader import read_messages

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "imported.mcap"
        import_log(str(REAL / "ardupilot-copter" / "log171.bin"), str(out))
        raw = [bytes(d) for _, _, d in read_messages(str(out), ("/mavlink/in",))]
    assert compare(raw[:40000]) > 10000


def test_a_reader_that_wants_some_messages_gets_them_as_feed_gives_them():
    """feed_only: the messages feed gives, less the unwanted ids, on whole frames (one and several a datagram,
    MAVLink 1 among them) and on a damaged stream cut anywhere (a frame pending across reads is decoded)."""
    rng = random.Random(3)
    singles = frames(rng, 3000)
    stream = bytearray(b"".join(singles))
    for _ in range(100):
        at = rng.randrange(len(stream))
        stream[at] ^= 1 << rng.randrange(8)
    cuts = sorted(rng.sample(range(1, len(stream)), 900))
    damaged = [bytes(stream[a:b]) for a, b in zip([0] + cuts, cuts + [len(stream)], strict=True)]
    batches = [b"".join(singles[k:k + rng.randrange(1, 4)]) for k in range(0, 3000, 3)]
    wanted_sets = (frozenset({mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION}),
                   frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW}), frozenset())
    for datagrams in (singles, batches, damaged):
        for wanted in wanted_sets:
            every, only = FrameParser(), FrameParser()
            want = [described(m) for d in datagrams for m in every.feed(d) if m.get_msgId() in wanted]
            got = [described(m) for d in datagrams for m in only.feed_only(d, wanted)]
            assert got == want
            assert len(got) > 100 or not wanted
