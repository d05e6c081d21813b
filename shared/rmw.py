"""ROS 2 messages over rmw_zenoh, without ROS: key expressions, CDR coding, attachments, liveliness.

Pure: no Zenoh session and no service here (the encoder, the ROS 2 bridge and the bag reader use it).
Facts from rmw_zenoh (Jazzy and later; ``docs/design.md`` and ``liveliness_utils.cpp``):

* a topic is the key ``<domain>/<name without leading slash>/<pkg>::msg::dds_::<Type>_/<type hash>``;
* the payload is CDR little-endian with its 4-byte encapsulation header ``00 01 00 00``;
* each sample carries an attachment: int64 sequence number, int64 source time (ns), the publisher GID
  as a length byte and that many bytes (16 on Jazzy);
* ROS tools discover entities by liveliness tokens under ``@ros2_lv/<domain>/...`` (``node_token``,
  ``entity_token``; ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp``): a node ``NN`` and each of its
  publishers ``MP`` and subscriptions ``MS``;
* an entity's GID is XXH3-128 of its liveliness key: the low 64 bits then the high 64 bits, each
  little-endian (``gid``; zero-padded to Humble's 24-byte GIDs);
* a publisher uses congestion control DROP, except BLOCK for reliable keep-all QoS
  (``rmw_publisher_data.cpp``; ``blocks``).

Messages are coded by ``rosbags`` (its ROS 2 Humble typestore: sensor_msgs, std_msgs are the same in
later distributions, and so are their type hashes).

Example::

    >>> topic_key("/camera/image_raw", IMAGE, 0)
    '0/camera/image_raw/sensor_msgs::msg::dds_::Image_/*'
    >>> Attachment.decode(Attachment(7, 5, bytes(16)).encode()).seq
    7
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
FLOAT32 = "std_msgs/msg/Float32"
STRING = "std_msgs/msg/String"
IMAGE_TYPES = (IMAGE, COMPRESSED)
LIVELINESS_PREFIX = "@ros2_lv"
ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")  # node, publisher, subscription, service, client
# QoS as rmw_zenoh writes it: reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,s,ns with
# each field left empty where it is rmw_zenoh's default (reliable, volatile, keep last 42, infinite durations)
DEFAULT_QOS = "::,10:,:,:,,"  # reliable, volatile, keep last 10 (the rmw default profile)
SENSOR_QOS = "2::,5:,:,:,,"  # best effort, volatile, keep last 5 (rmw_qos_profile_sensor_data): what ivm reads with
GID_SIZE = 16  # Jazzy and later; Humble's rmw has 24-byte GIDs
HUMBLE_GID_SIZE = 24
HUMBLE_HASH = "TypeHashNotSupported"  # what Humble's rmw_zenoh puts where later distributions put the RIHS01 hash
MAX_DOMAIN = 232
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
TOPIC_RE = re.compile(r"^(/[A-Za-z_][A-Za-z0-9_]*)+$")
# Image encodings: channels, numpy dtype
ENCODINGS: dict[str, tuple[int, str]] = {
    "rgb8": (3, "u1"), "bgr8": (3, "u1"), "rgba8": (4, "u1"), "bgra8": (4, "u1"), "mono8": (1, "u1"),
    "8UC1": (1, "u1"), "8UC3": (3, "u1"), "mono16": (1, "u2"), "16UC1": (1, "u2"),
    "yuv422": (2, "u1"), "uyvy": (2, "u1"), "yuv422_yuy2": (2, "u1"), "yuyv": (2, "u1"),
}
YUV = {"yuv422": cv2.COLOR_YUV2RGB_UYVY, "uyvy": cv2.COLOR_YUV2RGB_UYVY, "yuv422_yuy2": cv2.COLOR_YUV2RGB_YUY2,
       "yuyv": cv2.COLOR_YUV2RGB_YUY2}


class RosError(ValueError):
    """A ROS 2 message, key, token or bag that cannot be used (the message says why, in one line)."""


@cache
def typestore():
    """The rosbags typestore of ROS 2 messages (built once)."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_HUMBLE)


