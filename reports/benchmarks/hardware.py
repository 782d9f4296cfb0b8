"""``impep bench hardware``: device-protocol decoding beside a naive implementation.

Cases (``cases(quick)``):

* ``MTData2 batch decode``: :func:`impep.hardware.xsens.decode_mtdata2_batch` on a recording of
  ``n`` MTi messages (packet counter, sample time, acceleration, rate of turn, magnetic field,
  quaternion, status word; 83 bytes each) beside :func:`naive_mtdata2`, the textbook decoder
  that walks every message and unpacks every field with ``struct`` into Python objects. Metric:
  messages per second of ours, and the largest difference between the two decodings (0).
* ``Xbus stream parse``: :class:`impep.hardware.xsens.MTStreamParser` reassembling the same
  recording from 4 kB reads with 3 % garbage bytes between messages (what a serial link after
  a baud glitch looks like), beside :func:`naive_stream`, a byte-at-a-time state machine.
  Metric: MB/s, and whether both recover every message.
* ``Dynamixel CRC-16``: :func:`impep.hardware.pan_tilt.crc16` on 1 kB, beside a bit-wise CRC (the
  loop the ROBOTIS manual's table replaces). Metric: MB/s.

A 400 Hz MTi produces 400 messages per second; the targets say how much headroom remains.

Examples
--------
>>> recording = mti_recording(3)
>>> naive_mtdata2(recording[:1])[0]["packet_counter"]
0
"""

from __future__ import annotations

import struct

import numpy as np

from impep.hardware.pan_tilt import crc16
from impep.hardware.xsens import (
    MID,
    MTStreamParser,
    decode_mtdata2_batch,
    encode_message,
)
from impep.reports.bench import BenchCase

__all__ = ["bitwise_crc16", "cases", "mti_recording", "naive_mtdata2", "naive_stream"]

_FIELDS = {0x1020: ("packet_counter", ">H"), 0x1060: ("sample_time_fine", ">I"),
           0x4020: ("acceleration", ">3f"), 0x8020: ("rate_of_turn", ">3f"),
           0xC020: ("magnetic_field", ">3f"), 0x2010: ("quaternion", ">4f"),
           0xE020: ("status_word", ">I")}


def mti_recording(n: int, seed: int = 0) -> list[bytes]:
    """``n`` MTData2 payloads as an MTi-300 at 400 Hz sends them (seeded random values)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        acc, gyr, mag = rng.normal(0, 1, 3), rng.normal(0, 0.1, 3), rng.normal(0, 1, 3)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        parts = [(0x1020, struct.pack(">H", k % 65536)), (0x1060, struct.pack(">I", 25 * k)),
                 (0x4020, struct.pack(">3f", *acc)), (0x8020, struct.pack(">3f", *gyr)),
                 (0xC020, struct.pack(">3f", *mag)), (0x2010, struct.pack(">4f", *q)),
                 (0xE020, struct.pack(">I", 3))]
        out.append(b"".join(struct.pack(">HB", x, len(v)) + v for x, v in parts))
    return out


def naive_mtdata2(payloads: list[bytes]) -> list[dict]:
    """Walk each message and unpack each field with ``struct`` (the reference)."""
    decoded = []
    for payload in payloads:
        record: dict = {}
        pos = 0
        while pos < len(payload):
            xdi, size = struct.unpack_from(">HB", payload, pos)
            name, fmt = _FIELDS[xdi]
            values = struct.unpack_from(fmt, payload, pos + 3)
            record[name] = values[0] if len(values) == 1 else list(values)
            pos += 3 + size
        decoded.append(record)
    return decoded


def naive_stream(data: bytes) -> list[bytes]:
    """A byte-at-a-time Xbus state machine (preamble, bus id, mid, length, data, checksum)."""
    out, state, body, need = [], 0, bytearray(), 0
    for byte in data:
        if state == 0:
            state = 1 if byte == 0xFA else 0
        elif state == 1:
            state, body = (2, bytearray([byte])) if byte == 0xFF else (0, bytearray())
        elif state == 2:
            body.append(byte)
            state = 3
        elif state == 3:
            body.append(byte)
            need = byte + 1
            state = 4 if byte != 0xFF else 0  # no extended messages in this recording
        else:
            body.append(byte)
            need -= 1
            if need == 0:
                if sum(body) % 256 == 0:
                    out.append(bytes(body[3:-1]))
                state = 0
    return out


def bitwise_crc16(data: bytes) -> int:
    """CRC-16/IBM (poly 0x8005, MSB first, init 0), one bit at a time."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def _stream(payloads: list[bytes], seed: int = 1) -> bytes:
    rng = np.random.default_rng(seed)
    parts = []
    for p in payloads:
        if rng.random() < 0.3:
            garbage = rng.integers(0, 256, 8, dtype=np.uint8)
            parts.append(bytes(garbage[garbage != 0xFA]))
        parts.append(encode_message(MID.MT_DATA2, p))
    return b"".join(parts)


def cases(quick: bool) -> list[BenchCase]:
    """The hardware benchmark cases."""
    n = 4_000 if quick else 40_000
    payloads = mti_recording(n)
    stream = _stream(payloads)

    def ours_decode():
        return decode_mtdata2_batch(payloads)

    def decode_metrics():
        ours = decode_mtdata2_batch(payloads)
        ref = naive_mtdata2(payloads)
        diff = max(float(np.abs(ours["acceleration"] - np.array([r["acceleration"]
                                                                 for r in ref])).max()),
                   float(np.abs(ours["quaternion"] - np.array([r["quaternion"]
                                                               for r in ref])).max()))
        counters = bool(np.array_equal(ours["packet_counter"],
                                       [r["packet_counter"] for r in ref]))
        return {"max_abs_diff": diff, "counters_equal": float(counters)}

    def ours_stream():
        parser = MTStreamParser()
        out = []
        for i in range(0, len(stream), 4096):
            out += parser.feed(stream[i : i + 4096])
        return out

    def stream_metrics():
        ours = [m.data for m in ours_stream()]
        ref = naive_stream(stream)
        return {"MB": len(stream) / 1e6, "ours_recovered": len(ours) / n,
                "naive_recovered": len(ref) / n}

    block = bytes(np.random.default_rng(2).integers(0, 256, 1024, dtype=np.uint8))
    return [
        BenchCase(f"MTData2 batch decode ({n} messages)", "hardware", run=ours_decode,
                  reference=lambda: naive_mtdata2(payloads),
                  reference_label="struct per field, per message", unit_label=f"{n} messages",
                  metrics=decode_metrics, target_ms=n / 400 * 1000 / 100,
                  notes="target: 1 % of the time a 400 Hz MTi takes to send them",
                  params={"n": n}),
        BenchCase(f"Xbus stream parse ({len(stream) // 1000} kB)", "hardware", run=ours_stream,
                  reference=lambda: naive_stream(stream),
                  reference_label="byte-at-a-time state machine",
                  unit_label=f"{len(stream)} bytes", metrics=stream_metrics,
                  notes="4 kB reads, 30 % of messages preceded by garbage bytes",
                  params={"bytes": len(stream)}),
        BenchCase("Dynamixel CRC-16 (1 kB)", "hardware", run=lambda: crc16(block),
                  reference=lambda: bitwise_crc16(block), reference_label="bit-wise CRC",
                  unit_label="1024 bytes",
                  metrics=lambda: {"equal": float(crc16(block) == bitwise_crc16(block))}),
    ]
