"""TensorBoard event files written by hand (nsjax.train.events), read back by an independent parser."""

import struct

import numpy as np
from tensorboardX.proto import event_pb2  # the reference parser (dev extra)

from nsjax.train import events, logs


def test_crc32c_matches_the_standard_check_value():
    assert events.crc32c(b"123456789") == 0xE3069283  # the CRC-32C (Castagnoli) check value
    assert events.crc32c(b"") == 0


def _records(data: bytes):
    out, i = [], 0
    while i < len(data):
        (n,) = struct.unpack("<Q", data[i : i + 8])
        assert struct.unpack("<I", data[i + 8 : i + 12])[0] == events.masked_crc32c(data[i : i + 8])
        payload = data[i + 12 : i + 12 + n]
        assert struct.unpack("<I", data[i + 12 + n : i + 16 + n])[0] == events.masked_crc32c(payload)
        out.append(payload)
        i += 16 + n
    return out


def test_metrics_logger_writes_events_tensorboard_can_parse(tmp_path):
    logger = logs.MetricsLogger(tmp_path)
    logger.write(5, {"loss": 1.25, "loss/traj": 0.5})
    logger.write(2**40, {"loss": -3.0})  # a step past int32 still encodes
    logger.close()
    (path,) = (tmp_path / "tensorboard").iterdir()
    parsed = [event_pb2.Event.FromString(p) for p in _records(path.read_bytes())]
    assert parsed[0].file_version == "brain.Event:2"
    assert [e.step for e in parsed[1:]] == [5, 2**40]
    assert {v.tag: v.simple_value for v in parsed[1].summary.value} == {"loss": 1.25, "loss/traj": 0.5}
    assert parsed[2].summary.value[0].simple_value == -3.0
    assert all(np.isfinite(e.wall_time) and e.wall_time > 1e9 for e in parsed)


def test_negative_steps_encode_as_int64():
    e = event_pb2.Event.FromString(events.event_bytes(1.0, -7, scalars={"x": 2.0}))
    assert e.step == -7 and e.summary.value[0].tag == "x"
