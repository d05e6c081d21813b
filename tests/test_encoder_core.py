"""The encoder's core (``services/encoder/stream.py``) without Zenoh, on real frames: flow control,
resync with the memory, status counts; and the scorer's order of ranking (``Arrivals``).

A stream's network comes as plain callables: the tests say whether a memory listens and where it
says the stream stands, and do what the service does after each frame is published (``sent_frame``)
and each raw score seen (``scored``)."""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.encoder.cameras import prepare_view
from services.encoder.stream import SYNC_EVERY, SYNC_TRIES, Pushed, Stream, take_frames
from services.scorer.service import Arrivals, Phase
from shared.config import CameraSettings, EncoderSettings, IvmConfig
from shared.keys import Keys
from shared.wire import CameraStatus, Image, RawScore, encode

SIZE = 32  # the encoder's input size: small, the frames are not encoded here


class Memory:
    """What the memory tells a stream: whether it listens, and the last frame it has (None: no answer)."""

    def __init__(self, listening: bool = True, last: int | None = -1) -> None:
        self.is_listening, self.last, self.asked = listening, last, 0

    def listening(self) -> bool:
        return self.is_listening

    def where(self) -> int | None:
        self.asked += 1
        return self.last


class Clock:
    """A monotonic clock the test moves (ack timeouts, sync retries) instead of sleeping."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def make_stream(source: str | Path, memory: Memory, lines: list[str], name: str = "cam",
                flow: EncoderSettings | None = None, pushed: Pushed | None = None,
                statuses: list[CameraStatus] | None = None, clock: Clock | None = None, **camera) -> Stream:
    return Stream(CameraSettings(name=name, source=str(source), **camera), flow or EncoderSettings(in_flight_total=0),
                  Keys("core"), size=SIZE, listening=memory.listening, where=memory.where, log=lines.append,
                  on_status=(statuses.append if statuses is not None else lambda status: None), pushed=pushed,
                  clock=clock or time.monotonic)


@contextlib.contextmanager
def running(*streams: Stream):
    for s in streams:
        s.start()
    try:
        yield
    finally:
        for s in streams:
            s.stop.set()
        for s in streams:
            s.join(5)


def pump(streams: list[Stream], n: int, timeout: float = 20.0, chunk: int = 1, total: int = 0) -> list[int]:
    """Take and "publish" frames as the service's loop does, until ``n`` were sent: their sequence numbers."""
    sent: list[int] = []
    end = time.monotonic() + timeout
    while len(sent) < n and time.monotonic() < end:
        batch = take_frames(streams, chunk, total)
        for s, f in batch:
            assert f.image is not None and f.image.shape == (SIZE, SIZE, 3)
            s.sent_frame(f.seq)
            sent.append(f.seq)
        if not batch:
            streams[0].notify.wait(0.02)
            streams[0].notify.clear()
    return sent


