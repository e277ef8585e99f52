"""Who may move the robot: the bridge's command source arbitration and the callers of its services.

No ROS here; the nodes feed in what the ROS graph says and what each message or request carries.

Trajectories. The bridge executes a joint_trajectory only from its configured source nodes (by default
the trajectory node of its own namespace). Each message is recognised by the DDS GID of the publisher
that wrote it (rclpy gives it with every message taken with its info), matched against the publishers
of `joint_trajectory` that the ROS graph names with that node. A node name is not a credential (any
process can call itself `trajectory`), so the publishers of a source are pinned when the source first
appears: a second node of the same name that appears later (a replayed bag started as `trajectory`, a
copy of the stack with a wrong namespace) is an impostor and refused; the pin is released when the
pinned publishers leave the graph (the trajectory node restarted). If the name appears twice at
once, nothing is pinned and both are refused until one leaves: two nodes of one name cannot be told
apart. SROS2 (see config/sros2/) is what stops a hostile process; this stops mistakes.

Services. Services that power or move the robot name who may call them (`CallerRules`); stop
commands are not listed and stay open to everyone.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping, Sequence

ANYONE = "*"
UNKNOWN_NODE_NAME = "_NODE_NAME_UNKNOWN_"  # what rmw reports for an endpoint whose node it has not learnt yet
GRAPH_CATCH_UP_S = 0.5   # longest wait for the graph to name a sender or caller that has just appeared


def normalize_gid(gid) -> bytes:
    """A GID as bytes. rclpy gives message info's publisher_gid and TopicEndpointInfo.endpoint_gid
    as sequences of ints (list, bytes, array); only the bytes are compared."""
    if isinstance(gid, (bytes, bytearray, memoryview)):
        return bytes(gid)
    return bytes(int(v) & 0xFF for v in gid)


def same_gid(a: bytes, b: bytes) -> bool:
    """Equal GIDs; where one side is stored in a longer, zero-padded buffer (RMW_GID_STORAGE_SIZE
    differs between rmw versions) the padding is ignored."""
    if len(a) == len(b):
        return a == b
    short, long_ = (a, b) if len(a) < len(b) else (b, a)
    return long_[:len(short)] == short and not any(long_[len(short):])


def qualify(name: str, namespace: str) -> str:
    """A node name as a fully qualified one: absolute names stay, relative ones join `namespace`."""
    name = name.strip()
    if not name:
        raise ValueError("empty node name")
    if name.startswith("/"):
        return name.rstrip("/") or "/"
    namespace = "/" + namespace.strip("/") if namespace.strip("/") else ""
    return f"{namespace}/{name}"


def node_fqn(node_name: str, node_namespace: str) -> str:
    """The fully qualified name of a graph endpoint's node (rclpy gives name and namespace apart)."""
    return qualify(node_name, node_namespace or "/")


@dataclass(frozen=True)
class Endpoint:
    """One publisher of the command topic as the graph lists it."""
    node: str    # fully qualified node name
    gid: bytes


@dataclass(frozen=True)
class Decision:
    accepted: bool
    publisher: str        # fully qualified node name, or "unknown publisher <gid>"
    reason: str           # why refused ("" when accepted)
    first_from_publisher: bool = False  # the first refusal of this publisher (log it once)
    node: str = ""        # the publisher's fully qualified node; "" where the graph does not name it, or
                          # (refused) where it is a source's name: an impostor, or a second node of it


