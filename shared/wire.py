"""The ivm wire protocol: one pydantic model per message, tensors as raw little-endian bytes.

Two shapes of message, never pickle:

* **framed** (messages that carry a tensor or a memory file): ``b"IVM"`` + one byte protocol
  version + a little-endian ``uint32`` header length + the header as UTF-8 JSON + the body.
  The header's ``tensor`` field (shape, dtype) describes the body exactly;
* **JSON** (scores, events, status, state, requests without a tensor): the model as JSON.

Every header carries ``v`` (the protocol version).  Decoding refuses, with a one-line
:class:`WireError` naming what is wrong, a message of another version, an unknown kind, a
body whose size does not match shape and dtype, a dtype not allowed here, or non-finite
values.  Nothing is changed by a refused message: decoding has no side effects.

Example::

    >>> import numpy as np
    >>> x = np.ones((4, 2, 2), np.float32)
    >>> data = encode(Features(camera="front", seq=7, capture_time=0.0, backbone="b"), x)
    >>> msg, arr = decode(data, Features)
    >>> msg.camera, msg.seq, arr.shape
    ('front', 7, (4, 2, 2))
"""

from __future__ import annotations

import json
import math
import struct
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator

from .config import MAX_RATE, MAX_SEED
from .keys import check_name

# Names are data, never markup or paths: a camera or robot on the wire is a key chunk (``check_name``), checked
# where it enters, so that no service stores, logs or shows a name that could not be one.
Camera = Annotated[str, AfterValidator(lambda v: check_name(v, "camera"))]
CameraOrEmpty = Annotated[str, AfterValidator(lambda v: v if v == "" else check_name(v, "camera"))]
Robot = Annotated[str, AfterValidator(lambda v: check_name(v, "robot"))]

PROTOCOL_VERSION = 1
MAGIC = b"IVM"
_PRELUDE = struct.Struct("<3sBI")  # magic, version, header length
MAX_HEADER = 1 << 20
MAX_DIMS = 6
DTYPES = {"float32": np.dtype("<f4"), "float16": np.dtype("<f2"), "float64": np.dtype("<f8"),
          "uint8": np.dtype("u1")}


class WireError(ValueError):
    """A message that cannot be accepted (wrong version, shape, dtype, size, values, JSON)."""


