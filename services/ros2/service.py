"""ROS 2 bridge service: each camera's score, events and heat map as ROS 2 topics over rmw_zenoh.

Inputs: ``camera/*/score`` and ``camera/*/event`` (JSON, from the scorer), ``camera/*/preview``
(framed Preview JPEGs from the encoder, at most ``web.preview_fps`` a second, sent only while
someone listens: the heat maps are drawn on them, so they come at that rate).
Outputs: the topics of ``bridge.py`` on their rmw_zenoh keys
``<domain>/<topic>/<type>/<RIHS01 hash>``, CDR payloads, each sample with rmw_zenoh's attachment
(sequence number, source time, publisher GID), and liveliness tokens for the node (``NN``) and
each publisher (``MP``) so that ``ros2 topic list`` / ``echo`` and rviz see them.  Its session must
reach the ROS graph: a client of the robot's ``rmw_zenohd`` (see ``deploy/ros2``).

Run it with ``ivm ros2 -c FILE`` (the entry point lives in the CLI, ``ivm/services_cli.py``).
"""

from __future__ import annotations

import hashlib
import threading
import time

import zenoh

from shared import ros2
from shared.config import DeployConfig
from shared.transport import StopFlag, instance_id, log, payload_bytes, service_session
from shared.wire import Event, Preview, Score, WireError, decode, from_json

from .bridge import MAX_PREVIEW, Bridge, RosMessage

SERVICE = "ros2"


class RosPublisher:
    """One ROS 2 publisher over rmw_zenoh: its key, liveliness token, GID and sequence numbers."""

    def __init__(self, session: zenoh.Session, token_key: str, key: str, gid_size: int = ros2.GID_SIZE) -> None:
        self.key, self.token_key = key, token_key
        self.gid = hashlib.blake2b(token_key.encode(), digest_size=gid_size).digest()
        self.pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        self.token = session.liveliness().declare_token(token_key)
        self.seq = 0

    def put(self, payload: bytes) -> None:
        self.seq += 1
        self.pub.put(payload, attachment=ros2.Attachment(self.seq, time.time_ns(), self.gid).encode())

    def undeclare(self) -> None:
        self.token.undeclare()
        self.pub.undeclare()


class RosNode:
    """The ROS 2 node ivm appears as: its liveliness token and its publishers, declared on first use."""

    def __init__(self, session: zenoh.Session, domain: int, name: str, namespace: str = "/",
                 humble: bool = False) -> None:
        self.session, self.domain, self.name, self.namespace = session, domain, name, namespace
        self.hash, self.gid_size = (ros2.HUMBLE_HASH, 24) if humble else (None, ros2.GID_SIZE)
        self.zid = str(session.info.zid())
        self.token = session.liveliness().declare_token(ros2.node_token(domain, self.zid, 0, namespace, name))
        self.pubs: dict[str, RosPublisher] = {}

    def publisher(self, topic: str, msgtype: str) -> RosPublisher:
        if topic not in self.pubs:
            token = ros2.entity_token(self.domain, self.zid, 0, len(self.pubs) + 1, "MP", self.namespace, self.name,
                                      topic, msgtype, hash_=self.hash)
            self.pubs[topic] = RosPublisher(self.session, token, ros2.topic_key(topic, msgtype, self.domain, self.hash),
                                            self.gid_size)
        return self.pubs[topic]

    def put(self, msg: RosMessage) -> None:
        self.publisher(msg.topic, msg.msgtype).put(msg.payload)

    def close(self) -> None:
        for p in self.pubs.values():
            p.undeclare()
        self.token.undeclare()


def main(deploy: DeployConfig, stop: StopFlag | None = None) -> None:
    """Bridge every camera to ROS 2 until SIGTERM/SIGINT (or ``stop`` is set)."""
    if deploy.security is not None:
        raise ValueError("ros2 bridge: not available in a secure deployment yet (the router's access control has no "
                         "identity or rule for ROS 2 keys); run it in a plain deployment on the robot's rmw_zenohd")
    stop = stop or StopFlag().install()
    cfg = deploy.ros2
    domain = ros2.domain_id() if cfg.domain_id is None else cfg.domain_id
    bridge = Bridge(cfg)
    lock = threading.Lock()
    counts = {"score": 0, "event": 0, "heatmap": 0}
    with service_session(deploy, SERVICE, instance_id(SERVICE)) as (session, keys):
        node = RosNode(session, domain, cfg.node, humble=cfg.distro == "humble")
        for cam in deploy.cameras:  # known cameras are listed by ROS tools before their first frame
            for topic, msgtype in bridge.topics(cam.name):
                node.publisher(topic, msgtype)

        def guard(what: str, handler):
            def cb(sample: zenoh.Sample) -> None:
                try:
                    with lock:
                        handler(sample)
                except (WireError, ValueError) as e:
                    log(SERVICE, f"refused a {what} on {sample.key_expr}: {str(e).splitlines()[0]}")
                except Exception as e:  # noqa: BLE001 - keep bridging the other frames and cameras
                    log(SERVICE, f"error on {sample.key_expr}: {type(e).__name__}: {e}")
            return cb

        def on_preview(sample: zenoh.Sample) -> None:
            msg, arr = decode(payload_bytes(sample.payload, MAX_PREVIEW, "preview"), Preview)
            if arr is None or msg.camera != keys.camera_of(str(sample.key_expr)):
                raise WireError("expected a JPEG of the key's camera")
            bridge.frame(msg.camera, msg.seq, arr.tobytes())

        def on_score(sample: zenoh.Sample) -> None:
            for m in bridge.score(from_json(sample.payload.to_bytes(), Score)):
                node.put(m)
                counts["heatmap" if m.msgtype == ros2.COMPRESSED else "score"] += 1

        def on_event(sample: zenoh.Sample) -> None:
            node.put(bridge.event(from_json(sample.payload.to_bytes(), Event)))
            counts["event"] += 1

        subs = [session.declare_subscriber(keys.score("*"), guard("score", on_score)),
                session.declare_subscriber(keys.event("*"), guard("event", on_event))]
        heatmaps = cfg.heatmap and deploy.settings.mode == "local"  # the paper's whole-frame cube has no map
        if heatmaps:  # the encoders send their previews only while someone subscribes
            subs.append(session.declare_subscriber(keys.preview("*"), guard("preview", on_preview)))
        log(SERVICE, f"ROS 2 node {cfg.node} on domain {domain} (zid {node.zid}): publishing "
                     f"{cfg.namespace}/<camera>/score, event" + (", heatmap/compressed" if heatmaps else ""))
        try:
            while not stop.wait(0.5):
                pass
        finally:
            for s in subs:
                s.undeclare()
            with lock:
                node.close()
            log(SERVICE, f"stopped: {counts['score']} scores, {counts['event']} events, "
                         f"{counts['heatmap']} heat maps published")