@dataclass
class SourceArbiter:
    """Decides per message whether a trajectory comes from a configured source.

    `sources`: node names (relative ones in `namespace`). `update(endpoints)` gives the graph's
    current publishers of the command topic; `decide(gid)` judges one message.
    """
    sources: Sequence[str]
    namespace: str = "/"
    _allowed: tuple[str, ...] = field(init=False, default=())
    _pinned: dict[str, frozenset[bytes]] = field(init=False, default_factory=dict)
    _impostors: dict[str, list[str]] = field(init=False, default_factory=dict)  # source -> why refused
    _endpoints: tuple[Endpoint, ...] = field(init=False, default=())
    refused: dict[str, int] = field(init=False, default_factory=dict)  # publisher -> refused messages
    accepted: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        if isinstance(self.sources, str):
            raise ValueError("sources: expected a list of node names, got one string")
        allowed = []
        for name in self.sources:
            if not isinstance(name, str):
                raise ValueError(f"sources: expected node names, got {name!r}")
            if name.strip() == ANYONE:
                raise ValueError("sources: '*' is not allowed for trajectories; name the nodes that may "
                                 "move the robot")
            allowed.append(qualify(name, self.namespace))
        if not allowed:
            raise ValueError("sources: at least one node must be allowed to send trajectories")
        self._allowed = tuple(dict.fromkeys(allowed))

    @property
    def allowed(self) -> tuple[str, ...]:
        return self._allowed

    def update(self, endpoints: Iterable[Endpoint]) -> list[str]:
        """Take the graph's current publishers; returns notes on changes of the sources (to log)."""
        self._endpoints = tuple(endpoints)
        notes = []
        for source in self._allowed:
            present = frozenset(e.gid for e in self._endpoints if e.node == source)
            pinned = self._pinned.get(source)
            if pinned is not None and not (pinned & present):
                del self._pinned[source]  # the pinned node left (restarted): pin the next one
                notes.append(f"source {source} left the graph")
                pinned = None
            if pinned is None:
                self._impostors.pop(source, None)
                if len(present) == 1:
                    self._pinned[source] = present
                    notes.append(f"source {source} recognised (publisher {present_hex(present)})")
                elif len(present) > 1:
                    reason = (f"{len(present)} publishers of nodes named {source} appeared at once: "
                              "they cannot be told apart, all are refused until one leaves")
                    if self._impostors.get(source) != [reason]:
                        notes.append(reason)
                    self._impostors[source] = [reason]
            else:
                newcomers = present - pinned
                if newcomers and source not in self._impostors:
                    notes.append(f"another node named {source} publishes the command topic: refused "
                                 "(the first one stays the source)")
                    self._impostors[source] = ["a second node with the source's name appeared after it (an impostor)"]
                elif not newcomers:
                    self._impostors.pop(source, None)
        return notes

    def source_gids(self) -> frozenset[bytes]:
        gids: frozenset[bytes] = frozenset()
        for pinned in self._pinned.values():
            gids |= pinned
        return gids

    def listed_unnamed(self, gid: bytes) -> bool:
        """The graph lists this publisher, but not yet with its node's name (see names)."""
        return any(same_gid(gid, e.gid) and UNKNOWN_NODE_NAME in e.node for e in self._endpoints)

    def names(self, gid: bytes) -> bool:
        """The graph lists this publisher with its node's name. A publisher's endpoint is discovered
        before its node's name (that comes on a topic of its own): a source that publishes at once
        after it starts is listed, for a moment, under _NODE_NAME_UNKNOWN_."""
        return any(same_gid(gid, e.gid) and UNKNOWN_NODE_NAME not in e.node for e in self._endpoints)

    def decide(self, gid) -> Decision:
        gid = normalize_gid(gid)
        if any(same_gid(gid, allowed) for allowed in self.source_gids()):
            self.accepted += 1
            node = next((e.node for e in self._endpoints if same_gid(gid, e.gid)), "source")
            return Decision(True, node, "", node=node if node != "source" else "")
        endpoint = next((e for e in self._endpoints if same_gid(gid, e.gid)), None)
        if endpoint is None:
            publisher = f"unknown publisher {gid.hex()}"
            reason = "its publisher is not in the ROS graph"
        elif UNKNOWN_NODE_NAME in endpoint.node:
            publisher = f"unnamed publisher {gid.hex()}"
            reason = f"the ROS graph has not named its node (waited {GRAPH_CATCH_UP_S} s)"
        elif endpoint.node in self._allowed:
            publisher = f"{endpoint.node} ({gid.hex()})"
            reason = "; ".join(self._impostors.get(endpoint.node, ["not the pinned publisher of this source"]))
        else:
            publisher = endpoint.node
            reason = f"not a command source (allowed: {', '.join(self._allowed)})"
        count = self.refused.get(publisher, 0) + 1
        self.refused[publisher] = count
        # The node only where the graph names it and it is not a source's name (an impostor's answer must
        # not read as the source's own: its sender would take the refusal for its own piece's)
        node = endpoint.node if endpoint is not None and UNKNOWN_NODE_NAME not in endpoint.node \
            and endpoint.node not in self._allowed else ""
        return Decision(False, publisher, reason, first_from_publisher=count == 1, node=node)

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())

    def summary(self) -> dict[str, str]:
        """Key/values for diagnostics."""
        return {
            "sources": ", ".join(self._allowed),
            "recognised": ", ".join(s for s in self._allowed if s in self._pinned) or "none",
            "trajectories_from_sources": str(self.accepted),
            "foreign_trajectories": str(self.refused_total),
            "foreign_publishers": ", ".join(f"{p} ({n})" for p, n in sorted(self.refused.items())) or "none",
            "problem": "; ".join(r for reasons in self._impostors.values() for r in reasons) or "none",
        }