# ---------------------------------------------------------------------------- names and keys
def domain_id(environ: Mapping[str, str] | None = None) -> int:
    """ROS_DOMAIN_ID from the environment (default 0)."""
    raw = (os.environ if environ is None else environ).get("ROS_DOMAIN_ID", "").strip() or "0"
    if not raw.isdigit() or int(raw) > MAX_DOMAIN:
        raise RosError(f"ROS_DOMAIN_ID {raw!r}: expected an integer 0..{MAX_DOMAIN}")
    return int(raw)


def check_topic(name: str) -> str:
    """A fully qualified ROS 2 topic name ('/camera/image_raw'); a trailing slash is dropped."""
    name = name.rstrip("/") if name != "/" else name
    if not TOPIC_RE.match(name):
        raise RosError(f"ROS topic {name!r}: expected a fully qualified name like /camera/image_raw "
                       "(letters, digits, '_', each part not starting with a digit)")
    return name


def dds_type(msgtype: str) -> str:
    """'sensor_msgs/msg/Image' -> 'sensor_msgs::msg::dds_::Image_' (the type chunk of rmw_zenoh keys)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def msgtype_of(dds: str) -> str:
    """'sensor_msgs::msg::dds_::Image_' -> 'sensor_msgs/msg/Image'."""
    parts = dds.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        raise RosError(f"type {dds!r}: expected <pkg>::msg::dds_::<Type>_")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def type_hash(msgtype: str) -> str:
    """The RIHS01 type hash of a message type, as ROS 2 Iron and later publish it."""
    return typestore().hash_rihs01(msgtype)


def topic_key(topic: str, msgtype: str, domain: int = 0, hash_: str | None = "*") -> str:
    """The Zenoh key of a ROS 2 topic; ``hash_`` '*' matches any type hash (Humble writes none), None the real one."""
    return f"{domain}/{check_topic(topic)[1:]}/{dds_type(msgtype)}/{type_hash(msgtype) if hash_ is None else hash_}"


@dataclass(frozen=True)
class TopicKey:
    domain: int
    topic: str
    msgtype: str
    type_hash: str


def parse_topic_key(key: str) -> TopicKey:
    """The parts of a rmw_zenoh topic key."""
    parts = str(key).split("/")
    if len(parts) < 4 or not parts[0].isdigit():
        raise RosError(f"key {key}: expected <domain>/<topic>/<type>/<hash>")
    return TopicKey(int(parts[0]), "/" + "/".join(parts[1:-2]), msgtype_of(parts[-2]), parts[-1])


# ---------------------------------------------------------------------------- attachment
@dataclass(frozen=True)
class Attachment:
    """The attachment rmw_zenoh puts on every sample: sequence number, source time (ns), publisher GID."""

    seq: int
    stamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        if not 0 < len(self.gid) < 128:
            raise RosError(f"attachment GID of {len(self.gid)} bytes: expected 1..127 (16 on Jazzy)")
        return struct.pack("<qqB", self.seq, self.stamp_ns, len(self.gid)) + bytes(self.gid)

    @classmethod
    def decode(cls, data: bytes) -> Attachment:
        if len(data) < 17 or data[16] >= 128 or len(data) != 17 + data[16]:
            raise RosError(f"attachment of {len(data)} bytes: expected int64 seq, int64 time, a GID of "
                           f"{GID_SIZE} bytes with its length")
        seq, stamp, n = struct.unpack_from("<qqB", data)
        return cls(seq, stamp, bytes(data[17:17 + n]))


# ---------------------------------------------------------------------------- liveliness tokens
def mangle(name: str) -> str:
    """A name as one key chunk: '/' becomes '%' (an empty namespace '/' is '%')."""
    return name.replace("/", "%") or "%"


def node_token(domain: int, zid: str, node_id: int, namespace: str, node: str, enclave: str = "/") -> str:
    """The liveliness key of a ROS 2 node."""
    return f"{LIVELINESS_PREFIX}/{domain}/{zid}/{node_id}/{node_id}/NN/{mangle(enclave)}/{mangle(namespace)}/{node}"


def entity_token(domain: int, zid: str, node_id: int, entity_id: int, kind: str, namespace: str, node: str,
                 topic: str, msgtype: str, qos: str = DEFAULT_QOS, enclave: str = "/", hash_: str | None = None) -> str:
    """The liveliness key of a publisher (MP) or subscription (MS) of a node (``hash_`` None: the RIHS01 hash)."""
    if kind not in ENTITY_KINDS[1:]:
        raise RosError(f"entity kind {kind!r}: one of {', '.join(ENTITY_KINDS[1:])}")
    return (f"{LIVELINESS_PREFIX}/{domain}/{zid}/{node_id}/{entity_id}/{kind}/{mangle(enclave)}/{mangle(namespace)}/"
            f"{node}/{mangle(check_topic(topic))}/{dds_type(msgtype)}/{hash_ or type_hash(msgtype)}/{qos}")


def gid(token_key: str, size: int = GID_SIZE) -> bytes:
    """The GID rmw_zenoh gives the entity of a liveliness key: XXH3-128 of the key, low then high 64 bits, each
    little-endian (a little-endian u128), zero-padded to ``size`` bytes (24 on Humble)."""
    import xxhash
    if size < 16:
        raise RosError(f"GID of {size} bytes: at least 16")
    return xxhash.xxh3_128_intdigest(token_key.encode()).to_bytes(16, "little") + bytes(size - 16)


def blocks(qos: str) -> bool:
    """Whether rmw_zenoh publishes with congestion control BLOCK under this QoS key (reliable keep-all), else DROP."""
    parts = qos.split(":")
    if len(parts) < 6:
        raise RosError(f"QoS {qos!r}: expected rmw_zenoh's reliability:durability:history,depth:... (6 fields)")
    return parts[2].split(",")[0] == "2" and parts[0] in ("", "1")  # KEEP_ALL = 2; RELIABLE = 1 (the default)


@dataclass(frozen=True)
class Token:
    domain: int
    zid: str
    node_id: int
    entity_id: int
    kind: str
    enclave: str
    namespace: str
    node: str
    topic: str = ""
    msgtype: str = ""
    type_hash: str = ""
    qos: str = ""
    extra: tuple[str, ...] = ()  # fields after the QoS, which later distributions may add


def parse_token(key: str) -> Token:
    """The parts of a rmw_zenoh liveliness key (node or entity); names unmangled.

    As rmw_zenoh's own parser (``Entity::make``): at least 9 parts, none empty; an entity (not ``NN``)
    has at least 13, and parts after the QoS (a later distribution's) are kept in ``extra``, not refused."""
    parts = str(key).split("/")
    entity = len(parts) > 5 and parts[5] in ENTITY_KINDS[1:]
    if (len(parts) < (13 if entity else 9) or parts[0] != LIVELINESS_PREFIX or parts[5] not in ENTITY_KINDS
            or "" in parts):
        raise RosError(f"liveliness key {key}: expected {LIVELINESS_PREFIX}/<domain>/<zid>/<node>/<id>/<kind>/"
                       "<enclave>/<namespace>/<name>[/<topic>/<type>/<hash>/<qos>], no empty part")
    if not (parts[1].isdigit() and parts[3].isdigit() and parts[4].isdigit()):
        raise RosError(f"liveliness key {key}: domain, node id and entity id must be integers")
    un = lambda s: s.replace("%", "/")  # noqa: E731
    topic = (un(parts[9]), msgtype_of(parts[10]), parts[11], parts[12], tuple(parts[13:])) if entity else ()
    return Token(int(parts[1]), parts[2], int(parts[3]), int(parts[4]), parts[5], un(parts[6]), un(parts[7]),
                 un(parts[8]), *topic)


# ---------------------------------------------------------------------------- messages
def encode(msg: Any, msgtype: str) -> bytes:
    """A rosbags message object as CDR bytes (with the encapsulation header)."""
    return bytes(typestore().serialize_cdr(msg, msgtype))


def decode(data: bytes, msgtype: str) -> Any:
    """CDR bytes as a rosbags message object; RosError when they are not one."""
    try:
        return typestore().deserialize_cdr(data, msgtype)
    except Exception as e:  # noqa: BLE001 - rosbags raises SerdeError, struct.error, IndexError, ...
        raise RosError(f"not a CDR {msgtype} ({len(data)} bytes: {type(e).__name__}: {e})") from None


def header(stamp: float, frame_id: str = "") -> Any:
    """A std_msgs/Header at ``stamp`` (unix seconds)."""
    t = typestore().types
    ns = max(0, round(stamp * 1e9))
    return t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                    frame_id=frame_id)


