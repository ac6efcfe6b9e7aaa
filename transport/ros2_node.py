"""A ROS 2 node on an open Zenoh session, the way rmw_zenoh_cpp makes one (no ROS needed).

``Ros2Node`` declares the node's liveliness token and, per publisher or
subscription, its token and its Zenoh entity; ``Ros2Publisher.put`` adds the
rmw_zenoh attachment (sequence number from 1, source time, GID) to each CDR
payload. A subscription listens on the topic's key with *any* type hash, so that
messages of the right topic and type name but the wrong hash (another
distribution's definition), without the attachment or with a broken one are seen,
handed to ``on_drop`` with their reason, and not used. The wire format itself is in
transport/ros2.py.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh
from magsphere.transport import ros2
from magsphere.transport.zenoh_io import Publisher, TransportError, ZenohLink

log = logging.getLogger(__name__)

#: on_message(key, CDR payload, attachment) of a subscription, on a Zenoh thread.
MessageCallback = Callable[[str, bytes, ros2.Attachment], None]
#: on_drop(reason, detail) of a subscription.
DropCallback = Callable[[ros2.DropReason, str], None]


class Ros2Publisher:
    """One ROS 2 publisher: a Zenoh publisher on the topic's key plus its token."""

    def __init__(self, pub: Publisher, endpoint: ros2.Endpoint) -> None:
        self._pub = pub
        self.endpoint = endpoint
        self.key = endpoint.key()
        self.gid = endpoint.gid()
        self._seq = itertools.count(1)
        self._lock = threading.Lock()

    @property
    def puts(self) -> int:
        return self._pub.puts

    def put(self, payload: bytes) -> None:
        """Publish one CDR payload with its attachment (source time: the system clock)."""
        with self._lock:
            seq = next(self._seq)
        self._pub.put(payload, attachment=ros2.Attachment(seq, time.time_ns(), self.gid).encode())

    @property
    def matching(self) -> bool:
        return self._pub.matching

    def wait_matching(self, timeout_s: float) -> bool:
        return self._pub.wait_matching(timeout_s)


class Ros2Node:
    """A node (``NN`` token) with publishers (``MP``) and subscriptions (``MS``).

    The link must be open. Ids: the node is 0 within its session, its entities
    1, 2, ... (rmw_zenoh numbers nodes and entities from one counter per context).
    """

    def __init__(self, link: ZenohLink, domain_id: int, namespace: str, name: str) -> None:
        self.link = link
        self.info = ros2.NodeInfo(int(domain_id), str(link.session.zid()), 0,
                                  ros2.normalize_namespace(namespace),
                                  ros2.check_node_name(name))
        self._ids = itertools.count(1)
        self._tokens: list[Any] = [link.declare_liveliness(self.info.token())]
        self.publishers: list[Ros2Publisher] = []
        self.endpoints: list[ros2.Endpoint] = []

    @property
    def fully_qualified_name(self) -> str:
        ns = self.info.namespace
        return (ns.rstrip("/") + "/" + self.info.name) if ns != "/" else "/" + self.info.name

    def _endpoint(self, kind: ros2.EntityKind, topic: str, ros_type: str,
                  qos: ros2.QosProfile) -> ros2.Endpoint:
        ep = ros2.Endpoint(self.info, next(self._ids), kind, topic, ros_type, qos)
        self.endpoints.append(ep)
        return ep

    def publisher(self, topic: str, ros_type: str, qos: ros2.QosProfile) -> Ros2Publisher:
        """Declare a publisher of ``ros_type`` on the fully qualified ``topic``."""
        ep = self._endpoint(ros2.EntityKind.PUBLISHER, topic, ros_type, qos)
        try:
            pub = self.link.session.declare_publisher(
                ep.key(), encoding=zenoh.Encoding(ros2.ENCODING), express=False,
                **qos.zenoh_options())
        except zenoh.ZError as exc:
            raise TransportError(f"cannot declare the ROS 2 publisher on {topic}: {exc}") from exc
        p = Ros2Publisher(Publisher(self.link, pub, ep.key(), ros2.ENCODING), ep)
        self.publishers.append(p)
        self._tokens.append(self.link.declare_liveliness(ep.token()))
        return p

    def subscribe(self, topic: str, ros_type: str, qos: ros2.QosProfile,
                  on_message: MessageCallback, on_drop: DropCallback) -> Any:
        """Subscribe to ``topic``; messages with the type's hash and a valid attachment
        go to ``on_message``, the others to ``on_drop`` (both on a Zenoh thread)."""
        ep = self._endpoint(ros2.EntityKind.SUBSCRIPTION, topic, ros_type, qos)
        want = ros2.TYPE_HASHES[ros_type]
        key_any = ros2.topic_key(self.info.domain_id, topic, ros_type, "*")

        def callback(key: str, payload: bytes, encoding: str | None,
                     attachment: bytes | None) -> None:
            got = ros2.hash_of_key(key)
            if got != want:
                on_drop(ros2.DropReason.WRONG_TYPE_HASH, f"{key}: hash {got}, not {want}")
                return
            try:
                att = ros2.Attachment.decode(attachment)
            except ros2.Ros2Error as exc:
                on_drop(exc.reason or ros2.DropReason.BAD_ATTACHMENT, f"{key}: {exc}")
                return
            on_message(key, payload, att)

        sub = self.link.subscribe(key_any, callback)
        self._tokens.append(self.link.declare_liveliness(ep.token()))
        return sub

    def close(self) -> None:
        """Undeclare the tokens (the graph sees the node go); the link stays open."""
        for tok in reversed(self._tokens):
            try:
                tok.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing already
                pass
        self._tokens.clear()
