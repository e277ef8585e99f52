"""Command source arbitration and caller rules (par4_ros.command_source, no ROS)."""
import pytest

from par4_ros.command_source import (GRAPH_CATCH_UP_S, CallerRules, Endpoint, SenderLookup, SourceArbiter, normalize_gid,
                                     qualify, same_gid, wait_until_named)

OWN = bytes.fromhex("010f78fde448016a0000000000002603")
PLAYER = bytes.fromhex("010f78fd11111111000000000000aa03")
IMPOSTOR = bytes.fromhex("010f78fd22222222000000000000bb03")


def test_names_resolve_in_the_namespace():
    assert qualify("trajectory", "/") == "/trajectory"
    assert qualify("trajectory", "/robot1") == "/robot1/trajectory"
    assert qualify("/cell/planner", "/robot1") == "/cell/planner"
    with pytest.raises(ValueError):
        qualify(" ", "/")


def test_gids_compare_as_bytes_whatever_container():
    assert normalize_gid(list(OWN)) == OWN
    assert same_gid(OWN, OWN + bytes(8))        # a zero-padded, longer storage of the same GID
    assert not same_gid(OWN, OWN[:-1] + b"\x00")
    assert not same_gid(OWN, PLAYER)


def test_only_the_source_of_its_own_namespace_is_accepted():
    arbiter = SourceArbiter(["trajectory"], "/robot1")
    arbiter.update([Endpoint("/robot1/trajectory", OWN), Endpoint("/robot2/trajectory", PLAYER)])
    assert arbiter.decide(list(OWN)).accepted
    refused = arbiter.decide(PLAYER)
    assert not refused.accepted and refused.publisher == "/robot2/trajectory"
    assert "not a command source" in refused.reason and refused.first_from_publisher
    again = arbiter.decide(PLAYER)
    assert not again.accepted and not again.first_from_publisher   # logged once per publisher
    assert arbiter.refused == {"/robot2/trajectory": 2} and arbiter.accepted == 1
    summary = arbiter.summary()
    assert summary["foreign_trajectories"] == "2" and "/robot2/trajectory (2)" in summary["foreign_publishers"]


def test_a_publisher_the_graph_does_not_know_is_refused():
    arbiter = SourceArbiter(["trajectory"], "/")
    decision = arbiter.decide(PLAYER)
    assert not decision.accepted and "not in the ROS graph" in decision.reason


UNNAMED = "/_NODE_NAMESPACE_UNKNOWN_/_NODE_NAME_UNKNOWN_"  # as rmw lists an endpoint before its node's name


def test_a_source_listed_before_its_node_is_named_is_accepted_once_named():
    # The CI failure of 2026-12-24: the trajectory node's first message came while the graph listed
    # its publisher unnamed; refused as "not a command source", the goal then failed.
    arbiter = SourceArbiter(["trajectory"], "/")
    graph = [[Endpoint(UNNAMED, OWN)], [Endpoint(UNNAMED, OWN)], [Endpoint("/trajectory", OWN)]]
    refreshes, now = [], [0.0]

    def refresh():
        refreshes.append(now[0])
        arbiter.update(graph[min(len(refreshes) - 1, len(graph) - 1)])

    def sleep(seconds):
        now[0] += seconds
    assert not arbiter.names(OWN)
    assert wait_until_named(lambda: arbiter.names(OWN), refresh, clock=lambda: now[0], sleep=sleep)
    assert len(refreshes) == 3 and arbiter.decide(OWN).accepted


def test_a_publisher_that_stays_unnamed_is_refused_after_the_wait():
    arbiter = SourceArbiter(["trajectory"], "/")
    now = [0.0]

    def sleep(seconds):
        now[0] += seconds
    named = wait_until_named(lambda: arbiter.names(OWN), lambda: arbiter.update([Endpoint(UNNAMED, OWN)]),
                             clock=lambda: now[0], sleep=sleep)
    assert not named and GRAPH_CATCH_UP_S <= now[0] < GRAPH_CATCH_UP_S + 0.05
    decision = arbiter.decide(OWN)
    assert not decision.accepted and decision.publisher.startswith("unnamed publisher")
    assert "not named its node" in decision.reason


