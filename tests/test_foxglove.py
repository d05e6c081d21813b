"""Foxglove: MCAP recordings read back with the independent ``mcap`` reader, and the live WebSocket server
spoken to by a minimal foxglove.websocket.v1 client of our own (``websockets``), not the SDK's helpers."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from tests.test_ros2 import one_torch_thread, run_ivm  # noqa: F401 - fixtures

IMAGE_SCHEMA = "foxglove.CompressedImage"


# ---------------------------------------------------------------------------- protobuf, by hand
def varint(buf: bytes, i: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        b = buf[i]
        out |= (b & 0x7F) << shift
        i, shift = i + 1, shift + 7
        if not b & 0x80:
            return out, i


def proto_fields(buf: bytes) -> dict[int, bytes | int]:
    """The top-level fields of a protobuf message (varints and length-delimited only: what CompressedImage uses)."""
    out: dict[int, bytes | int] = {}
    i = 0
    while i < len(buf):
        tag, i = varint(buf, i)
        field, wire = tag >> 3, tag & 7
        if wire == 0:
            out[field], i = varint(buf, i)
        elif wire == 2:
            n, i = varint(buf, i)
            out[field], i = bytes(buf[i:i + n]), i + n
        else:
            raise AssertionError(f"unexpected wire type {wire}")
    return out


def compressed_image(data: bytes) -> tuple[int, str, bytes, str]:
    """(timestamp ns, frame_id, data, format) of a foxglove.CompressedImage (fields 1 timestamp {1 sec, 2 nsec},
    2 data, 3 format, 4 frame_id: foxglove's CompressedImage.proto)."""
    f = proto_fields(data)
    ts = proto_fields(f.get(1, b""))
    return ts.get(1, 0) * 10**9 + ts.get(2, 0), f.get(4, b"").decode(), f[2], f[3].decode()


def read_mcap(path: Path) -> tuple[dict[str, str], dict[str, list[tuple[int, bytes]]]]:
    """({topic: schema name}, {topic: [(log time, data), ...]}) of an MCAP file."""
    schemas, messages = {}, {}
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            schemas[channel.topic] = schema.name if schema else ""
            messages.setdefault(channel.topic, []).append((msg.log_time, msg.data))
    return schemas, messages


# ---------------------------------------------------------------------------- ivm run --mcap
def test_ivm_run_records_one_mcap_that_foxglove_and_the_mcap_reader_read(tmp_path, bikes, one_torch_thread):  # noqa: F811
    n = 40
    out, mcap = tmp_path / "out", tmp_path / "run.mcap"
    run_ivm("run", str(bikes), "--out", str(out), "--limit", str(n), "--input-size", "160", "--mcap", str(mcap))
    assert not mcap.with_name("run.mcap.part").exists()
    schemas, msgs = read_mcap(mcap)
    assert schemas == {"/ivm/run/image": IMAGE_SCHEMA, "/ivm/run/novelty": IMAGE_SCHEMA, "/ivm/run/score": "ivm.Score",
                       "/ivm/run/event": "ivm.Event", "/ivm/memory/run/state": "ivm.MemoryState"}
    assert [len(msgs[f"/ivm/run/{t}"]) for t in ("image", "novelty", "score")] == [n, n, n]
    for topic, ms in msgs.items():
        times = [t for t, _ in ms]
        assert times == sorted(times), topic
    # the video's own clock: 25 fps from the run's start
    st = [t for t, _ in msgs["/ivm/run/score"]]
    assert np.allclose(np.diff(st), 40e6, atol=1e3)

    results = [line.split() for line in (out / "results.txt").read_text().splitlines()]
    scores = [json.loads(d) for _, d in msgs["/ivm/run/score"]]
    assert [s["seq"] for s in scores] == [int(i) for i, _ in results]
    assert [f"{s['score']:.6f}" for s in scores] == [v for _, v in results]
    summary = json.loads((out / "summary.json").read_text())
    assert [s["seq"] for s in scores if s["decision"] == 1] == summary["interesting"]
    assert [json.loads(d)["seq"] for _, d in msgs["/ivm/run/event"]] == summary["interesting"] == [0, 30]

    for (t_img, img), (t_nov, nov), t_score in zip(msgs["/ivm/run/image"], msgs["/ivm/run/novelty"], st,
                                                   strict=True):
        assert t_img == t_nov == t_score
        stamp, frame_id, data, fmt = compressed_image(img)
        assert (stamp, frame_id, fmt) == (t_img, "run", "jpeg")
        frame = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert frame.shape == (272, 640, 3)  # bikes.mp4 as it is, not the model's square
        heat = cv2.imdecode(np.frombuffer(compressed_image(nov)[2], np.uint8), cv2.IMREAD_COLOR)
        assert heat.shape == frame.shape
    # frame 0 of a fresh memory is all new: red somewhere; a familiar frame's map is blue (no red at all)
    maps = [cv2.imdecode(np.frombuffer(compressed_image(d)[2], np.uint8), cv2.IMREAD_COLOR) for _, d in
            msgs["/ivm/run/novelty"]]
    red = [int(((m[..., 2] > 100) & (m[..., 0] < 60)).sum()) for m in maps]  # JET: hi is dark red, lo dark blue
    assert red[0] > 0 and min(red) == 0

    states = [json.loads(d) for _, d in msgs["/ivm/memory/run/state"]]
    assert [s["phase"] for s in states] == ["start", "end"]
    assert states[0]["writes"] == 0 < states[1]["writes"]
    assert msgs["/ivm/memory/run/state"][0][0] == st[0] and msgs["/ivm/memory/run/state"][1][0] == st[-1]