def stamp_of(msg: Any) -> float:
    """The header stamp of a message in unix seconds (0.0 when unset)."""
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def image_msg(image: np.ndarray, stamp: float = 0.0, frame_id: str = "", encoding: str = "rgb8") -> bytes:
    """A sensor_msgs/Image as CDR: ``image`` (H, W[, C]) uint8 or uint16, in ``encoding``."""
    if encoding not in ENCODINGS:
        raise RosError(f"image encoding {encoding!r}: one of {', '.join(ENCODINGS)}")
    ch, dt = ENCODINGS[encoding]
    arr = np.ascontiguousarray(image, dtype=np.dtype(dt).newbyteorder("<"))
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] != ch:
        raise RosError(f"image of shape {image.shape}: {encoding} has {ch} channel(s)")
    h, w = arr.shape[:2]
    msg = typestore().types[IMAGE](header=header(stamp, frame_id), height=h, width=w, encoding=encoding,
                                   is_bigendian=0, step=w * ch * arr.itemsize,
                                   data=np.frombuffer(arr.tobytes(), dtype=np.uint8))
    return encode(msg, IMAGE)


def compressed_msg(data: bytes, stamp: float = 0.0, frame_id: str = "", fmt: str = "jpeg") -> bytes:
    """A sensor_msgs/CompressedImage as CDR around encoded bytes (JPEG or PNG)."""
    msg = typestore().types[COMPRESSED](header=header(stamp, frame_id), format=fmt,
                                        data=np.frombuffer(bytes(data), dtype=np.uint8))
    return encode(msg, COMPRESSED)


