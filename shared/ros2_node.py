"""ivm as a ROS 2 node over rmw_zenoh (the Zenoh side of ``shared/rmw.py``): liveliness tokens, publishers.

A ``RosNode`` declares its node token (``NN``) and, for each topic it publishes or reads, the
entity's token (``MP`` or ``MS``), so that ``ros2 node list``, ``ros2 topic info`` and rviz see
ivm, and so that a driver that publishes only while it has subscribers (or rmw_zenoh's
publishers, which skip samples nobody subscribes to) sends ivm its images.  Node and entity ids
come from one counter per node, as rmw_zenoh's per context.  GIDs, keys, QoS and congestion
control as ``shared/rmw.py`` says.
"""

from __future__ import annotations

import time

import zenoh

from . import rmw


class RosPublisher:
    """One ROS 2 publisher over rmw_zenoh: its key, liveliness token, GID and sequence numbers."""

    def __init__(self, session: zenoh.Session, token_key: str, key: str, gid_size: int = rmw.GID_SIZE,
                 qos: str = rmw.DEFAULT_QOS) -> None:
        self.key, self.token_key = key, token_key
        self.gid = rmw.gid(token_key, gid_size)
        cc = zenoh.CongestionControl.BLOCK if rmw.blocks(qos) else zenoh.CongestionControl.DROP
        self.pub = session.declare_publisher(key, congestion_control=cc)
        self.token = session.liveliness().declare_token(token_key)
        self.seq = 0

    def put(self, payload: bytes) -> None:
        self.seq += 1
        self.pub.put(payload, attachment=rmw.Attachment(self.seq, time.time_ns(), self.gid).encode())

    def undeclare(self) -> None:
        self.token.undeclare()
        self.pub.undeclare()


class RosNode:
    """The ROS 2 node ivm appears as: its liveliness token, its publishers and its subscriptions' tokens."""

    def __init__(self, session: zenoh.Session, domain: int, name: str, namespace: str = "/",
                 humble: bool = False) -> None:
        self.session, self.domain, self.name, self.namespace = session, domain, name, namespace
        self.hash, self.gid_size = (rmw.HUMBLE_HASH, rmw.HUMBLE_GID_SIZE) if humble else (None, rmw.GID_SIZE)
        self.zid = str(session.info.zid())
        self.token_key = rmw.node_token(domain, self.zid, 0, namespace, name)
        self.token = session.liveliness().declare_token(self.token_key)
        self.pubs: dict[str, RosPublisher] = {}
        self.subs: dict[tuple[str, str], tuple[str, zenoh.LivelinessToken]] = {}  # (topic, type) -> (key, token)
        self.ids = 0  # the last entity id given

    def _token(self, kind: str, topic: str, msgtype: str, qos: str) -> str:
        self.ids += 1
        return rmw.entity_token(self.domain, self.zid, 0, self.ids, kind, self.namespace, self.name, topic, msgtype,
                                 qos=qos, hash_=self.hash)

    def publisher(self, topic: str, msgtype: str) -> RosPublisher:
        if topic not in self.pubs:
            self.pubs[topic] = RosPublisher(self.session, self._token("MP", topic, msgtype, rmw.DEFAULT_QOS),
                                            rmw.topic_key(topic, msgtype, self.domain, self.hash), self.gid_size)
        return self.pubs[topic]

    def subscription(self, topic: str, msgtype: str, qos: str = rmw.SENSOR_QOS) -> str:
        """Declare that this node reads ``topic`` as ``msgtype`` (its ``MS`` token); the token's key."""
        if (topic, msgtype) not in self.subs:
            key = self._token("MS", topic, msgtype, qos)
            self.subs[(topic, msgtype)] = (key, self.session.liveliness().declare_token(key))
        return self.subs[(topic, msgtype)][0]

    def put(self, msg) -> None:
        """A ``services.ros2.bridge.RosMessage`` on its topic."""
        self.publisher(msg.topic, msg.msgtype).put(msg.payload)

    def close(self) -> None:
        for p in self.pubs.values():
            p.undeclare()
        for _, t in self.subs.values():
            t.undeclare()
        self.token.undeclare()
