"""Presence in rmw_zenoh's ROS graph: the liveliness tokens of one node of ours and its topics.

rmw_zenoh builds the ROS graph from liveliness tokens
(:func:`robot_bridge.links.ros2.codec.node_token`,
:func:`robot_bridge.links.ros2.codec.entity_token`): without them ``ros2 topic info`` lists
no publisher, and matched-publisher events and QoS adaptation never see ours, although the
data flows.
:class:`RmwGraph` declares a node's token and one per publisher or subscription on a session
and undeclares them on :meth:`RmwGraph.close`.  Only for links with ``key_style = "rmw_zenoh"``:
zenoh-bridge-ros2dds makes DDS entities of its own.
"""

from __future__ import annotations

import itertools
import threading

from adp_service.transport import undeclare_all

from . import codec as ros2

__all__ = ["RmwGraph"]

_ids = itertools.count()  # rmw_zenoh numbers nodes and entities from one counter per context
_ids_lock = threading.Lock()


def _next_id() -> int:
    with _ids_lock:
        return next(_ids)


class RmwGraph:
    """One ROS 2 node's tokens on a Zenoh session.

    Parameters
    ----------
    session : zenoh.Session
        Where the tokens are declared (its id is the tokens' ``<zid>``).
    domain : int
        ROS_DOMAIN_ID.
    namespace : str
        The node's namespace (``/bot1``; empty for ``/``).
    name : str
        The node's name (:func:`robot_bridge.links.ros2.codec.node_name`).
    type_hash : str
        The link's ``type_hash`` setting (``rihs01`` or ``unsupported``).
    """

    def __init__(self, session, domain: int, namespace: str, name: str, type_hash: str):
        self.session = session
        self.domain, self.namespace, self.name, self.type_hash = domain, namespace, name, type_hash
        self.zid = str(session.zid())
        self.node_id = _next_id()
        self.keys: list[str] = []
        self._tokens: list = []
        self._declare(ros2.node_token(domain, self.zid, self.node_id, namespace, name))

    @classmethod
    def for_link(cls, session, link, base: str, robot: str) -> RmwGraph:
        """The node ``{base}_{robot}`` (:func:`robot_bridge.links.ros2.codec.node_name`) in a ros2
        link's domain and namespace, with the link's ``type_hash`` setting."""
        return cls(
            session, link.domain_id, link.namespace, ros2.node_name(base, robot), link.type_hash
        )

    def _declare(self, key: str) -> None:
        self._tokens.append(self.session.liveliness().declare_token(key))
        self.keys.append(key)

    def entity(self, kind: str, topic: str, msg_type, qos: str = ros2.QOS_DEFAULT) -> str:
        """Declare a publisher (``MP``) or subscription (``MS``) on ``topic``; returns its key."""
        hash_ = ros2.type_hash_chunk(msg_type, self.type_hash)
        key = ros2.entity_token(
            self.domain,
            self.zid,
            self.node_id,
            _next_id(),
            kind,
            self.namespace,
            self.name,
            topic,
            msg_type,
            hash_,
            qos,
        )
        self._declare(key)
        return key

    def close(self) -> None:
        """Undeclare every token (best effort: the session may be closing)."""
        undeclare_all(*reversed(self._tokens))
        self._tokens.clear()