def next_frame(s: Stream, timeout: float = 20.0):
    """The next frame the service's loop would encode of this camera (not sent)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for _, f in take_frames([s], 1, 0):
            return f
        s.notify.wait(0.02)
        s.notify.clear()
    raise AssertionError("no frame came")


def rgb(i: int, h: int = 48, w: int = 64) -> np.ndarray:
    """A small real image (H, W, 3) uint8, different for each ``i``."""
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : (i * 7) % w] = (i * 40) % 256
    return img


def pushed_stream(memory: Memory, lines: list[str], name: str = "live", **kw) -> Stream:
    return make_stream(f"zenoh/images/{name}", memory, lines, name=name, pushed=Pushed(f"waiting for images ({name})"),
                       **kw)


# ------------------------------------------------------------------ flow control
def test_a_file_sends_in_flight_frames_then_one_more_per_score(bikes):
    memory, lines = Memory(), []
    s = make_stream(bikes, memory, lines, flow=EncoderSettings(in_flight=2, in_flight_total=0))
    with running(s):
        assert pump([s], 2) == [0, 1]
        assert not s.ready() and take_frames([s], 1, 0) == []  # waits for its frames to be scored
        s.scored(10**6)  # a score of a frame never sent (forged, or another encoder's) releases nothing
        assert not s.ready()
        s.scored(0)
        assert pump([s], 1) == [2] and not s.ready()
        s.scored(2)  # scores 1 and 2 at once: two more frames
        assert pump([s], 2) == [3, 4] and not s.ready()
    assert s.in_flight_now() == 2 and s.unscored == 0


def test_frames_unscored_for_the_ack_timeout_stop_counting(bikes):
    memory, lines, clock = Memory(), [], Clock()
    s = make_stream(bikes, memory, lines, flow=EncoderSettings(in_flight=2, in_flight_total=0, ack_timeout=2.0),
                    clock=clock)
    with running(s):
        assert pump([s], 2) == [0, 1]
        s.scored(0)
        assert pump([s], 1) == [2] and s.in_flight_now() == 2
        clock.now += 2.5  # frames 1 and 2 unscored for longer than the ack timeout
        assert s.in_flight_now() == 0 and s.unscored == 2
        assert s.tracked and not any("flow control off" in line for line in lines)  # scores did come back
        assert pump([s], 2) == [3, 4]


def test_flow_control_is_off_while_no_score_comes_back_and_on_again_when_one_does(bikes):
    memory, lines, clock = Memory(), [], Clock()
    s = make_stream(bikes, memory, lines, flow=EncoderSettings(in_flight=2, in_flight_total=0, ack_timeout=1.0),
                    clock=clock)
    with running(s):
        assert pump([s], 2) == [0, 1] and not s.ready()
        clock.now += 1.5  # no raw score ever came back: only another subscriber of the features
        assert s.ready() and not s.tracked
        assert any("no raw score came back on ivm/core/camera/cam/raw within 1 s; flow control off until one does"
                   in line for line in lines)
        assert pump([s], 6) == [2, 3, 4, 5, 6, 7]  # sent freely
        s.scored(7)
        assert s.tracked and lines[-1] == "camera cam: raw scores come back; flow control on"
        assert pump([s], 2) == [8, 9] and not s.ready()  # throttled again


def test_a_live_cameras_newest_frame_waits_in_its_slot_and_older_ones_are_dropped():
    memory, lines = Memory(), []
    s = pushed_stream(memory, lines, flow=EncoderSettings(in_flight=1, in_flight_total=0))
    s.offer(rgb(1), 1, None, "images on images/live")
    assert pump([s], 1) == [1]
    for i in (2, 3, 4):  # frames come while frame 1 is in flight
        s.offer(rgb(i), i, None, "images on images/live")
    assert not s.ready() and s.slot.frame is not None and s.slot.frame.seq == 4
    s.scored(1)
    assert pump([s], 1) == [4]  # the newest; 2 and 3 dropped
    s.publish_status()
    assert (s.status.frames, s.status.dropped_frames, s.status.lost_frames) == (4, 2, 0)


def test_total_in_flight_serves_the_least_recently_served_camera_first():
    memory, lines = Memory(), []
    a, b = (pushed_stream(memory, lines, name) for name in ("a", "b"))
    got = []
    for i in range(2):
        for s in (a, b):
            s.offer(rgb(i), None, None, f"images on images/{s.name}")
        if i == 0:
            for _ in range(2):
                [(s, f)] = take_frames([a, b], 1, 2)  # one at a time, as on a CPU
                s.sent_frame(f.seq)
                got.append(s.name)
    assert got == ["a", "b"]
    assert take_frames([a, b], 1, 2) == []  # 2 in flight over both: the next frames wait in their slots
    b.scored(0)  # room for one: the camera served least recently goes
    [(s, f)] = take_frames([a, b], 1, 2)
    assert s is a and f.seq == 1


def test_a_live_frame_taken_while_no_memory_listens_is_lost():
    memory, lines, statuses = Memory(listening=False), [], []
    s = pushed_stream(memory, lines, statuses=statuses)
    s.offer(rgb(0), None, None, "images on images/live")
    assert take_frames([s], 1, 0) == []
    s.publish_status()
    assert statuses[-1].lost_frames == 1 and not statuses[-1].connected and statuses[-1].state == "open"


# ------------------------------------------------------------------ where the stream stands
def test_a_file_waits_for_a_memory_then_resumes_after_its_last_frame(bikes):
    memory, lines = Memory(listening=False, last=41), []
    s = make_stream(bikes, memory, lines)
    with running(s):
        for _ in range(3):
            assert not s.ready()  # a file read frame by frame loses no frame: it waits
        assert [line for line in lines if "waiting for a subscriber" in line] == [
            "camera cam: waiting for a subscriber of ivm/core/camera/cam/features"]  # said once
        memory.is_listening = True
        assert pump([s], 2) == [42, 43]  # a restarted encoder does not start again at frame 0
    assert "camera cam: the memory has up to frame 41; resuming at frame 42" in lines


def test_after_a_cut_a_file_seeks_back_to_the_memorys_last_frame(bikes):
    memory, lines, statuses = Memory(), [], []
    s = make_stream(bikes, memory, lines, statuses=statuses, flow=EncoderSettings(in_flight=0, in_flight_total=0))
    with running(s):
        assert pump([s], 4) == [0, 1, 2, 3]
        memory.is_listening, memory.last = False, 1  # frames 2 and 3 never arrived
        assert not s.ready()
        assert not statuses[-1].connected
        assert "camera cam: no memory listens (link, router or memory down); waiting" in lines[-2:]
        memory.is_listening = True
        assert pump([s], 3) == [2, 3, 4]  # sent again
    assert "camera cam: the memory has up to frame 1; resuming at frame 2" in lines
    assert s.lost == 0 and s.published == 7


def test_a_realtime_file_counts_the_frames_sent_that_were_lost_in_a_cut(bikes):
    memory, lines = Memory(), []
    s = make_stream(bikes, memory, lines, realtime=True, flow=EncoderSettings(in_flight=0, in_flight_total=0))
    with running(s):
        sent = pump([s], 6)  # played at the file's rate: the newest frame wins
        assert len(sent) == 6 and sent == sorted(sent)
        memory.is_listening, memory.last = False, sent[1]
        s.check_link()
        memory.is_listening = True
        s.check_link()  # back: asks where the stream stands
    assert memory.asked == 2 and s.lost == 4
    assert "camera cam: 4 frames sent were lost in the cut" in lines


def test_without_an_answer_the_stream_goes_on_after_the_tries(bikes):
    memory, lines, clock = Memory(last=None), [], Clock()
    s = make_stream(bikes, memory, lines, clock=clock)
    with running(s):
        for _ in range(SYNC_TRIES - 1):
            assert not s.ready()
            assert not s.ready()  # asked again only SYNC_EVERY s later
            clock.now += SYNC_EVERY
        assert memory.asked == SYNC_TRIES - 1
        assert s.ready() and memory.asked == SYNC_TRIES
        assert lines[-1] == "camera cam: no memory says where the stream stands; going on from frame 0"
        assert pump([s], 1) == [0]


# ------------------------------------------------------------------ status and sources
def test_a_file_read_to_its_end_is_finished_with_its_counts(bikes):
    memory, lines, statuses = Memory(), [], []
    s = make_stream(bikes, memory, lines, statuses=statuses, limit=3,
                    flow=EncoderSettings(in_flight=0, in_flight_total=0))
    with running(s):
        assert pump([s], 3) == [0, 1, 2]
        end = time.monotonic() + 10
        while not s.done and time.monotonic() < end:
            pump([s], 1, timeout=0.05)  # asks the reader for a frame after the last: it finishes
        assert s.done
    s.publish_status()
    st = s.status
    assert (st.state, st.message, st.frames, st.last_seq, st.dropped_frames, st.lost_frames) == (
        "finished", "3 frames", 3, 2, 0, 0)
    assert statuses[-1] == st and "camera cam: finished (3 frames)" in lines


def test_images_on_a_zenoh_key_become_frames_and_garbage_is_refused(bikes):
    memory, lines, statuses = Memory(), [], []
    s = pushed_stream(memory, lines, statuses=statuses)
    assert (statuses[0].state, statuses[0].message) == ("dropped", "waiting for images (live)")
    cap = cv2.VideoCapture(str(bikes))
    bgr = cap.read()[1]
    cap.release()
    s.offer_bytes(encode(Image(seq=5, capture_time=12.5, encoding="bgr8"), bgr), "images/live")
    f = s.slot.take()
    assert (f.seq, f.capture_time) == (5, 12.5) and statuses[-1].state == "open"
    assert np.array_equal(f.image, prepare_view(bgr[..., ::-1], SIZE, 320)[0])  # BGR published, RGB encoded
    s.offer_bytes(cv2.imencode(".png", bgr)[1].tobytes(), "images/live")
    f = s.slot.take()
    assert f.seq == 1 and np.array_equal(f.image, prepare_view(bgr[..., ::-1], SIZE, 320)[0])  # numbered here
    s.offer_bytes(b"garbage", "images/live")
    assert s.slot.frame is None and "refused" in lines[-1] and "not a decodable image" in lines[-1]
    assert s.counts()[0] == 2


def test_a_pulled_source_is_decoded_only_when_the_slot_is_free():
    memory, lines = Memory(), []
    images = [(rgb(i), 100.0 + i, None) for i in range(3)]
    stop = threading.Event()

    def next_image(timeout: float):
        """The newest message, as a ROS topic's subscriber gives it (None: none came within ``timeout``)."""
        if not images:
            stop.wait(timeout)
            return None
        return images.pop(0)

    s = make_stream("ros2:/cam", memory, lines, name="live", flow=EncoderSettings(in_flight=0, in_flight_total=0),
                    pushed=Pushed("waiting for ROS 2 images", next_image, "ROS 2 images on /cam"))
    s.stop = stop
    with running(s):
        assert pump([s], 3) == [0, 1, 2]
    assert s.slot.dropped == 0 and "camera live: open (ROS 2 images on /cam)" in lines


