"""ROS 2 without ROS: rmw_zenoh keys, CDR made by rosbags, bags written by rosbags' writers.

A Python Zenoh router stands in for rmw_zenohd (it listens where ``ivm up`` would put its hub, so
``ivm up`` must attach to it as a client); the test publishes sensor_msgs images on the exact
rmw_zenoh keys with attachments from a client session, and reads ivm's ROS outputs back as ROS
tools would: by key, decoded with rosbags as their declared types, found through liveliness tokens.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
import zenoh
from zenoh.ext import Int64, z_serialize

from ivm.netutil import free_port
from services.encoder.sources import FrameSource, SourceError, resize
from shared import rmw
from shared.config import ZenohSettings, load_deploy
from shared.transport import zenoh_config
from tests.conftest import IVM, clean_env, run_ivm, wait_for

TOPIC = "/camera/image_raw"
DOMAIN = 7
FRAMES = 250  # every frame of bikes.mp4, as the issue asks: scene cuts at 30, 187, 242
SIZE = 160  # the runs' input size: the bags hold the frames at that size, as the video's are resized
PREFIX = 80  # frames of the db3 bag: online scores of a prefix equal the whole run's (no frame sees later ones)


def jpeg(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()


def bikes_frames(video: Path, n: int, size: int | tuple[int, int] = 320) -> list[np.ndarray]:
    """The first n frames of the clip, RGB, resized as ivm's sources resize them."""
    cap = cv2.VideoCapture(str(video))
    out = []
    while len(out) < n:
        ok, bgr = cap.read()
        if not ok:
            break
        out.append(resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), size))
    cap.release()
    return out