class FakeGraph:
    """A graph that lists `gid` unnamed until `named_after` refreshes, on a clock of its own."""

    def __init__(self, arbiter, gid, named_after=None, listed=True):
        self.arbiter, self.gid, self.named_after, self.listed = arbiter, gid, named_after, listed
        self.refreshes, self.now = 0, 0.0

    def refresh(self):
        self.refreshes += 1
        named = self.named_after is not None and self.refreshes > self.named_after
        endpoints = [Endpoint("/trajectory" if named else UNNAMED, self.gid)] if self.listed else []
        self.arbiter.update(endpoints)

    def sleep(self, seconds):
        self.now += seconds

    def lookup(self):
        return SenderLookup(self.refresh, clock=lambda: self.now, sleep=self.sleep)

    def settle(self, lookup, may_wait=True):
        return lookup.settle(self.gid, self.arbiter.names, self.arbiter.listed_unnamed, lambda: may_wait)


def test_the_sender_lookup_waits_for_a_listed_unnamed_sender_once_and_only_while_it_may():
    arbiter = SourceArbiter(["trajectory"], "/")
    graph = FakeGraph(arbiter, OWN, named_after=5)
    lookup = graph.lookup()
    assert not graph.settle(lookup, may_wait=False) and graph.refreshes == 1 and lookup.waits == 0  # a stream plays
    assert graph.settle(lookup) and lookup.waits == 1 and arbiter.decide(OWN).accepted
    # one that stays unnamed: waited for once, then only looked up again (every 50 ms at most)
    arbiter, stranger = SourceArbiter(["trajectory"], "/"), FakeGraph(None, PLAYER)
    stranger.arbiter = arbiter
    lookup = stranger.lookup()
    assert not stranger.settle(lookup) and lookup.waits == 1
    assert GRAPH_CATCH_UP_S <= stranger.now < GRAPH_CATCH_UP_S + 0.05
    refreshes, waited_until = stranger.refreshes, stranger.now
    assert not stranger.settle(lookup) and stranger.refreshes == refreshes + 1 and stranger.now == waited_until
    assert not stranger.settle(lookup) and stranger.refreshes == refreshes + 1  # within 50 ms: not again
    stranger.now += 0.05
    assert not stranger.settle(lookup) and stranger.refreshes == refreshes + 2 and lookup.waits == 1


def test_the_sender_lookup_does_not_wait_for_a_publisher_the_graph_does_not_list():
    arbiter = SourceArbiter(["trajectory"], "/")
    graph = FakeGraph(arbiter, PLAYER, listed=False)  # gone already, or never discovered
    lookup = graph.lookup()
    assert not graph.settle(lookup) and graph.refreshes == 1 and lookup.waits == 0 and graph.now == 0.0


def test_an_impostors_refusal_does_not_carry_the_sources_name_as_its_node():
    arbiter = SourceArbiter(["trajectory"], "/")
    arbiter.update([Endpoint("/trajectory", OWN)])
    arbiter.update([Endpoint("/trajectory", OWN), Endpoint("/trajectory", IMPOSTOR), Endpoint("/robot2/x", PLAYER)])
    impostor = arbiter.decide(IMPOSTOR)
    assert not impostor.accepted and impostor.node == "" and impostor.publisher.startswith("/trajectory (")
    assert arbiter.decide(PLAYER).node == "/robot2/x" and arbiter.decide(OWN).node == "/trajectory"


def test_an_alternative_source_is_named_in_the_config():
    arbiter = SourceArbiter(["/cell/planner"], "/")
    arbiter.update([Endpoint("/trajectory", OWN), Endpoint("/cell/planner", PLAYER)])
    assert arbiter.decide(PLAYER).accepted
    assert not arbiter.decide(OWN).accepted