class SenderLookup:
    """When a message's sender is looked up in the ROS graph again before it is judged.

    A publisher's endpoint is discovered before its node's name (SourceArbiter.names). A sender the
    graph does not name yet: the graph is read again at its first message, and at most every
    `refresh_interval` for its later ones; one the graph lists unnamed is waited for (wait_until_named,
    `timeout` at most), once per publisher and only where `may_wait()` says so: the wait holds the thread
    that takes the messages, so not while a stream plays (its next pieces would queue behind the wait
    and come late). A publisher absent from the graph (gone already, or not discovered) is not waited for."""

    def __init__(self, refresh: Callable[[], None], timeout: float = GRAPH_CATCH_UP_S, refresh_interval: float = 0.05,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep):
        self.refresh, self.timeout, self.refresh_interval = refresh, timeout, refresh_interval
        self.clock, self.sleep = clock, sleep
        self._seen: set[bytes] = set()
        self._waited: set[bytes] = set()
        self._last_refresh = -float("inf")
        self.waits = 0  # waits so far (a test's count)

    def settle(self, gid: bytes, names: Callable[[bytes], bool], listed_unnamed: Callable[[bytes], bool],
               may_wait: Callable[[], bool]) -> bool:
        """Look `gid` up as said above; True if the graph names it now."""
        if names(gid):
            return True
        first = gid not in self._seen
        self._seen.add(gid)
        now = self.clock()
        if first or now - self._last_refresh >= self.refresh_interval:
            self._last_refresh = now
            self.refresh()
            if names(gid):
                return True
        if gid in self._waited or not listed_unnamed(gid) or not may_wait():
            return False
        self._waited.add(gid)
        self.waits += 1
        return wait_until_named(lambda: names(gid), self.refresh, self.timeout, self.clock, self.sleep)


def wait_until_named(named: Callable[[], bool], refresh: Callable[[], None], timeout: float = GRAPH_CATCH_UP_S,
                     clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                     poll: float = 0.01) -> bool:
    """Refresh the graph until `named()` (the sender is listed with its node's name) or `timeout` has
    passed; True if named. A message or request can reach us before the graph names its sender (see
    SourceArbiter.names): waited out, so a source that is quick is not refused."""
    deadline = clock() + timeout
    while True:
        if named():
            return True
        refresh()
        if named():
            return True
        if clock() >= deadline:
            return False
        sleep(poll)


def present_hex(gids: Iterable[bytes]) -> str:
    return ", ".join(sorted(g.hex() for g in gids))


@dataclass(frozen=True)
class CallerRules:
    """Who may call each guarded service: {service: [node names or '*']}; relative names join the
    node's namespace. A service not listed is open to everyone (the stop commands)."""
    rules: Mapping[str, tuple[str, ...]]

    @classmethod
    def from_mapping(cls, rules: Mapping[str, Sequence[str]], namespace: str = "/") -> "CallerRules":
        parsed = {}
        for service, names in rules.items():
            if isinstance(names, str) or not all(isinstance(n, str) for n in names):
                raise ValueError(f"callers.{service}: expected a list of node names or '*', got {names!r}")
            parsed[service] = tuple(ANYONE if n.strip() == ANYONE else qualify(n, namespace) for n in names)
        return cls(parsed)

    def allows(self, service: str, caller: str | None) -> bool:
        """`caller`: the calling node's fully qualified name, None if the graph does not know it."""
        allowed = self.rules.get(service)
        if allowed is None or ANYONE in allowed:
            return True
        return caller is not None and caller in allowed

    def describe(self, service: str) -> str:
        allowed = self.rules.get(service)
        if allowed is None or ANYONE in allowed:
            return "anyone"
        return ", ".join(allowed) if allowed else "nobody"


class StreamOwnerWatch:
    """Tells a trajectory node when the drives play a stream that is not its own.

    The bridge reports with each drive_states whose trajectory the drives play
    (DriveState.trajectory_source; empty while holding). The path check cannot see a foreign stream:
    it reads the following error, which stays small while the drives follow whatever they play. A
    report of another source counts once it is stamped `grace` s after the watch started (before,
    the bridge may still play what came before this node's first message) and it has lasted
    `persist` s (a report the bridge made just before it took this node's next message is no takeover).
    """

    def __init__(self, own: str, grace: float = 0.25, persist: float = 0.1):
        self.own, self.grace, self.persist = own, float(grace), float(persist)
        self._started: float | None = None
        self._run: tuple[str, float] | None = None  # (other source, stamp of its first report in a row)
        self._confirmed: str | None = None

    def start(self, now: float) -> None:
        self._started, self._run, self._confirmed = now, None, None

    def stop(self) -> None:
        self._started, self._run, self._confirmed = None, None, None

    def report(self, source: str, stamp: float) -> None:
        """One drive_states' trajectory_source, with its stamp (any thread)."""
        if self._started is None or stamp < self._started + self.grace:
            return
        if not source or source == self.own:
            self._run = None
            return
        if self._run is None or self._run[0] != source:
            self._run = (source, stamp)
        if stamp - self._run[1] >= self.persist:
            self._confirmed = source

    def taken_over_by(self) -> str | None:
        """The other source whose trajectory the drives play, once confirmed; else None."""
        return self._confirmed