# ---------------------------------------------------------------------------- the pure core
def test_attachment_is_rmw_zenohs_layout():
    gid = bytes(range(16))
    att = rmw.Attachment(41, 1_700_000_000_123_456_789, gid)
    assert att.encode() == z_serialize((Int64(41), Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert rmw.Attachment.decode(att.encode()) == att
    for bad in (b"", b"x" * 16, att.encode()[:-1], att.encode() + b"\0"):
        with pytest.raises(rmw.RosError):
            rmw.Attachment.decode(bad)


def test_keys_and_tokens():
    assert rmw.topic_key(TOPIC, rmw.IMAGE, 0) == "0/camera/image_raw/sensor_msgs::msg::dds_::Image_/*"
    key = rmw.topic_key("/ivm/front/score", rmw.FLOAT32, 3, None)
    assert key == ("3/ivm/front/score/std_msgs::msg::dds_::Float32_/"
                   "RIHS01_7170d3d8f841f7be3172ce5f4f59f3a4d7f63b0447e8b33327601ad64d83d6e2")
    assert rmw.parse_topic_key(key) == rmw.TopicKey(3, "/ivm/front/score", rmw.FLOAT32, key.rsplit("/", 1)[1])
    tok = rmw.entity_token(0, "ab12", 0, 3, "MP", "/", "ivm", "/ivm/front/heatmap/compressed", rmw.COMPRESSED)
    assert tok.startswith("@ros2_lv/0/ab12/0/3/MP/%/%/ivm/%ivm%front%heatmap%compressed/"
                          "sensor_msgs::msg::dds_::CompressedImage_/RIHS01_")
    t = rmw.parse_token(tok)
    assert (t.kind, t.topic, t.msgtype, t.qos) == ("MP", "/ivm/front/heatmap/compressed", rmw.COMPRESSED,
                                                   rmw.DEFAULT_QOS)
    assert rmw.parse_token(rmw.node_token(5, "ab12", 0, "/", "ivm")).kind == "NN"
    for bad in ("camera/image_raw", "/camera//x", "/9lives", "/a b"):
        with pytest.raises(rmw.RosError):
            rmw.check_topic(bad)
    with pytest.raises(rmw.RosError):
        rmw.parse_token("@ros2_lv/0/zid/0/1/XX/%/%/ivm")
    assert rmw.domain_id({"ROS_DOMAIN_ID": "42"}) == 42 and rmw.domain_id({}) == 0
    with pytest.raises(rmw.RosError):
        rmw.domain_id({"ROS_DOMAIN_ID": "999"})


# Expected strings written from rmw_zenoh's own formats: ros2/rmw_zenoh, rmw_zenoh_cpp/src/detail/liveliness_utils.cpp
# (Entity::Entity: the key's parts AdminSpace/DomainId/Zid/Nid/Id/EntityStr/Enclave/Namespace/NodeName/TopicName/
# TopicType/TopicTypeHash/TopicQoS, '/' mangled to '%'; qos_to_keyexpr: a field is empty where it equals the default
# of qos.cpp (reliable, volatile, keep last 42); the GID is simplified_XXH3_128bits of the whole key, low64 then
# high64 memcpy'd) and rmw_publisher_data.cpp (Z_CONGESTION_CONTROL_DROP unless KEEP_ALL and RELIABLE).
IMAGE_HASH = "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
ZID = "1f2e3d4c5b6a79880796a5b4c3d2e1f0"


def test_liveliness_tokens_gids_and_congestion_are_rmw_zenohs():
    assert rmw.node_token(0, ZID, 0, "/", "ivm_encoder") == f"@ros2_lv/0/{ZID}/0/0/NN/%/%/ivm_encoder"
    assert rmw.entity_token(0, ZID, 0, 1, "MS", "/", "ivm_encoder", "/camera/image_raw", rmw.IMAGE,
                             qos=rmw.SENSOR_QOS) == (
        f"@ros2_lv/0/{ZID}/0/1/MS/%/%/ivm_encoder/%camera%image_raw/sensor_msgs::msg::dds_::Image_/{IMAGE_HASH}/"
        "2::,5:,:,:,,")  # best effort (2), volatile and keep last (defaults: empty), depth 5
    assert rmw.entity_token(7, ZID, 0, 2, "MS", "/robot", "ivm_run", "/camera/image_raw", rmw.IMAGE,
                             qos=rmw.SENSOR_QOS, hash_=rmw.HUMBLE_HASH) == (
        f"@ros2_lv/7/{ZID}/0/2/MS/%/%robot/ivm_run/%camera%image_raw/sensor_msgs::msg::dds_::Image_/"
        "TypeHashNotSupported/2::,5:,:,:,,")
    assert rmw.DEFAULT_QOS == "::,10:,:,:,,"  # reliable, volatile, keep last 10: only the depth differs
    # XXH3-128("") = 0x99aa06d3014798d8_6001c324468d497f (xxHash's test vector): low64 LE, then high64 LE
    assert rmw.gid("") == bytes.fromhex("7f498d4624c30160" "d8984701d306aa99")
    tok = rmw.node_token(0, ZID, 0, "/", "ivm")
    import xxhash
    assert rmw.gid(tok) == xxhash.xxh3_128_digest(tok.encode())[::-1]
    assert rmw.gid(tok, 24) == rmw.gid(tok) + bytes(8)  # Humble's 24-byte GID: the rest zero ({}-initialised)
    assert not rmw.blocks(rmw.DEFAULT_QOS) and not rmw.blocks(rmw.SENSOR_QOS)  # keep last: DROP
    assert rmw.blocks("::2,:,:,:,,") and rmw.blocks("1::2,:,:,:,,")  # reliable keep all: BLOCK
    assert not rmw.blocks("2::2,:,:,:,,")  # best effort keep all: DROP


def test_tokens_of_later_distributions_parse():
    ms = (f"@ros2_lv/0/{ZID}/3/9/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
          "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,")
    t = rmw.parse_token(ms)
    assert (t.domain, t.zid, t.node_id, t.entity_id, t.kind, t.node, t.topic, t.msgtype, t.qos, t.extra) == (
        0, ZID, 3, 9, "MS", "listener", "/chatter", rmw.STRING, "::,7:,:,:,,", ())
    later = rmw.parse_token(ms + "/type_description_v2/more")  # rmw_zenoh reads parts up to the QoS, so do we
    assert later.extra == ("type_description_v2", "more") and later.qos == "::,7:,:,:,,"
    assert rmw.parse_token(f"@ros2_lv/0/{ZID}/3/3/NN/%/%/listener/extra").kind == "NN"
    for bad in (ms.rsplit("/", 1)[0],  # an entity without its QoS
                ms.replace("/listener/", "//"),  # an empty part
                f"@ros2_lv/0/{ZID}/3/3/NN/%/%"):  # no node name
        with pytest.raises(rmw.RosError):
            rmw.parse_token(bad)


def test_a_ros2_camera_declares_its_node_and_subscriptions():
    """What ``ros2 node list`` and ``ros2 topic info`` read: ivm's node and an MS token per image type; and a
    publisher that waits for subscribers (as rmw_zenoh's do) finds one."""
    from services.encoder.ros_images import Ros2Images
    from shared.ros2_node import RosNode
    port = free_port()
    with zenoh.open(zenoh_config(ZenohSettings(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{port}"]))) as s:
        for humble in (False, True):
            node = RosNode(s, 4, "ivm_encoder", humble=humble)
            cam = Ros2Images(s, "/front/image_raw", print, node=node)
            toks = [rmw.parse_token(str(r.ok.key_expr)) for r in s.liveliness().get("@ros2_lv/4/**")]
            zid = str(s.info.zid())
            assert sorted((t.kind, t.node, t.zid, t.topic, t.msgtype, t.type_hash, t.qos) for t in toks) == sorted(
                [("NN", "ivm_encoder", zid, "", "", "", "")]
                + [("MS", "ivm_encoder", zid, "/front/image_raw", m,
                    rmw.HUMBLE_HASH if humble else rmw.type_hash(m), rmw.SENSOR_QOS) for m in rmw.IMAGE_TYPES])
            assert sorted(t.entity_id for t in toks) == [0, 1, 2]
            pub = s.declare_publisher(rmw.topic_key("/front/image_raw", rmw.IMAGE, 4, None))
            assert pub.matching_status.matching
            pub.undeclare()
            cam.undeclare()
            node.close()
            assert not list(s.liveliness().get("@ros2_lv/4/**"))


def test_image_encodings_decode_to_rgb():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 7, 3), dtype=np.uint8)
    for enc, arr in (("rgb8", rgb), ("bgr8", rgb[..., ::-1]), ("rgba8", np.dstack([rgb, rgb[..., :1]])),
                     ("bgra8", np.dstack([rgb[..., ::-1], rgb[..., :1]]))):
        out, stamp = rmw.decode_image(rmw.image_msg(arr, 12.25, "cam", enc), rmw.IMAGE)
        assert np.array_equal(out, rgb) and stamp == 12.25, enc
    mono = rgb[..., 0]
    out, _ = rmw.decode_image(rmw.image_msg(mono, 0, "", "mono8"), rmw.IMAGE)
    assert np.array_equal(out, np.dstack([mono] * 3))
    m16 = (mono.astype(np.uint16) << 8) | 0x7F  # 16-bit mono is scaled to 8 bits (value / 256)
    out, _ = rmw.decode_image(rmw.image_msg(m16, 0, "", "mono16"), rmw.IMAGE)
    assert np.array_equal(out[..., 1], mono)
    # 4:2:2: a pixel pair is U Y V Y (yuv422, UYVY) or Y U Y V (yuv422_yuy2); no chroma gives grey
    luma = np.array([[40, 40, 200, 200, 90, 90]] * 2, np.uint8)
    uyvy = np.stack([np.full_like(luma, 128), luma], axis=2)  # (U|V, Y) per pixel
    yuyv = uyvy[..., ::-1]
    outs = [rmw.decode_image(rmw.image_msg(a, 0, "", e), rmw.IMAGE)[0] for a, e in ((uyvy, "yuv422"),
                                                                                       (yuyv, "yuv422_yuy2"))]
    assert np.array_equal(outs[0], outs[1]) and outs[0].shape == (2, 6, 3)
    assert (outs[0].max(axis=2) - outs[0].min(axis=2)).max() <= 1  # grey
    assert outs[0][0, 0, 0] < outs[0][0, 4, 0] < outs[0][0, 2, 0]  # brightness follows Y
    with pytest.raises(rmw.RosError, match="even width"):
        rmw.decode_image(rmw.image_msg(uyvy[:, :5], 0, "", "yuv422"), rmw.IMAGE)
    png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))[1].tobytes()
    out, stamp = rmw.decode_image(rmw.compressed_msg(png, 3.5, "cam", "png"), rmw.COMPRESSED)
    assert np.array_equal(out, rgb) and stamp == 3.5
    jpg, _ = rmw.decode_image(rmw.compressed_msg(jpeg(rgb), 0, "", "rgb8; jpeg compressed bgr8"),
                               rmw.COMPRESSED)
    assert jpg.shape == rgb.shape


def bad_messages() -> list[tuple[str, bytes, str]]:
    """(msgtype, payload, what the refusal says) for garbage, an unknown encoding, a wrong size, bad JPEG."""
    t = rmw.typestore().types
    yuv = rmw.encode(t[rmw.IMAGE](header=rmw.header(1.0), height=2, width=2, encoding="32FC1", is_bigendian=0,
                                    step=8, data=np.zeros(16, np.uint8)), rmw.IMAGE)
    short = rmw.encode(t[rmw.IMAGE](header=rmw.header(1.0), height=20, width=20, encoding="rgb8", is_bigendian=0,
                                      step=60, data=np.zeros(100, np.uint8)), rmw.IMAGE)
    return [(rmw.IMAGE, b"\x00\x01garbage bytes", "not a CDR"), (rmw.IMAGE, yuv, "encoding '32FC1'"),
            (rmw.IMAGE, short, "100 bytes of data"),
            (rmw.COMPRESSED, rmw.compressed_msg(b"not a jpeg", 1.0), "not a decodable image"),
            (rmw.COMPRESSED, rmw.compressed_msg(b"x", 1.0, fmt="tiff"), "only jpeg and png")]


def test_bad_messages_are_one_line_errors():
    for msgtype, payload, says in bad_messages():
        with pytest.raises(rmw.RosError) as e:
            rmw.decode_image(payload, msgtype)
        assert says in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_zenoh_config_file_is_used_as_written(tmp_path):
    f = tmp_path / "zenoh.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:17447"] }, '
                 'scouting: { multicast: { enabled: false } } }  // a comment: JSON5')
    conf = zenoh_config(load_deploy(overrides={"zenoh.config_file": str(f)}, environ={}).zenoh)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:17447"]
    # what is given explicitly still wins, and --cfg KEY:VALUE comes last
    z = load_deploy(overrides={"zenoh.config_file": str(f), "zenoh.connect": ["tcp/127.0.0.1:9"],
                               "zenoh.cfg": ["transport/link/tx/lease:1234", "mode:\"peer\""]}, environ={}).zenoh
    conf = zenoh_config(z)
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 1234
    assert json.loads(conf.get_json("mode")) == "peer"
    # without a file: ivm's own defaults
    conf = zenoh_config(ZenohSettings())
    assert json.loads(conf.get_json("mode")) == "peer" and json.loads(conf.get_json("listen/endpoints")) == [
        "tcp/127.0.0.1:0"]
    with pytest.raises(RuntimeError, match="unknown key"):
        zenoh_config(ZenohSettings(cfg=["no/such/key:1"]))
    with pytest.raises(ValueError, match="KEY:VALUE"):
        ZenohSettings(cfg=["nocolon"])