def float32_msg(value: float) -> bytes:
    return encode(typestore().types[FLOAT32](data=float(value)), FLOAT32)


def string_msg(text: str) -> bytes:
    return encode(typestore().types[STRING](data=text), STRING)


def image_from_msg(msg: Any, msgtype: str) -> np.ndarray:
    """RGB uint8 (H, W, 3) of a decoded Image or CompressedImage (jpeg, png).

    Image encodings: rgb8, bgr8, rgba8, bgra8, mono8 / 8UC1, 8UC3 (OpenCV's BGR order), mono16 / 16UC1
    (divided by 256, as cv_bridge does), yuv422 / uyvy and yuv422_yuy2 / yuyv (even widths).
    """
    if msgtype == COMPRESSED:
        fmt = str(msg.format).lower()
        if "compresseddepth" in fmt or not any(f in fmt for f in ("jpeg", "jpg", "png")):
            raise RosError(f"CompressedImage format {msg.format!r}: only jpeg and png are read")
        return decode_encoded(np.asarray(msg.data, dtype=np.uint8), f"CompressedImage ({msg.format})")
    if msgtype != IMAGE:
        raise RosError(f"message type {msgtype}: expected {IMAGE} or {COMPRESSED}")
    enc, h, w, step = str(msg.encoding), int(msg.height), int(msg.width), int(msg.step)
    if enc not in ENCODINGS:
        raise RosError(f"Image encoding {enc!r}: one of {', '.join(ENCODINGS)}")
    ch, dt = ENCODINGS[enc]
    itemsize = np.dtype(dt).itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h < 1 or w < 1 or step < w * ch * itemsize or data.size < step * h:
        raise RosError(f"Image {w}x{h} {enc}, step {step}: {data.size} bytes of data, expected "
                       f"{max(step, w * ch * itemsize) * max(h, 1)}")
    rows = data[:step * h].reshape(h, step)[:, :w * ch * itemsize]
    px = rows.copy().view(np.dtype(dt).newbyteorder(">" if msg.is_bigendian else "<")).reshape(h, w, ch)
    if enc in YUV:
        if w % 2:
            raise RosError(f"Image {w}x{h} {enc}: 4:2:2 needs an even width")
        return cv2.cvtColor(np.ascontiguousarray(px), YUV[enc])
    if itemsize == 2:
        px = (px >> 8).astype(np.uint8)  # 16-bit to 8-bit as cv_bridge does (value / 256)
    if ch == 1:
        return np.repeat(px, 3, axis=2)
    if enc.startswith("bgr") or enc == "8UC3":
        px = px[..., 2::-1]
    return np.ascontiguousarray(px[..., :3])