def test_frames_from_a_file_carry_the_view_their_previews_are_made_of_at_most_preview_fps(bikes):
    memory, lines, clock = Memory(), [], Clock()
    s = Stream(CameraSettings(name="cam", source=str(bikes)), EncoderSettings(in_flight=0, in_flight_total=0),
               Keys("core"), size=SIZE, listening=memory.listening, where=memory.where, log=lines.append,
               preview_fps=5, preview_width=160, clock=clock)
    with running(s):
        f = next_frame(s)
    assert f.image.shape == (SIZE, SIZE, 3) and f.view.shape == (68, 160, 3)  # 640x272 as captured
    assert s.preview_due(f)
    msg, jpeg = s.preview(f)
    assert (msg.seq, msg.width, msg.height) == (0, 160, 68)
    assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape == (68, 160, 3)
    assert not s.preview_due(f)  # the next one 0.2 s later
    clock.now += 0.2
    assert s.preview_due(f)


# ------------------------------------------------------------------ the scorer's order of ranking
def raw(seq: int) -> RawScore:
    return RawScore(camera="cam", seq=seq, capture_time=0.0, memory="test", raw=0.5 + 0.01 * seq, cubes=[0.5],
                    writes=seq + 1)


@pytest.fixture
def arrivals():
    from services.scorer.node import ScorerNode
    published: list[int] = []
    a = Arrivals(ScorerNode(IvmConfig(), cameras=["cam"]), lambda camera, score, event: published.append(score.seq),
                 max_held=50)
    a.published = published  # type: ignore[attr-defined]
    return a