# ---------------------------------------------------------------------------- bags
def write_bag(path: Path, frames: list[np.ndarray], storage: str, compressed: bool, t0: float = 1.7e9) -> None:
    """A rosbag2 bag of the frames on TOPIC (Image rgb8, or CompressedImage png) plus an unrelated topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    ts = rmw.typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        msgtype = rmw.COMPRESSED if compressed else rmw.IMAGE
        cam = w.add_connection(TOPIC + ("/compressed" if compressed else ""), msgtype, typestore=ts)
        other = w.add_connection("/rosout_text", rmw.STRING, typestore=ts)
        for i, f in enumerate(frames):
            stamp = t0 + i / 30
            if compressed:
                png = cv2.imencode(".png", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))[1].tobytes()
                data = rmw.compressed_msg(png, stamp, "cam", "png")
            else:
                data = rmw.image_msg(f, stamp, "cam")
            w.write(cam, int(stamp * 1e9) + 1000, data)
            w.write(other, int(stamp * 1e9) + 2000, rmw.string_msg(f"frame {i}"))


@pytest.fixture(scope="module")
def bags(tmp_path_factory, bikes) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bags")
    frames = bikes_frames(bikes, FRAMES, SIZE)
    write_bag(d / "raw_mcap", frames, "mcap", compressed=False)
    write_bag(d / "png_db3", frames[:PREFIX], "sqlite3", compressed=True)
    return {"mcap": d / "raw_mcap", "db3": d / "png_db3"}


def test_bags_give_the_videos_results(tmp_path, bikes, bags, one_torch_thread):
    common = ["--preset", "paper", "--memory-size", "100", "--input-size", str(SIZE)]
    run_ivm("run", str(bikes), "--out", str(tmp_path / "video"), *common)
    video = json.loads((tmp_path / "video" / "summary.json").read_text())
    video_scores = np.loadtxt(tmp_path / "video" / "results.txt")[:, 1]
    for cut in (30, 187, 242):
        assert any(abs(t["frame"] - cut) <= 2 for t in video["top"][:8]), (cut, video["top"])
    runs = {"mcap": ([str(bags["mcap"]), "--topic", TOPIC], FRAMES),  # all 250 frames, Image rgb8
            "db3": ([str(next(bags["db3"].glob("*.db3"))), "--topic", TOPIC + "/compressed"], PREFIX)}  # png
    for name, (src, n) in runs.items():
        out = tmp_path / name
        run_ivm("run", *src, "--out", str(out), *common)
        summary = json.loads((out / "summary.json").read_text())
        assert summary["frames"] == n
        if n == FRAMES:
            assert [t["frame"] for t in summary["top"]] == [t["frame"] for t in video["top"]], name
        got = np.loadtxt(out / "results.txt")
        assert np.array_equal(got[:, 0], np.arange(n))
        np.testing.assert_allclose(got[:, 1], video_scores[:n], atol=1e-5)
        stamps = np.loadtxt(out / "timestamps.txt")
        assert stamps.shape == (n, 3)
        np.testing.assert_allclose(stamps[:, 1], 1.7e9 + np.arange(n) / 30, atol=1e-6)
        assert stamps[0, 2] == int(1.7e9 * 1e9) + 1000


def test_a_bag_without_the_topic_or_its_metadata_is_refused_in_one_line(tmp_path, bags):
    with pytest.raises(SourceError, match="no image topic /nope"):
        FrameSource(bags["mcap"], 64, topic="/nope")
    with pytest.raises(SourceError, match="no image topic /rosout_text"):
        FrameSource(bags["mcap"], 64, topic="/rosout_text")
    src = FrameSource(bags["mcap"], 64, limit=3)  # its only image topic
    assert src.topic == TOPIC and len(src) == 3 and [i for i, _ in src] == [0, 1, 2]
    lone = tmp_path / "lone.mcap"
    lone.write_bytes(next(bags["mcap"].glob("*.mcap")).read_bytes())
    with pytest.raises(SourceError, match="metadata.yaml"):
        FrameSource(lone, 64)


def test_a_ros1_bag_gives_the_same_frames_and_stamps(tmp_path, bags):
    """A ROS 1 bag (rosbags' rosbag1 writer, Noetic messages) of the same images."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore
    noetic = get_typestore(Stores.ROS1_NOETIC)
    t = noetic.types
    frames = [f for _, f in FrameSource(bags["mcap"], None, limit=5)]
    with Writer(tmp_path / "old.bag") as w:
        conn = w.add_connection(TOPIC, rmw.IMAGE, typestore=noetic)
        for i, f in enumerate(frames):
            msg = t[rmw.IMAGE](header=t["std_msgs/msg/Header"](seq=i, stamp=t["builtin_interfaces/msg/Time"](
                sec=100 + i, nanosec=5), frame_id="cam"), height=f.shape[0], width=f.shape[1], encoding="bgr8",
                is_bigendian=0, step=f.shape[1] * 3, data=np.ascontiguousarray(f[..., ::-1]).reshape(-1))
            w.write(conn, (100 + i) * 10**9, noetic.serialize_ros1(msg, rmw.IMAGE))
    src = FrameSource(tmp_path / "old.bag", None)
    got = [f for _, f in src]
    assert len(got) == 5 and all(np.array_equal(a, b) for a, b in zip(got, frames, strict=True))
    assert src.stamps[4] == (104 + 5e-9, 104 * 10**9)


def test_learn_short_takes_a_bag_and_refuses_a_live_topic(tmp_path, bags, one_torch_thread):
    mem = tmp_path / "site.ivm"
    out = run_ivm("learn-short", str(bags["db3"]), "--memory", str(mem), "--preset", "paper", "--memory-size", "50",
                  "--input-size", str(SIZE), "--stride", "6", "--epochs", "1")
    assert mem.stat().st_size > 0 and "short-term learning" in out
    from ivm.cli import main
    assert main(["learn-short", f"ros2:{TOPIC}", "--memory", str(tmp_path / "no.ivm")]) == 2  # live: record a bag
    assert not (tmp_path / "no.ivm").exists()


# ---------------------------------------------------------------------------- live: ros2:/TOPIC in, ROS 2 out
class RosSide:
    """What a ROS tool would see of ivm's outputs on one domain: samples by topic, decoded."""

    def __init__(self, session: zenoh.Session) -> None:
        self.samples: dict[str, list[tuple[object, rmw.Attachment]]] = {}
        self.lock = threading.Lock()
        self.errors: list[str] = []
        self.sub = session.declare_subscriber(f"{DOMAIN}/ivm/**", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            k = rmw.parse_topic_key(str(sample.key_expr))
            assert k.type_hash == rmw.type_hash(k.msgtype), k
            msg = rmw.decode(sample.payload.to_bytes(), k.msgtype)
            att = rmw.Attachment.decode(sample.attachment.to_bytes())
            with self.lock:
                self.samples.setdefault(k.topic, []).append((msg, att))
        except Exception as e:  # noqa: BLE001 - collected and asserted on
            self.errors.append(f"{sample.key_expr}: {type(e).__name__}: {e}")

    def of(self, topic: str) -> list:
        with self.lock:
            return list(self.samples.get(topic, []))


def test_ros2_topic_in_scores_and_heat_maps_out(tmp_path, bikes):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    robot = f"ros{os.getpid()}"
    env = clean_env("ROS_", ROS_DOMAIN_ID=str(DOMAIN))
    cfg = {"robot": robot, "hub": [endpoint],  # where rmw_zenohd is: ivm up must attach as a client, not listen
           "cameras": [{"name": "front", "source": f"ros2:{TOPIC}"}],
           "services": ["encoder", "memory", "scorer", "ros2"],
           "settings": {"input_size": 160, "patch_memory_size": 256, "motion_memory_size": 128}}
    (tmp_path / "robot.yaml").write_text(yaml.safe_dump(cfg))
    router = subprocess.Popen([*IVM, "router", "-l", endpoint, "--robot", robot], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    up = None
    try:
        conf = zenoh_config(ZenohSettings(mode="client", connect=[endpoint], listen=[]))
        wait_for(lambda: ivm_router_up(port), 30, "the router")
        with zenoh.open(conf) as session:
            seen = RosSide(session)
            up = subprocess.Popen([*IVM, "up", "-c", str(tmp_path / "robot.yaml"), "--run-dir", str(tmp_path / "run")],
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            image_key = rmw.topic_key(TOPIC, rmw.IMAGE, DOMAIN, None)
            comp_key = rmw.topic_key(TOPIC, rmw.COMPRESSED, DOMAIN, None)
            pub = session.declare_publisher(image_key)
            cpub = session.declare_publisher(comp_key)
            wait_for(lambda: pub.matching_status.matching, 120, "the encoder's subscription", (up,))
            # the camera's ROS tokens are declared by the bridge at start
            tokens = [rmw.parse_token(str(r.ok.key_expr)) for r in session.liveliness().get(f"@ros2_lv/{DOMAIN}/**")]
            frames = bikes_frames(bikes, 48, (240, 320))
            encoder_log = tmp_path / "run" / "encoder.log"
            t0, gid, sent = 1.7e9, bytes(range(16)), {}
            bad = bad_messages()
            for i, f in enumerate(frames):
                stamp = t0 + i * 0.125
                sent[round(stamp, 3)] = i
                att = rmw.Attachment(i + 1, int(stamp * 1e9), gid).encode()
                if i % 4 == 3:  # every 4th as a CompressedImage, JPEG, on the same topic
                    cpub.put(rmw.compressed_msg(jpeg(f), stamp, "cam"), attachment=att)
                else:
                    enc = ("rgb8", "bgr8", "mono8")[i % 4]
                    img = f if enc == "rgb8" else f[..., ::-1] if enc == "bgr8" else f[..., 1]
                    pub.put(rmw.image_msg(img, stamp, "cam", enc), attachment=att)
                time.sleep(0.125)  # a camera's pace (8 Hz, as stamped), not a wait for anything
                if i % 8 == 5 and bad:  # bad input among the good: refused in one line, the camera goes on
                    msgtype, payload, says = bad.pop(0)
                    (pub if msgtype == rmw.IMAGE else cpub).put(payload, attachment=att)
                    # the newest message is decoded when the encoder is free: nothing newer until it was
                    wait_for(lambda says=says: says in encoder_log.read_text(), 30, f"the refusal of {says}", (up,))
            score_topic, heat_topic = "/ivm/front/score", "/ivm/front/heatmap/compressed"
            wait_for(lambda: len(seen.of(heat_topic)) >= 5 and len(seen.of(score_topic)) >= 20, 60,
                     "ROS scores and heat maps", (up,))
            wait_for(lambda: seen.of("/ivm/front/event"), 60, "a ROS event", (up,))
            # scores: std_msgs/Float32, rmw_zenoh attachments with increasing sequence numbers and one GID
            scores = seen.of(score_topic)
            assert all(isinstance(m.data, float) and np.isfinite(m.data) for m, _ in scores)
            seqs = [a.seq for _, a in scores]
            assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs) and len({a.gid for _, a in scores}) == 1
            # heat maps: sensor_msgs/CompressedImage JPEGs stamped with the frames' header stamps
            heats = seen.of(heat_topic)
            for m, _ in heats:
                assert m.format == "jpeg" and round(rmw.stamp_of(m), 3) in sent, rmw.stamp_of(m)
                assert rmw.image_from_msg(m, rmw.COMPRESSED).shape == (240, 320, 3)  # as it came
            # events: std_msgs/String JSON, the first frame at least is interesting
            events = [json.loads(m.data) for m, _ in seen.of("/ivm/front/event")]
            assert events and all(round(e["stamp"], 3) in sent for e in events), events
            assert not seen.errors, seen.errors[:3]
            # the bad messages were each refused in one line by the encoder, which went on
            log = encoder_log.read_text()
            for _, _, says in bad_messages():
                assert sum(says in line and "refused a message on" in line for line in log.splitlines()) == 1, says
            # liveliness: the node and a publisher per topic, with the declared types and hashes
            tokens += [rmw.parse_token(str(r.ok.key_expr)) for r in session.liveliness().get(f"@ros2_lv/{DOMAIN}/**")]
            pubs = {t.topic: t for t in tokens if t.kind == "MP"}
            assert any(t.kind == "NN" and t.node == "ivm" for t in tokens)
            assert pubs[score_topic].msgtype == rmw.FLOAT32 and pubs[heat_topic].msgtype == rmw.COMPRESSED
            assert pubs["/ivm/front/event"].type_hash == rmw.type_hash(rmw.STRING)
    finally:
        for p in (up, router):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
    out = up.stdout.read() if up is not None else ""
    assert "already listens on" in out and "attach to it as clients" in out, out[-2000:]


def ivm_router_up(port: int) -> bool:
    from ivm.services_cli import router_at
    return router_at(f"tcp/127.0.0.1:{port}")


def test_up_attaches_only_to_a_router():
    from ivm.services_cli import router_at
    port, hub_port = free_port(), free_port()
    assert not router_at(f"tcp/127.0.0.1:{port}")  # nothing there
    with zenoh.open(zenoh_config(ZenohSettings(mode="router", connect=[], listen=[f"tcp/127.0.0.1:{port}"]))):
        assert router_at(f"tcp/127.0.0.1:{port}") and router_at(f"tcp/0.0.0.0:{port}")
    with zenoh.open(zenoh_config(ZenohSettings(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{hub_port}"]))):
        assert not router_at(f"tcp/127.0.0.1:{hub_port}")  # another ivm up's hub: not joined


def test_ivm_run_on_a_live_ros2_topic(tmp_path, bikes):
    """``ivm run ros2:/TOPIC`` until Ctrl-C: the frame in hand is finished and every output is written."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {**clean_env("ROS_", ROS_DOMAIN_ID=str(DOMAIN)),
           "OMP_WAIT_POLICY": "PASSIVE"}  # shared cores: torch's threads must not spin
    frames = bikes_frames(bikes, 40, (120, 160))
    with zenoh.open(zenoh_config(ZenohSettings(mode="router", connect=[], listen=[endpoint]))) as session:
        pub = session.declare_publisher(rmw.topic_key(TOPIC, rmw.IMAGE, DOMAIN, None))
        zconf = tmp_path / "client.json5"  # --zenoh-config used as written: its mode and endpoint, nothing else
        zconf.write_text(f'{{ mode: "client", connect: {{ endpoints: ["{endpoint}"] }} }}')
        run = subprocess.Popen([*IVM, "run", f"ros2:{TOPIC}", "--zenoh-config", str(zconf), "--cfg",
                                "scouting/multicast/enabled:false", "--out", str(tmp_path / "out"),
                                "--preset", "paper", "--input-size", "160", "--memory-size", "50"],
                               env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        sent = set()
        try:
            wait_for(lambda: pub.matching_status.matching, 120, "ivm run's subscription", (run,))
            for i in range(30):
                stamp = 1.8e9 + i * 0.1
                sent.add(round(stamp, 3))
                pub.put(rmw.image_msg(frames[i], stamp, "cam"),
                        attachment=rmw.Attachment(i + 1, int(stamp * 1e9), bytes(16)).encode())
                time.sleep(0.1)  # a camera's pace (10 Hz, as stamped), not a wait for anything
            run.send_signal(signal.SIGINT)
            out = run.communicate(timeout=60)[0]
        finally:
            if run.poll() is None:
                run.kill()
    assert run.returncode == 0, out[-2000:]
    assert "Ctrl-C: stopping after this frame" in out
    results = np.loadtxt(tmp_path / "out" / "results.txt", ndmin=2)
    stamps = np.loadtxt(tmp_path / "out" / "timestamps.txt", ndmin=2)
    assert 5 <= len(results) == len(stamps) <= 30, (len(results), len(stamps))
    assert all(round(s, 3) in sent for s in stamps[:, 1])
    assert np.all(np.diff(stamps[:, 1]) > 0)  # in order; newer frames win when the model is behind
    assert (tmp_path / "out" / "summary.json").is_file()


def test_shipped_ros2_deploy_files():
    root = Path(__file__).parents[1] / "deploy" / "ros2"
    d = load_deploy(root / "robot.yaml", environ={})
    assert d.zenoh.mode == "client" and d.router is None and d.hub is None and d.zenoh.listen == []
    assert "ros2" in d.services and all(c.live and c.source.startswith("ros2:/") for c in d.cameras)
    d = load_deploy(root / "robot.yaml", overrides={"zenoh.config_file": str(root / "zenoh-client.json5")}, environ={})
    conf = zenoh_config(d.zenoh)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_bridge_node_for_humble_and_jazzy():
    """RosNode on one session: keys, attachments and tokens as each distribution's rmw_zenoh writes them."""
    from services.ros2 import Bridge
    from shared.config import Ros2Settings
    from shared.ros2_node import RosNode
    from shared.wire import Event, Score
    port = free_port()
    with zenoh.open(zenoh_config(ZenohSettings(mode="peer", connect=[], listen=[f"tcp/127.0.0.1:{port}"]))) as s:
        got: list[zenoh.Sample] = []
        sub = s.declare_subscriber("9/**", got.append)
        for distro, hash_, gid in (("jazzy", rmw.type_hash(rmw.FLOAT32), 16), ("humble", rmw.HUMBLE_HASH, 24)):
            got.clear()
            bridge = Bridge(Ros2Settings(namespace="/robot/ivm", distro=distro))
            node = RosNode(s, 9, "ivm_" + distro, humble=distro == "humble")
            bridge.frame("front-left", 3, jpeg(np.zeros((16, 16, 3), np.uint8)))
            score = Score(camera="front-left", seq=3, capture_time=5.5, raw=1.0, score=0.25, rank=1, window=4,
                          interesting=True, map=[[0.0, 1.0], [2.0, 3.0]])
            for m in bridge.score(score) + [bridge.event(Event(camera="front-left", seq=3, capture_time=5.5,
                                                               score=0.25, rank=1))]:
                node.put(m)
            wait_for(lambda: len(got) >= 3, 60, f"the {distro} bridge's three publications")
            keys = {str(x.key_expr) for x in got}
            assert f"9/robot/ivm/front_left/score/std_msgs::msg::dds_::Float32_/{hash_}" in keys, keys
            atts = [rmw.Attachment.decode(x.attachment.to_bytes()) for x in got]
            assert {len(a.gid) for a in atts} == {gid} and all(a.seq == 1 for a in atts)
            by_key = {p.key: p for p in node.pubs.values()}
            for x, a in zip(got, atts, strict=True):  # each GID is rmw_zenoh's: XXH3-128 of the publisher's token
                assert a.gid == rmw.gid(by_key[str(x.key_expr)].token_key, gid)
            assert {str(p.pub.congestion_control) for p in node.pubs.values()} == {"CongestionControl.DROP"}
            heat = next(x for x in got if "heatmap" in str(x.key_expr))
            msg = rmw.decode(heat.payload.to_bytes(), rmw.COMPRESSED)
            assert rmw.stamp_of(msg) == 5.5 and msg.header.frame_id == "front_left"
            assert rmw.image_from_msg(msg, rmw.COMPRESSED).shape == (16, 16, 3)
            toks = [rmw.parse_token(str(r.ok.key_expr)) for r in s.liveliness().get("@ros2_lv/9/**")]
            toks = [t for t in toks if t.node == f"ivm_{distro}"]
            assert [t.kind for t in toks].count("NN") == 1
            toks = [t for t in toks if t.kind == "MP"]
            assert {t.topic for t in toks} == {t for t, _ in bridge.topics("front-left")}
            assert all(t.type_hash == (rmw.HUMBLE_HASH if distro == "humble" else rmw.type_hash(t.msgtype))
                       for t in toks)
            node.close()
        sub.undeclare()
    bridge = Bridge(Ros2Settings())  # bad previews are refused, and memory stays bounded
    with pytest.raises(ValueError, match="more than"):
        bridge.frame("a", 0, bytes(5 << 20))
    small = jpeg(np.zeros((4, 4, 3), np.uint8))
    for i in range(64):
        bridge.frame(f"c{i}", 0, small)
    with pytest.raises(ValueError, match="64 cameras"):
        bridge.frame("one-too-many", 0, small)
    bridge.frame("c0", 1, small)  # a known camera goes on
    score = Score(camera="c0", seq=1, capture_time=1.0, raw=1.0, score=0.5, rank=1, window=1, interesting=False,
                  map=[[0.0, 1.0], [1.0, 0.0]])
    heat = [m for m in bridge.score(score) if m.msgtype == rmw.COMPRESSED]
    assert len(heat) == 1 and "c0" not in [k for k, v in bridge.frames.items() if v]  # drawn once, then let go


def test_bad_ros_and_zenoh_flags_are_one_line_errors(tmp_path, capsys):
    from ivm.cli import main
    cases = [(["up", "--cfg", "no/such/key:1", "--run-dir", str(tmp_path / "r")], 1, "unknown key"),
             (["up", "--zenoh-config", str(tmp_path / "none.json5"), "--run-dir", str(tmp_path / "r")], 1,
              "No such file"),
             (["run", "ros2:camera", "--out", str(tmp_path / "o")], 2, "fully qualified name"),
             (["run", f"ros2:{TOPIC}", "--cfg", "nocolon", "--out", str(tmp_path / "o")], 2, "KEY:VALUE"),
             (["run", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "o")], 2, "no such file")]
    for argv, rc, says in cases:
        assert main(argv) == rc, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], (argv, err)
    assert not (tmp_path / "r" / "encoder.log").exists()  # ivm up stopped before starting anything