class Msg(BaseModel):
    """Fields every message has."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # a NaN or infinity is refused at the schema
    v: int = PROTOCOL_VERSION
    kind: str

    @field_validator("v")
    @classmethod
    def _version(cls, v: int) -> int:
        if v != PROTOCOL_VERSION:
            raise ValueError(f"protocol version {v} is not supported (this ivm speaks {PROTOCOL_VERSION})")
        return v


class TensorInfo(BaseModel):
    """Shape and dtype of a framed message's body (C order, little-endian)."""

    model_config = ConfigDict(extra="forbid")
    shape: tuple[int, ...]
    dtype: Literal["float32", "float16", "float64", "uint8"]

    @field_validator("shape")
    @classmethod
    def _shape(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if not 1 <= len(v) <= MAX_DIMS or min(v) < 1:
            raise ValueError(f"shape {list(v)}: 1 to {MAX_DIMS} positive dimensions")
        return v

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * DTYPES[self.dtype].itemsize


# ------------------------------------------------------------------ camera stream messages
class Features(Msg):
    """Encoder -> memory: one frame's feature map (c, H, W), framed."""

    kind: Literal["features"] = "features"
    camera: Camera
    seq: int = Field(ge=0, description="frame number in the camera's stream")
    capture_time: float = Field(description="unix time the frame was read")
    backbone: str
    encoder: str = Field("", description="fingerprint of the encoder's weights (a memory refuses another's)")
    tensor: TensorInfo | None = None  # filled by encode()
    sent_time: float = 0.0


class Image(Msg):
    """An RGB or BGR uint8 image (H, W, 3), framed: a camera on a Zenoh topic."""

    kind: Literal["image"] = "image"
    camera: CameraOrEmpty = ""
    seq: int = Field(0, ge=0)
    capture_time: float = 0.0
    encoding: Literal["rgb8", "bgr8"] = "rgb8"
    tensor: TensorInfo | None = None


class Preview(Msg):
    """Encoder -> web view: a small JPEG of one frame (the body, framed), sent at a limited rate."""

    kind: Literal["preview"] = "preview"
    camera: Camera
    seq: int = Field(ge=0)
    capture_time: float
    width: int = Field(ge=1, le=4096)
    height: int = Field(ge=1, le=4096)
    tensor: TensorInfo | None = None  # (nbytes,) uint8: the JPEG


class RawScore(Msg):
    """Memory -> scorer: a frame's raw interestingness (JSON)."""

    kind: Literal["raw"] = "raw"
    camera: Camera
    seq: int
    capture_time: float
    memory: str
    raw: float
    cubes: list[float] = Field(description="score of each memory cube of the frame")
    writes: int = Field(description="writes into the memory after this frame")
    step_ms: float = 0.0
    map: list[list[float]] | None = Field(None, description="local mode: the frame's novelty map (gh rows of gw "
                                          "cells, row 0 at the top, covering the whole frame)")


class RecentScores(Msg):
    """Memory -> a (restarted) scorer: each camera's last raw scores, oldest first (JSON)."""

    kind: Literal["recent"] = "recent"
    memory: str
    scores: list[RawScore]


class Score(Msg):
    """Scorer -> anyone: a frame's smoothed score, rank in the window and decision (JSON)."""

    kind: Literal["score"] = "score"
    camera: Camera
    seq: int
    capture_time: float
    raw: float
    score: float
    rank: int
    window: int
    interesting: bool
    latency_ms: float = Field(0.0, description="capture to scoring")
    map: list[list[float]] | None = Field(None, description="the frame's novelty map, as the memory gave it")


class Event(Msg):
    """Scorer -> anyone: one interesting frame (JSON)."""

    kind: Literal["event"] = "event"
    camera: Camera
    seq: int
    capture_time: float
    score: float
    rank: int


class CameraStatus(Msg):
    """Encoder -> anyone: a camera opened, dropped (will retry), finished or failed (JSON)."""

    kind: Literal["status"] = "status"
    camera: Camera
    state: Literal["open", "dropped", "finished"]
    frames: int = 0
    last_seq: int = -1
    dropped_frames: int = Field(0, description="frames overwritten before the encoder took them (it fell behind)")
    lost_frames: int = Field(0, description="live frames the memory never got because it was unreachable: read "
                             "while no memory listened (a link or router down), or sent and lost in the cut")
    connected: bool = Field(True, description="a memory listens to this camera's features now")
    unscored_frames: int = Field(0, description="frames sent that no memory scored within encoder.ack_timeout "
                                 "(refused, lost, or a memory that hung); flow control stopped waiting for them")
    message: str = ""


# ------------------------------------------------------------------ memory service
class MemoryRequest(Msg):
    """A read, write, online step or learn step on frames (c, H, W) or (B, c, H, W), framed."""

    kind: Literal["request"] = "request"
    op: Literal["read", "write", "step", "learn"]
    camera: CameraOrEmpty = ""
    seq: int = -1
    backbone: str = ""
    tensor: TensorInfo | None = None


class MemoryReply(Msg):
    """The answer to a MemoryRequest; framed with the readings (B, c, H, W) unless a write."""

    kind: Literal["reply"] = "reply"
    op: str
    memory: str
    scores: list[float] = Field(default_factory=list, description="frame scores (read, step, learn)")
    cubes: list[list[float]] = Field(default_factory=list, description="per-cube scores of each frame")
    writes: int
    step_ms: float
    tensor: TensorInfo | None = None


class MemoryState(Msg):
    """What the memory service reports of one memory (JSON)."""

    kind: Literal["state"] = "state"
    name: str
    n: int
    c: int
    h: int
    w: int
    dtype: str
    device: str
    read_rate: float
    write_rate: float
    writes: int
    last_write_time: float | None
    backbone: str
    encoder: str = ""
    cubes_in_use: int
    nbytes: int
    cameras: list[str]
    frames: int = Field(description="feature frames stepped online")
    refused: int = Field(description="publications refused (bad version, shape, values, ...)")
    dropped: int = Field(description="frames dropped because the memory fell behind")
    duplicates: int = Field(0, description="frames refused because the memory has that frame of the camera or a "
                            "later one already (sent again after a cut)")
    reclaimed: int = Field(0, description="cameras forgotten, heard from least recently, to follow a new one beyond "
                           "the cameras a memory follows")
    file: str | None
    saved_time: float | None
    unsaved: bool = Field(False, description="changes since the file was last saved (held in its write log until "
                          "then), which the save loop folds into it within save_every seconds")
    feedback: dict[str, int] = Field(default_factory=dict, description="the operator's feedback taken: "
                                     "interesting, not_interesting")
    pinned: int = Field(0, description="cubes kept for good by 'interesting' feedback")


class StreamPositions(Msg):
    """Memory -> an encoder (re)connecting: the last frame it has of each camera (JSON).

    ``last``: camera -> the highest sequence number taken (stepped, or queued to be); a file
    source resumes after it, a live camera numbers its frames after it."""

    kind: Literal["positions"] = "positions"
    memory: str
    last: dict[str, int] = Field(default_factory=dict)


class RatesRequest(Msg):
    """Change gamma_r / gamma_w live (JSON); a missing one stays as it is."""

    kind: Literal["rates"] = "rates"
    read_rate: float | None = Field(None, gt=0, le=MAX_RATE)
    write_rate: float | None = Field(None, gt=0, le=MAX_RATE)


class FeedbackRequest(Msg):
    """The operator's word on a camera's frame (JSON; in the memory's write log framed with its features):
    not interesting (the memory learns it) or interesting (its patches are kept)."""

    kind: Literal["feedback"] = "feedback"
    camera: Camera = Field(max_length=128)
    seq: int = Field(ge=0)
    interesting: bool
    tensor: TensorInfo | None = None  # (1, C, H, W) float32: the frame's features, in the write log only


class ResetRequest(Msg):
    """Back to a fresh seeded state (JSON); no seed: the configured one."""

    kind: Literal["reset"] = "reset"
    seed: int | None = Field(None, ge=0, le=MAX_SEED)


class Snapshot(Msg):
    """A memory's saved state (the .npz of VisualMemory.save) as the body, framed."""

    kind: Literal["snapshot"] = "snapshot"
    memory: str = ""
    writes: int = 0
    tensor: TensorInfo | None = None  # (nbytes,) uint8


class MergeRequest(Msg):
    """Merge a peer's memory into this one (JSON): the peer's snapshot is fetched over Zenoh."""

    kind: Literal["merge"] = "merge"
    robot: str = Field(description="the peer robot (or base station) whose memory is merged")
    memory: str = Field("main", description="the peer's memory name")

    @field_validator("robot", "memory")
    @classmethod
    def _chunk(cls, v: str) -> str:
        from .keys import check_name
        return check_name(v)


class MergeReply(Msg):
    """What a merge did (JSON)."""

    kind: Literal["merged"] = "merged"
    memory: str
    peer: str
    cubes: dict[str, int] = Field(description="cue -> the peer's cubes written into this memory as keys")
    snapshot_bytes: int = Field(description="bytes of the peer's snapshot that crossed the network")
    state: MemoryState


# ------------------------------------------------------------------ fleet: uplink to the base station
class UplinkEvent(Msg):
    """A robot -> its base station: one interesting frame, framed (the body: a JPEG of at most
    ``fleet.jpeg_bytes``, or none when no picture of the frame was at hand)."""

    kind: Literal["uplink"] = "uplink"
    robot: Robot
    seq: int = Field(ge=0, description="the robot's uplink number: 0, 1, 2, ... in the order sent, none skipped")
    camera: Camera
    frame: int = Field(ge=0, description="the frame's number in the camera's stream")
    image_frame: int = Field(-1, description="the frame the JPEG shows (the encoder's nearest preview; -1: none)")
    capture_time: float
    queued_time: float = Field(description="unix time the robot queued the event")
    score: float
    rank: int
    width: int = Field(0, ge=0, le=4096)
    height: int = Field(0, ge=0, le=4096)
    map: list[list[float]] | None = Field(None, description="the frame's novelty map (rows of cells, row 0 at top)")
    tensor: TensorInfo | None = None  # (nbytes,) uint8: the JPEG


class UplinkAck(Msg):
    """The base station -> a robot: event ``seq`` is stored (JSON); ``duplicate``: it was already."""

    kind: Literal["uplink-ack"] = "uplink-ack"
    robot: Robot
    seq: int
    duplicate: bool = False


class FleetEvent(Msg):
    """The base station's record of an event it stored (JSON, without the JPEG)."""

    kind: Literal["fleet-event"] = "fleet-event"
    robot: Robot
    seq: int
    camera: Camera
    frame: int
    capture_time: float
    score: float
    rank: int
    received_time: float
    jpeg_bytes: int
    map: list[list[float]] | None = None


class FleetPictureRequest(Msg):
    """Anyone -> the base station, on ``fleet/<robot>/events``: the stored JPEG of one of that robot's events
    (the reply: the JPEG's bytes)."""

    kind: Literal["fleet-picture"] = "fleet-picture"
    seq: int = Field(ge=0)


class FleetEvents(Msg):
    """The base station's stored events of a robot (or all), oldest first (JSON)."""

    kind: Literal["fleet-events"] = "fleet-events"
    events: list[FleetEvent]


# ------------------------------------------------------------------ scorer service
class TopEntry(BaseModel):
    seq: int
    score: float


class ScorerTop(Msg):
    """The top frames so far of a camera, best first (JSON)."""

    kind: Literal["top"] = "top"
    camera: Camera
    frames: int
    top: list[TopEntry]


class InterestingAfter(Msg):
    """The fleet's uplink -> the scorer: the interesting frames after these, per camera (JSON; a camera not
    named: all that the scorer keeps)."""

    kind: Literal["interesting-after"] = "interesting-after"
    after: dict[str, int] = {}


class InterestingScores(Msg):
    """The scorer's last interesting frames of a camera, oldest first (JSON): what an uplink that was down
    missed."""

    kind: Literal["interesting"] = "interesting"
    camera: Camera
    scores: list[Score]


class ScorerWindow(Msg):
    """The current sliding window of a camera, oldest first (JSON)."""

    kind: Literal["window"] = "window"
    camera: Camera
    seqs: list[int]
    scores: list[float]


class ErrorReply(Msg):
    """The body of an error reply."""

    kind: Literal["error"] = "error"
    error: str


M = TypeVar("M", bound=Msg)


def _fmt(e: ValidationError, model: type[Msg]) -> str:
    err = e.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or model.__name__
    return f"{model.__name__} message: field '{where}': {err['msg']}"


def to_json(msg: Msg) -> bytes:
    return msg.model_dump_json().encode()


MAX_JSON = 8 << 20  # a JSON message (a score, a state, 32 cameras of recent scores and maps) is smaller


def from_json(data: bytes | bytearray | memoryview, model: type[M]) -> M:
    """Parse a JSON message of the given model, or raise WireError."""
    if len(data) > MAX_JSON:
        raise WireError(f"{model.__name__} message: {len(data)} bytes, more than a JSON message may have ({MAX_JSON})")
    try:
        obj = json.loads(bytes(data))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise WireError(f"{model.__name__} message: not JSON ({len(data)} bytes)") from None
    except RecursionError:
        raise WireError(f"{model.__name__} message: JSON nested too deeply") from None
    return _validate(obj, model)


def _validate(obj: Any, model: type[M]) -> M:
    if not isinstance(obj, dict):
        raise WireError(f"{model.__name__} message: expected a JSON object")
    if obj.get("v", PROTOCOL_VERSION) != PROTOCOL_VERSION:
        raise WireError(f"{model.__name__} message: protocol version {obj.get('v')!r} is not supported "
                        f"(this ivm speaks {PROTOCOL_VERSION})")
    try:
        return model.model_validate(obj)
    except ValidationError as e:
        raise WireError(_fmt(e, model)) from None


def encode(msg: Msg, array: np.ndarray | bytes | None = None) -> bytes:
    """A framed message: header (with ``tensor`` set from the array) and the array's bytes."""
    body = b""
    if isinstance(array, (bytes, bytearray)):
        body = bytes(array)
        msg = msg.model_copy(update={"tensor": TensorInfo(shape=(len(body),), dtype="uint8")})
    elif array is not None:
        a = np.asarray(array)
        name = next((k for k, d in DTYPES.items() if a.dtype.newbyteorder("<") == d), None)
        if name is None:
            raise WireError(f"tensor dtype {a.dtype} cannot be sent (allowed: {', '.join(DTYPES)})")
        body = np.ascontiguousarray(a, dtype=DTYPES[name]).tobytes()
        msg = msg.model_copy(update={"tensor": TensorInfo(shape=a.shape if a.ndim else (1,), dtype=name)})
    header = msg.model_dump_json().encode()
    return _PRELUDE.pack(MAGIC, PROTOCOL_VERSION, len(header)) + header + body


def decode(data: bytes | bytearray | memoryview, model: type[M], finite: bool = True
           ) -> tuple[M, np.ndarray | None]:
    """Split a framed message into its validated header and its tensor (a read-only view).

    Raises WireError for a bad prelude, version, header, size, or (``finite``) NaN/inf values.
    """
    view = memoryview(data).cast("B") if not isinstance(data, bytes) else memoryview(data)
    name = model.__name__
    if len(view) < _PRELUDE.size:
        raise WireError(f"{name} message: {len(view)} bytes is too short to be an ivm message")
    magic, version, hlen = _PRELUDE.unpack_from(view)
    if magic != MAGIC:
        raise WireError(f"{name} message: not an ivm message (bad magic {bytes(magic)!r})")
    if version != PROTOCOL_VERSION:
        raise WireError(f"{name} message: protocol version {version} is not supported "
                        f"(this ivm speaks {PROTOCOL_VERSION})")
    start = _PRELUDE.size
    if hlen > MAX_HEADER or start + hlen > len(view):
        raise WireError(f"{name} message: header length {hlen} does not fit the {len(view)}-byte message")
    try:
        obj = json.loads(bytes(view[start:start + hlen]))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):
        raise WireError(f"{name} message: header is not JSON (or nested too deeply)") from None
    msg = _validate(obj, model)
    body = view[start + hlen:]
    info: TensorInfo | None = getattr(msg, "tensor", None)
    if info is None:
        if len(body):
            raise WireError(f"{name} message: {len(body)} body bytes but no tensor described in the header")
        return msg, None
    if len(body) != info.nbytes:
        raise WireError(f"{name} message: body is {len(body)} bytes, but shape {list(info.shape)} "
                        f"{info.dtype} needs {info.nbytes}")
    arr = np.frombuffer(body, dtype=DTYPES[info.dtype]).reshape(info.shape)
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise WireError(f"{name} message: tensor contains NaN or infinite values")
    return msg, arr


def error_body(message: str) -> bytes:
    return to_json(ErrorReply(error=message))


def error_text(data: bytes | bytearray | memoryview) -> str:
    """The message of an error reply (ours as JSON, or Zenoh's own text such as 'Timeout')."""
    try:
        return from_json(data, ErrorReply).error
    except WireError:
        return bytes(data).decode(errors="replace").strip() or "error reply without a message"