def decode_encoded(data: bytes | np.ndarray, what: str = "image") -> np.ndarray:
    """JPEG or PNG (any encoded image) bytes as RGB uint8; RosError when they are not a decodable image."""
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) else data
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if bgr is None:
        raise RosError(f"{what}, {buf.size} bytes: not a decodable image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def decode_image(data: bytes, msgtype: str) -> tuple[np.ndarray, float]:
    """(RGB uint8 image, header stamp in unix seconds) of a CDR Image or CompressedImage."""
    msg = decode(data, msgtype)
    return image_from_msg(msg, msgtype), stamp_of(msg)


# ---------------------------------------------------------------------------- bags
def is_bag(path: str | Path) -> bool:
    """A ROS 1 .bag, a rosbag2 folder (metadata.yaml) or a rosbag2 .mcap/.db3 file."""
    p = Path(path)
    return (p.is_dir() and (p / "metadata.yaml").is_file()) or (p.is_file() and p.suffix.lower() in BAG_SUFFIXES)


def bag_paths(path: str | Path) -> list[Path]:
    """What rosbags' AnyReader opens for a bag given as a folder, a .bag file, or a .mcap/.db3 of a folder."""
    p = Path(path)
    if p.is_dir():
        if not (p / "metadata.yaml").is_file():
            raise RosError(f"bag {p}: a rosbag2 folder needs its metadata.yaml")
        return [p]
    if p.suffix.lower() == ".bag":
        return [p]
    if p.suffix.lower() in (".mcap", ".db3") and (p.parent / "metadata.yaml").is_file():
        return [p.parent]
    raise RosError(f"bag {p}: a .mcap/.db3 file is read with the metadata.yaml of its folder (give the folder "
                   "that `ros2 bag record` wrote)")


@dataclass(frozen=True)
class BagFrame:
    index: int  # the message's position among the topic's messages
    image: np.ndarray  # RGB uint8
    stamp: float  # header stamp, unix seconds
    log_time_ns: int  # when the bag recorded it


def bag_image_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """{topic: (msgtype, message count)} of the Image and CompressedImage topics of a bag."""
    from rosbags.highlevel import AnyReader
    try:
        with AnyReader(bag_paths(path), default_typestore=typestore()) as reader:
            out: dict[str, tuple[str, int]] = {}
            for c in reader.connections:
                if c.msgtype in IMAGE_TYPES:
                    out[c.topic] = (c.msgtype, out.get(c.topic, ("", 0))[1] + c.msgcount)
            return out
    except RosError:
        raise
    except Exception as e:  # noqa: BLE001 - rosbags' errors, unreadable files
        raise RosError(f"bag {path}: cannot be read ({type(e).__name__}: {e})") from None


def read_bag(path: str | Path, topic: str | None = None, errors: list[str] | None = None) -> Iterator[BagFrame]:
    """The images of one topic of a bag, in message order; others topics are ignored.

    Without ``topic`` the bag must have exactly one image topic.  A message that cannot be decoded
    is skipped and its reason appended to ``errors`` (its index is still counted).
    """
    from rosbags.highlevel import AnyReader
    try:
        reader = AnyReader(bag_paths(path), default_typestore=typestore())
        reader.open()
    except RosError:
        raise
    except Exception as e:  # noqa: BLE001
        raise RosError(f"bag {path}: cannot be read ({type(e).__name__}: {e})") from None
    try:
        images = {c.topic: c.msgtype for c in reader.connections if c.msgtype in IMAGE_TYPES}
        if topic is None:
            if len(images) != 1:
                raise RosError(f"bag {path}: give --topic, one of its image topics: {', '.join(images) or 'none'}")
            topic = next(iter(images))
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise RosError(f"bag {path}: no topic {topic} (image topics: {', '.join(images) or 'none'})")
        if conns[0].msgtype not in IMAGE_TYPES:
            raise RosError(f"bag {path}: topic {topic} is {conns[0].msgtype}, not an image type")
        for i, (conn, t, raw) in enumerate(reader.messages(connections=conns)):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                yield BagFrame(i, image_from_msg(msg, conn.msgtype), stamp_of(msg), t)
            except Exception as e:  # noqa: BLE001 - one bad message must not end the bag
                if errors is not None:
                    errors.append(f"bag {Path(path).name} {topic} message {i}: {str(e).splitlines()[0]}")
    finally:
        reader.close()