def test_a_later_node_with_the_sources_name_is_an_impostor_until_the_source_leaves():
    arbiter = SourceArbiter(["trajectory"], "/")
    arbiter.update([Endpoint("/trajectory", OWN)])
    notes = arbiter.update([Endpoint("/trajectory", OWN), Endpoint("/trajectory", IMPOSTOR)])
    assert any("another node named /trajectory" in n for n in notes)
    assert arbiter.decide(OWN).accepted
    refused = arbiter.decide(IMPOSTOR)
    assert not refused.accepted and "impostor" in refused.reason
    assert arbiter.summary()["problem"] != "none"
    # The impostor leaves: the pinned source goes on, the problem is gone.
    arbiter.update([Endpoint("/trajectory", OWN)])
    assert arbiter.summary()["problem"] == "none" and arbiter.decide(OWN).accepted
    # The source restarts (a new publisher): it is pinned anew and its old GID no longer counts.
    arbiter.update([])
    arbiter.update([Endpoint("/trajectory", PLAYER)])
    assert arbiter.decide(PLAYER).accepted and not arbiter.decide(OWN).accepted


def test_two_nodes_of_the_sources_name_at_once_are_both_refused():
    arbiter = SourceArbiter(["trajectory"], "/")
    arbiter.update([Endpoint("/trajectory", OWN), Endpoint("/trajectory", IMPOSTOR)])
    assert not arbiter.decide(OWN).accepted and not arbiter.decide(IMPOSTOR).accepted
    assert "cannot be told apart" in arbiter.summary()["problem"]
    arbiter.update([Endpoint("/trajectory", OWN)])
    assert arbiter.decide(OWN).accepted


@pytest.mark.parametrize("sources", [[], "trajectory", ["*"], [3]])
def test_bad_source_lists_are_refused(sources):
    with pytest.raises(ValueError):
        SourceArbiter(sources, "/")


def test_caller_rules():
    rules = CallerRules.from_mapping({"enable": ["operator", "/cell/plc"], "reset_fault": ["*"]}, "/robot1")
    assert rules.allows("enable", "/robot1/operator") and rules.allows("enable", "/cell/plc")
    assert not rules.allows("enable", "/robot2/operator")
    assert not rules.allows("enable", None)              # unidentified callers are refused where a rule exists
    assert rules.allows("reset_fault", None)             # '*'
    assert rules.allows("halt", None)                    # not listed: open to everyone
    assert rules.describe("enable") == "/robot1/operator, /cell/plc"
    with pytest.raises(ValueError):
        CallerRules.from_mapping({"enable": "operator"})


def test_the_nodes_own_stream_and_holding_are_never_a_takeover():
    from par4_ros.command_source import StreamOwnerWatch

    watch = StreamOwnerWatch("/auth/trajectory", grace=0.25, persist=0.1)
    watch.start(10.0)
    for k in range(100):
        watch.report("/auth/trajectory" if k % 3 else "", 10.0 + 0.02 * k)
    assert watch.taken_over_by() is None
    # What the bridge still played before this node's first message (within the grace) does not count.
    watch.start(20.0)
    for k in range(10):
        watch.report("/auth/planner", 20.0 + 0.02 * k)
    assert watch.taken_over_by() is None


def test_another_source_playing_for_a_while_is_a_takeover():
    from par4_ros.command_source import StreamOwnerWatch

    watch = StreamOwnerWatch("/auth/trajectory", grace=0.25, persist=0.1)
    watch.start(0.0)
    watch.report("/auth/trajectory", 0.5)
    watch.report("/auth/planner", 0.52)
    watch.report("/auth/trajectory", 0.54)   # one report just before the node's next message: no takeover
    watch.report("/auth/planner", 0.56)
    watch.report("/auth/planner", 0.62)
    assert watch.taken_over_by() is None      # 60 ms of it so far
    watch.report("/auth/planner", 0.68)
    assert watch.taken_over_by() == "/auth/planner"
    watch.stop()
    assert watch.taken_over_by() is None
