"""ROS 2 bridge service: each camera's score, events and heat map as ROS 2 topics over rmw_zenoh.

Inputs: ``camera/*/score`` and ``camera/*/event`` (JSON, from the scorer), ``camera/*/preview``
(framed Preview JPEGs from the encoder, at most ``web.preview_fps`` a second, sent only while
someone listens: the heat maps are drawn on them, so they come at that rate).
Outputs: the topics of ``bridge.py`` on their rmw_zenoh keys
``<domain>/<topic>/<type>/<RIHS01 hash>``, CDR payloads, each sample with rmw_zenoh's attachment
(sequence number, source time, publisher GID: XXH3-128 of its token, as rmw_zenoh's), congestion
control DROP (keep-last QoS, as rmw_zenoh), and liveliness tokens for the node (``NN``) and each
publisher (``MP``, ``shared/ros2_node.py``) so that ``ros2 topic list`` / ``echo`` and rviz see them.  Its session must
reach the ROS graph: a client of the robot's ``rmw_zenohd`` (see ``deploy/ros2``).

Run it with ``ivm ros2 -c FILE`` (the entry point lives in the CLI, ``ivm/services_cli.py``).
"""

from __future__ import annotations

import threading

import zenoh

from shared import rmw
from shared.config import DeployConfig
from shared.ros2_node import RosNode
from shared.transport import StopFlag, instance_id, log, payload_bytes, service_session
from shared.wire import Event, Preview, Score, WireError, decode, from_json

from .bridge import MAX_PREVIEW, Bridge

SERVICE = "ros2"


class Ros2Service:
    """The bridge's Zenoh side: the scorer's and the encoders' keys in, ``Bridge``'s messages out through the
    ROS node (``shared/ros2_node.py``); callbacks serialised by one lock, a bad message refused in the log."""

    def __init__(self, deploy: DeployConfig, domain: int, session: zenoh.Session, keys, stop: StopFlag) -> None:
        cfg = deploy.ros2
        self.deploy, self.domain, self.session, self.keys, self.stop = deploy, domain, session, keys, stop
        self.bridge = Bridge(cfg)
        self.lock = threading.Lock()
        self.counts = {"score": 0, "event": 0, "heatmap": 0}
        self.node = RosNode(session, self.domain, cfg.node, humble=cfg.distro == "humble")
        for cam in deploy.cameras:  # known cameras are listed by ROS tools before their first frame
            for topic, msgtype in self.bridge.topics(cam.name):
                self.node.publisher(topic, msgtype)

    def guard(self, what: str, handler):
        """``handler`` as a subscriber's callback: under the lock, a bad message refused in one log line."""
        def cb(sample: zenoh.Sample) -> None:
            try:
                with self.lock:
                    handler(sample)
            except (WireError, ValueError) as e:
                log(SERVICE, f"refused a {what} on {sample.key_expr}: {str(e).splitlines()[0]}")
            except Exception as e:  # noqa: BLE001 - keep bridging the other frames and cameras
                log(SERVICE, f"error on {sample.key_expr}: {type(e).__name__}: {e}")
        return cb

    def on_preview(self, sample: zenoh.Sample) -> None:
        msg, arr = decode(payload_bytes(sample.payload, MAX_PREVIEW, "preview"), Preview)
        if arr is None or msg.camera != self.keys.camera_of(str(sample.key_expr)):
            raise WireError("expected a JPEG of the key's camera")
        self.bridge.frame(msg.camera, msg.seq, arr.tobytes())

    def on_score(self, sample: zenoh.Sample) -> None:
        for m in self.bridge.score(from_json(sample.payload.to_bytes(), Score)):
            self.node.put(m)
            self.counts["heatmap" if m.msgtype == rmw.COMPRESSED else "score"] += 1

    def on_event(self, sample: zenoh.Sample) -> None:
        self.node.put(self.bridge.event(from_json(sample.payload.to_bytes(), Event)))
        self.counts["event"] += 1

    def run(self) -> None:
        """Subscribe and bridge until ``stop``; then undeclare and close the node."""
        keys, cfg = self.keys, self.deploy.ros2
        subs = [self.session.declare_subscriber(keys.score("*"), self.guard("score", self.on_score)),
                self.session.declare_subscriber(keys.event("*"), self.guard("event", self.on_event))]
        heatmaps = cfg.heatmap and self.deploy.settings.mode == "local"  # the paper's whole-frame cube has no map
        if heatmaps:  # the encoders send their previews only while someone subscribes
            subs.append(self.session.declare_subscriber(keys.preview("*"), self.guard("preview", self.on_preview)))
        log(SERVICE, f"ROS 2 node {cfg.node} on domain {self.domain} (zid {self.node.zid}): publishing "
                     f"{cfg.namespace}/<camera>/score, event" + (", heatmap/compressed" if heatmaps else ""))
        try:
            while not self.stop.wait(0.5):
                pass
        finally:
            for s in subs:
                s.undeclare()
            with self.lock:
                self.node.close()
            c = self.counts
            log(SERVICE, f"stopped: {c['score']} scores, {c['event']} events, {c['heatmap']} heat maps published")


def main(deploy: DeployConfig, stop: StopFlag | None = None) -> None:
    """Bridge every camera to ROS 2 until SIGTERM/SIGINT (or ``stop`` is set)."""
    if deploy.security is not None:
        raise ValueError("ros2 bridge: not available in a secure deployment yet (the router's access control has no "
                         "identity or rule for ROS 2 keys); run it in a plain deployment on the robot's rmw_zenohd")
    stop = StopFlag.given(stop)
    # the domain before the session: a bad ROS_DOMAIN_ID is said at once, not after waiting for a router
    domain = rmw.domain_id() if deploy.ros2.domain_id is None else deploy.ros2.domain_id
    with service_session(deploy, SERVICE, instance_id(SERVICE), stop) as (session, keys):
        Ros2Service(deploy, domain, session, keys, stop).run()