def test_the_scorer_holds_live_scores_until_the_recovery_ranks_the_unheard_ones_first(arrivals):
    assert arrivals.phase is Phase.HOLDING  # at start: the first recovery comes before any live frame
    arrivals.live(raw(2))
    assert arrivals.published == [] and [r.seq for r in arrivals.held] == [2]
    assert arrivals.recover([raw(0), raw(1)]) == (3, [], False)
    assert arrivals.phase is Phase.LIVE and arrivals.held == []
    arrivals.live(raw(3))
    assert arrivals.published == [0, 1, 2, 3]


def test_after_a_memory_reappears_each_frame_is_ranked_once_in_order(arrivals):
    arrivals.recover([])
    for seq in range(3):
        arrivals.live(raw(seq))
    arrivals.hold()  # a memory's token came back: frames 3, 4 were scored while unheard
    arrivals.live(raw(5))
    n, refused, overflowed = arrivals.recover([raw(1), raw(2), raw(3), raw(4)])
    assert (n, refused, overflowed) == (3, [], False) and arrivals.published == list(range(6))


def test_live_scores_beyond_the_most_held_are_not_ranked(arrivals):
    for seq in range(55):
        arrivals.live(raw(seq))
    assert len(arrivals.held) == 50
    n, _, overflowed = arrivals.recover([])
    assert overflowed and n == 50 and arrivals.published[-1] == 49


# ------------------------------------------------------------------ an event's own picture
def test_a_frame_whose_raw_score_rises_above_the_ones_before_has_its_picture_sent_once_scored(bikes):
    """The encoder keeps the view of each frame sent; when its raw score comes back above every one of the
    ``rise_over`` frames before it (what may start an event), that frame's picture goes out, its own and not the
    next preview's; a frame previewed already, or not rising, sends nothing more."""
    memory, lines, clock = Memory(), [], Clock()
    s = Stream(CameraSettings(name="cam", source=str(bikes)), EncoderSettings(in_flight=0, in_flight_total=0),
               Keys("core"), size=SIZE, listening=memory.listening, where=memory.where, log=lines.append,
               preview_fps=5, preview_width=160, clock=clock, rise_over=3)
    frames = []
    with running(s):
        for _ in range(8):
            f = next_frame(s)
            s.sent_frame(f.seq)
            s.keep_view(f)
            frames.append(f)
    assert [f.seq for f in frames] == list(range(8))
    s.preview(frames[0])  # frame 0's preview went out at its rate; the next is due 0.2 s later
    clock.now += 0.2
    rises = {seq: s.event_frame(seq, raw) for seq, raw in enumerate([9.0, 1.0, 1.2, 1.1, 0.9, 1.3, 1.2, 9.5])}
    # 0 rises (the first) but was previewed already; 2 rises above 1 but not above 0, 3 frames back; 5 rises above
    # 2, 3 and 4 (the last 3); 7 at a cut
    assert [seq for seq, f in rises.items() if f is not None] == [5, 7]
    msg, jpeg = s.preview(rises[7], due=False)
    assert msg.seq == 7 and cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape == (68, 160, 3)
    assert s.preview_due(frames[7])  # an event's picture leaves the previews' rate as it was
    assert s.event_frame(7, 20.0) is None and not s.views  # each frame once; none kept after its score
