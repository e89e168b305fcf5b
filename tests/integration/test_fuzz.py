"""Bad input, fuzzed with Hypothesis, at every place the running lab reads from.

* Zenoh: one lab run (``fuzz_lab``, the launcher as a real process) serves
  the tests that publish bad payloads on every key a node reads: the pose
  key (controller and mirror), the wheel-command key (bridge and mirror),
  every other key the mirror reads (reference, state, link, events, any
  key under the prefix), and queries on the controller's state queryable.
  Each payload is a valid message with exactly one thing wrong, or random
  or truncated bytes, so what each reader must answer is known from the
  message rules (``docs/protocol.md``) without asking the code under test.
  A ledger keeps what was sent; the last test of the run waits for the lab
  to finish and compares it with the counters in the stats files, the
  throttled reject events and the tracking summary.
* UDP: the sim robot alone (``robot_alone``) gets garbage, truncated,
  unsigned, tampered, foreign, non-finite, stale and replayed frames at its
  link port; the robot must not move, and every frame must be counted under
  the reason ``docs/link-protocol.md`` gives for it.  A last valid frame
  then does move it, so the test could have seen a forged one that did.
* Config: malformed configs given to ``adp-service --config`` exit 2 with
  one line on stderr.
* A pose stamped now but captured in the future (``capture_attack_lab``).

Hypothesis runs derandomized (the examples follow from the test code, so
every run sends the same payloads), 200 examples per key, no deadline.
"""

from __future__ import annotations

import collections
import hashlib
import hmac
import math
import struct
import time
from pathlib import Path

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adp_service.messages import (
    SCHEMA_VERSION,
    ControllerState,
    Handover,
    Pose,
    Reference,
    WheelCommand,
    encode,
)

from .. import samples
from .labkit import (
    Nodes,
    Watcher,
    events_of,
    launch_watched,
    read_json,
    record,
    report,
    stopped_at,
    write_config,
    write_key,
)

ROBOT = "qbot1"
PREFIX = "e2e"
EXAMPLES = 200
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)
MAX_POSE_AGE = 1.0  # controller.max_pose_age, s
CMD_TIMEOUT = 0.5  # bridge.cmd_timeout: the bridge's max command age, s
FUZZ_DURATION = 22.0  # s of trajectory in the fuzz lab

ANY_BAD = "malformed|invalid"  # random bytes: which of the two depends on the bytes and the decoder


# --- payloads with one thing wrong -------------------------------------------------------------


def valid(kind: str, now: float, robot: str = ROBOT):
    """A valid message of ``kind`` for ``robot``, stamped ``now``."""
    h = samples.header(robot, 7, now)
    if kind == "pose":
        return samples.pose(now, robot, 7, x=0.5, y=0.1, theta=1.0)
    if kind == "cmd":
        return samples.command(now, robot, 7, w_left=3.0, w_right=4.0, v=0.12, w=0.1, pose_time=now)
    if kind == "reference":
        return Reference(**h, t=1.0, x=0.5, y=0.0, theta=1.57, v=0.3, w=0.4)
    if kind == "state":
        return samples.controller_state(now, robot, 7)
    if kind == "link":
        return samples.link_stats(
            now, robot, 7, acked=9, lost=1, rtt_ms_last=0.2, rtt_ms_p50=0.2, rtt_ms_p99=0.4
        )
    if kind == "event":
        return samples.event(now, robot, 7)
    raise ValueError(kind)


KINDS = ("pose", "cmd", "reference", "state", "link", "event")
# Array positions of the float fields (bounded, so NaN, infinities and 1e308 are refused) and of
# one field of each other type, per message kind (docs/protocol.md).
FLOATS = {
    "pose": [4, 5, 6, 7, 8],
    "cmd": [4, 5, 6, 7, 8, 10],
    "reference": [4, 5, 6, 7, 8, 9, 10],
    "state": [4, 5, 11, 12, 13],
    "link": [4, 9, 10, 11, 12, 13, 14, 15],
    "event": [4],
}
NESTED = {"state": [8, 9, 10]}  # z, u, W: one element made bad
OTHER_FIELDS = {
    "pose": [2, 3],
    "cmd": [3, 9],
    "reference": [3],
    "state": [6, 7],
    "link": [5, 6],
    "event": [5, 6, 7],
}
BAD_FLOATS = [math.nan, math.inf, -math.inf, 1e308, -1e308]
raw = msgspec.msgpack.encode


def as_list(msg) -> list:
    return msgspec.msgpack.decode(encode(msg))


# A defect: (name, payload function of now) and the reasons each kind of reader gives.
# Readers: "typed" (the controller on the pose key, the bridge on the command key: the key's type
# and the header's robot and time), "mirror" (any message type, checked against the key).
# A reason of None means the reader accepts the message.  The mirror applies the controller's time
# window too (docs/protocol.md), but not its order: a pose captured before the last one is recorded.


@st.composite
def defects(draw, kind: str, robot_key: bool, event_key: bool = False, typed: bool = True):
    """(defect name, payload builder(now) -> bytes, {reader: expected reason or None})."""
    choices = [
        "bytes",
        "truncated",
        "schema",
        "schema_range",
        "robot_invalid",
        "float",
        "type",
        "tag",
    ]
    if robot_key:
        choices += ["robot", "wrong_type"]
    if event_key:
        choices += ["wrong_type", "event_node"]
    if typed:
        choices += ["stale", "future"] + (
            ["capture_past", "capture_reordered"] if kind == "pose" else []
        )
    name = draw(st.sampled_from(choices))
    both = lambda r: {"typed": r, "mirror": r}  # noqa: E731
    if name == "bytes":
        data = draw(st.binary(max_size=300))
        return name, (lambda now: data), both(ANY_BAD)
    if name == "truncated":
        cut = draw(st.floats(0.0, 1.0, exclude_max=True))
        return (
            name,
            (lambda now: (b := encode(valid(kind, now)))[: int(cut * len(b))]),
            both("malformed"),
        )
    if name in ("schema", "schema_range"):
        s = draw(
            st.integers(0, 255).filter(lambda x: x != SCHEMA_VERSION)
            if name == "schema"
            else st.one_of(st.integers(-(2**63), -1), st.integers(256, 2**63))
        )
        return name, _set(kind, 1, s), both("schema" if name == "schema" else "invalid")
    if name == "robot":
        rid = draw(
            st.from_regex(r"[A-Za-z0-9_-]{1,32}", fullmatch=True).filter(lambda x: x != ROBOT)
        )
        return name, _set(kind, 2, rid), both("robot")
    if name == "robot_invalid":
        rid = draw(
            st.one_of(
                st.just(""),
                st.text(min_size=33, max_size=40, alphabet="ab"),
                st.text(min_size=1, max_size=10).filter(
                    lambda x: not all(c.isascii() and (c.isalnum() or c in "_-") for c in x)
                ),
                st.integers(-(2**63), 2**64 - 1),
                st.none(),
            )
        )
        return name, _set(kind, 2, rid), both("invalid")
    if name == "float":
        pos = draw(st.sampled_from(FLOATS[kind] + NESTED.get(kind, [])))
        bad = draw(st.sampled_from(BAD_FLOATS))
        if pos in NESTED.get(kind, []):
            i = draw(st.integers(0, 1))

            def build(now, pos=pos, bad=bad, i=i):
                a = as_list(valid(kind, now))
                a[pos] = list(a[pos])
                a[pos][i] = bad
                return raw(a)

            return name, build, both("invalid")
        return name, _set(kind, pos, bad), both("invalid")
    if name == "type":  # a value of another type (an int would do for a float, a str for a str)
        pos = draw(st.sampled_from(FLOATS[kind] + OTHER_FIELDS[kind]))
        bad = draw(
            st.sampled_from(
                ["x", None, [1.0], {"a": 1}]
                if pos in FLOATS[kind]
                else [None, [1.0], {"a": 1}, 1.5]
            )
        )
        return name, _set(kind, pos, bad), both("invalid")
    if name == "tag":
        how = draw(st.sampled_from(["unknown", "missing", "map", "no_tag", "extra"]))

        def build(now, how=how):
            a = as_list(valid(kind, now))
            if how == "unknown":
                a[0] = a[0] + "x"
            elif how == "missing":
                a = a[:5]
            elif how == "no_tag":
                a = a[1:]
            elif how == "extra":
                a = a + [0.0]
            else:
                return raw(dict(zip(map(str, range(len(a))), a)))
            return raw(a)

        return name, build, both("invalid")
    if name == "wrong_type":
        other = draw(st.sampled_from([k for k in KINDS if k != kind]))
        return name, (lambda now: encode(valid(other, now))), {"typed": "invalid", "mirror": "key"}
    if name == "event_node":
        node = draw(st.sampled_from(["bridge", "sim", "mirror", "x"]))
        return (
            name,
            (lambda now: encode(msgspec.structs.replace(valid("event", now), node=node))),
            {"mirror": "node"},
        )
    age = draw(st.floats(10.0, 1e6))
    if name == "stale":
        return name, _set(kind, 4, None, lambda now: now - age), both("stale")
    if name == "future":
        return name, _set(kind, 4, None, lambda now: now + age), both("future")
    if (
        name == "capture_past"
    ):  # stamped now, captured long ago: the capture time gets the stamp's window
        return name, _set(kind, 8, None, lambda now: now - age), both("stale")
    # capture_reordered: stamped now, captured within the window but before the last pose taken (the
    # sim's poses come every 8 ms): out of order
    back = draw(st.floats(0.1, 0.8))
    return name, _set(kind, 8, None, lambda now: now - back), {"typed": "order", "mirror": None}


def _set(kind: str, pos: int, value, fn=None):
    def build(now):
        a = as_list(valid(kind, now))
        a[pos] = fn(now) if fn is not None else value
        return raw(a)

    return build


# --- the ledger: what was sent, per reader and key ------------------------------------------------


class Ledger:
    """What the fuzzing tests sent on Zenoh, per reader and key (``add``), the queries they made
    (``queries``) and which of them ran (``ran``, filled by each as it sends)."""

    def __init__(self):
        self.expected: dict[tuple[str, str], collections.Counter] = collections.defaultdict(
            collections.Counter
        )
        self.accepted: dict[tuple[str, str], int] = collections.Counter()
        self.sent: collections.Counter = collections.Counter()
        self.defects: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        self.burst = 0
        self.times: dict[str, list[float]] = {}  # key -> [first, last] send time
        self.t_first: float | None = None
        self.t_last: float | None = None
        self.queries: collections.Counter = collections.Counter()
        self.ran: set[str] = set()

    def add(self, key: str, readers: dict[str, str], expected: dict, defect: str) -> None:
        self.sent[key] += 1
        self.defects[key][defect] += 1
        now = time.time()
        self.t_first = self.t_first or now
        self.t_last = now
        self.times.setdefault(key, [now, now])[1] = now
        for role, node in readers.items():
            if role not in expected:
                continue
            reason = expected[role]
            if reason is None:
                self.accepted[(node, key)] += 1
            else:
                self.expected[(node, key)][reason] += 1


@pytest.fixture(scope="module")
def ledger():
    """The module's ledger: filled by the fuzzing tests, checked by the tests after them, which take
    it through ``fuzzed`` (it fills what is missing)."""
    return Ledger()


# --- the shared lab ----------------------------------------------------------------------------


class Injector:
    """Publishes from the test's peer with congestion control BLOCK: nothing is dropped on the way
    out."""

    def __init__(self, watcher: Watcher):
        import zenoh

        self.w = watcher
        self.block = zenoh.CongestionControl.BLOCK
        self.pubs: dict[str, object] = {}

    def put(self, key: str, payload: bytes) -> None:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.w.session.declare_publisher(
                key, congestion_control=self.block
            )
        pub.put(payload)


@pytest.fixture(scope="module")
def fuzz_lab(tmp_path_factory):
    run, lab, w = launch_watched(tmp_path_factory.mktemp("fuzz"), FUZZ_DURATION)
    cmds = record(w, f"{PREFIX}/robots/{ROBOT}/wheels/cmd", WheelCommand)
    try:
        w.wait_for_poses(120, timeout=30)
        for n in ("controller", "bridge", "mirror"):
            w.wait_for_node(n)
        time.sleep(0.5)  # the controller has taken its first poses (the `order` check needs one)
        yield {
            "lab": lab,
            "watcher": w,
            "inject": Injector(w),
            "cmds": cmds,
            "run": run,
            "t0": time.time(),
        }
        lab.wait(FUZZ_DURATION + 60)
    finally:
        w.close()
        lab.close()


def _pose_key():
    return f"{PREFIX}/robots/{ROBOT}/pose"


def _cmd_key():
    return f"{PREFIX}/robots/{ROBOT}/wheels/cmd"


@FUZZ
@given(d=defects("pose", robot_key=True))
def test_fuzz_pose_key(fuzz_lab, ledger, d):
    """Bad payloads on the pose key, read by the controller and the mirror."""
    name, build, expected = d
    fuzz_lab["inject"].put(_pose_key(), build(time.time()))
    ledger.ran.add("pose")
    ledger.add(_pose_key(), {"typed": "controller", "mirror": "mirror"}, expected, name)
    time.sleep(0.002)


@FUZZ
@given(d=defects("cmd", robot_key=True))
def test_fuzz_wheel_command_key(fuzz_lab, ledger, d):
    """Bad payloads on the wheel-command key, read by the bridge and the mirror.

    The bridge keeps only the newest command (a RingChannel of one), so a
    payload superseded before its intake thread reads it is never seen.  To
    give each bad payload the best chance to be read, it is sent right after
    one of the controller's own commands (they come at the pose rate, 120 Hz).
    """
    name, build, expected = d
    rec = fuzz_lab["cmds"]
    end = time.time() + 1.0
    while (
        time.time() < end
    ):  # 2 ms after one of the controller's commands left it, 6 ms before the next
        items = rec.all()
        if items and 0.0 <= time.time() - items[-1][1].stamp < 0.003:
            time.sleep(max(0.0, items[-1][1].stamp + 0.002 - time.time()))
            break
        time.sleep(0.0003)
    fuzz_lab["inject"].put(_cmd_key(), build(time.time()))
    ledger.ran.add("cmd")
    ledger.add(_cmd_key(), {"typed": "bridge", "mirror": "mirror"}, expected, name)


@settings(FUZZ, max_examples=1)
@given(batch=st.lists(defects("cmd", robot_key=True), min_size=EXAMPLES, max_size=EXAMPLES))
def test_fuzz_wheel_command_key_burst(fuzz_lab, ledger, batch):
    """The same kind of bad commands, 200 back to back, as a flooding publisher sends them."""
    now = time.time()
    payloads = [(build(now), name, expected) for name, build, expected in batch]
    for data, name, expected in payloads:
        fuzz_lab["inject"].put(_cmd_key(), data)
        ledger.add(_cmd_key(), {"typed": "bridge", "mirror": "mirror"}, expected, name)
    ledger.burst += len(payloads)
    ledger.ran.add("burst")


MIRROR_KEYS = {
    "reference": (f"{PREFIX}/robots/{ROBOT}/reference", True, False),
    "state": (f"{PREFIX}/robots/{ROBOT}/state", True, False),
    "link": (f"{PREFIX}/robots/{ROBOT}/link", True, False),
    "event": (f"{PREFIX}/events/controller", False, True),
}


@pytest.mark.parametrize("kind", list(MIRROR_KEYS))
def test_fuzz_keys_only_the_mirror_reads(fuzz_lab, ledger, kind):
    """Bad payloads on the reference, state, link and event keys (the mirror reads them all)."""
    key, robot_key, event_key = MIRROR_KEYS[kind]

    @FUZZ
    @given(d=defects(kind, robot_key=robot_key, event_key=event_key, typed=False))
    def run(d):
        name, build, expected = d
        fuzz_lab["inject"].put(key, build(time.time()))
        ledger.add(key, {"mirror": "mirror"}, expected, name)
        time.sleep(0.001)

    run()
    ledger.ran.add(f"mirror:{kind}")


CHUNK = st.from_regex(r"[a-z0-9_-]{1,16}", fullmatch=True)


@FUZZ
@given(chunk=CHUNK, d=defects("pose", robot_key=False, typed=False))
def test_fuzz_any_key_under_the_prefix(fuzz_lab, ledger, chunk, d):
    """Bad payloads on keys outside the key layout (the mirror subscribes to the whole prefix)."""
    name, build, expected = d
    key = f"{PREFIX}/fuzz/{chunk}"
    fuzz_lab["inject"].put(key, build(time.time()))
    ledger.ran.add("other keys")
    ledger.add("(other keys)", {"mirror": "mirror"}, expected, name)
    time.sleep(0.001)


@FUZZ
@given(
    chunk=st.one_of(st.just(ROBOT), st.just("*"), st.just("**"), CHUNK),
    payload=st.one_of(st.none(), st.binary(max_size=64)),
)
def test_fuzz_state_queryable(fuzz_lab, ledger, chunk, payload):
    """Queries on the controller's state queryable, for any robot, with any payload.

    A query for this robot, ``*`` or ``**`` gets exactly one reply, this
    robot's ControllerState on its own key; a query for a robot the
    controller does not serve gets none.
    """
    w = fuzz_lab["watcher"]
    ledger.ran.add("queries")
    key = f"{PREFIX}/robots/{chunk}/state" if chunk != "**" else f"{PREFIX}/robots/**"
    got, handovers = [], []
    for r in w.session.get(key, payload=payload, timeout=2.0):
        assert r.ok is not None, r.err.payload.to_bytes()
        if str(r.ok.key_expr).endswith("/handover"):  # `**` reaches the ownership queryable too
            handovers.append(msgspec.msgpack.Decoder(Handover).decode(r.ok.payload.to_bytes()))
            continue
        got.append(
            (
                str(r.ok.key_expr),
                msgspec.msgpack.Decoder(ControllerState).decode(r.ok.payload.to_bytes()),
            )
        )
    if chunk in (ROBOT, "*", "**"):
        ledger.queries["served"] += 1
        assert (
            len(got) == 1
            and got[0][0] == f"{PREFIX}/robots/{ROBOT}/state"
            and got[0][1].robot == ROBOT
        ), got
        assert [h.robot for h in handovers] == ([ROBOT] if chunk == "**" else [])
    else:
        ledger.queries["unknown robot"] += 1
        assert got == [], got


# Each part of the ledger and the fuzzing test that fills it.
FILLERS = {
    "pose": lambda lab, led: test_fuzz_pose_key(fuzz_lab=lab, ledger=led),
    "cmd": lambda lab, led: test_fuzz_wheel_command_key(fuzz_lab=lab, ledger=led),
    "burst": lambda lab, led: test_fuzz_wheel_command_key_burst(fuzz_lab=lab, ledger=led),
    **{
        f"mirror:{kind}": (
            lambda lab, led, kind=kind: test_fuzz_keys_only_the_mirror_reads(
                fuzz_lab=lab, ledger=led, kind=kind
            )
        )
        for kind in MIRROR_KEYS
    },
    "other keys": lambda lab, led: test_fuzz_any_key_under_the_prefix(fuzz_lab=lab, ledger=led),
    "queries": lambda lab, led: test_fuzz_state_queryable(fuzz_lab=lab, ledger=led),
}


@pytest.fixture(scope="module")
def fuzzed(fuzz_lab, ledger):
    """The ledger, full, once the lab has finished its run.  A fuzzing test that did not run before
    (a check run alone, or picked with ``-k``) runs here first, so no check passes on an empty
    ledger; one whose part is still empty fails here."""
    for part, fill in FILLERS.items():
        if part not in ledger.ran:
            fill(fuzz_lab, ledger)
    empty = [p for p in FILLERS if p not in ledger.ran]
    if empty or not ledger.sent or not ledger.expected:
        pytest.fail(f"the fuzz ledger is empty for {empty or 'every key'}: nothing to check")
    fuzz_lab["lab"].wait(FUZZ_DURATION + 60)
    return ledger


def _reject_events(ev, node):
    return [e for e in ev if e["node"] == node and e["kind"] == "reject"]


def test_every_bad_payload_was_rejected_counted_and_logged_and_the_loop_kept_tracking(
    fuzz_lab, fuzzed
):
    """The lab ran to the end of its trajectory; compare the stats files with the ledger."""
    lab, run, ledger = fuzz_lab["lab"], fuzz_lab["run"], fuzzed
    assert lab.wait(FUZZ_DURATION + 60) == 0, lab.output()[-3000:]
    s = lab.summary()
    stats = {
        "controller": read_json(run / "controller-stats.json")["counters"],
        "bridge": read_json(run / "bridge-stats.json")["counters"],
        "mirror": read_json(run / "mirror-stats.json")["keys"],
    }
    # the mirror counts the first 64 unknown keys on their own and the rest under "(other keys)"
    other_keys = [
        k for k in stats["mirror"] if k.startswith(f"{PREFIX}/fuzz/") or k == "(other keys)"
    ]
    assert len(other_keys) <= 65
    mirror_other = collections.Counter()
    for k in other_keys:
        mirror_other.update(stats["mirror"][k]["rejected_by_reason"])
    table = {}
    for (node, key), want in sorted(ledger.expected.items()):
        got = collections.Counter(
            mirror_other
            if key == "(other keys)"
            else stats[node].get(key, {}).get("rejected_by_reason", {})
        )
        got_grouped = collections.Counter(got)
        got_grouped[ANY_BAD] = got_grouped.pop("malformed", 0) + got_grouped.pop("invalid", 0)
        want_grouped = collections.Counter(want)
        want_grouped[ANY_BAD] += want_grouped.pop("malformed", 0) + want_grouped.pop("invalid", 0)
        table[f"{node} {key}"] = {
            "sent_rejectable": sum(want.values()),
            "expected": dict(want_grouped),
            "counted": dict(got),
            "accepted_by_design": ledger.accepted.get((node, key), 0),
        }
        if node == "bridge":
            # Newest-only intake: it cannot read a command superseded before it looked (see the
            # test below); what it read it rejected for the reason it had.
            assert all(got_grouped[r] <= n for r, n in want_grouped.items()), (key, got, want)
            assert set(got_grouped) <= set(want_grouped)
            n_want = sum(want.values())
            assert sum(got.values()) >= n_want - ledger.burst - 0.05 * (n_want - ledger.burst)
        else:
            assert +got_grouped == +want_grouped, (node, key, dict(got), dict(want))
            # and random bytes aside, the exact reason too
            assert got["malformed"] >= want["malformed"] and got["invalid"] >= want["invalid"], (
                node,
                key,
                got,
                want,
            )
    ev = events_of(run)
    # Logged, and throttled: every node that rejected something on a key says so in the event log,
    # and never with one event per reject: at most its first 20 in detail plus one per reason per
    # second.
    span = max(1.0, ledger.t_last - ledger.t_first)
    logged = {}
    for node in ("controller", "bridge", "mirror"):
        events = _reject_events(ev, node)
        for key, by in stats[node].items():
            n = by["rejected"]
            if not n:
                continue
            m = len(
                [
                    e
                    for e in events
                    if e.get("key") == key
                    or e["text"].startswith(key + ":")
                    or f" on {key}:" in e["text"]
                ]
            )
            t0, t1 = ledger.times.get(key, ledger.times.get("(other keys)"))
            logged[f"{node} {key}"] = (n, m)
            assert m >= 1, (node, key, n)
            assert m <= 21 + len(by["rejected_by_reason"]) * (t1 - t0 + 2), (
                node,
                key,
                n,
                m,
                t1 - t0,
            )
    report(
        "fuzz_zenoh",
        examples_per_key=EXAMPLES,
        sent=dict(ledger.sent),
        defects={k: dict(v) for k, v in ledger.defects.items()},
        readers=table,
        logged_events=logged,
        queries=dict(ledger.queries),
        settle_s=s["settle_s"],
        final_err=s["robots"][ROBOT]["final_err"],
        fuzz_span_s=round(span, 2),
    )
    # And the loop kept tracking through all of it.
    assert s["stopped_by"] == "trajectory finished"
    assert s["settle_s"] is not None and s["robots"][ROBOT]["final_err"] < 0.05, s["robots"][ROBOT]


def test_state_queries_for_unknown_robots_leave_no_errors_behind(fuzz_lab, fuzzed):
    """A query for a robot the controller does not serve is refused quietly: no callback traceback.

    (Runs after the lab has stopped, so the controller's stderr is complete.)
    """
    assert fuzz_lab["lab"].proc.poll() is not None
    err = (fuzz_lab["run"] / "controller.stderr.log").read_text(errors="replace")
    tracebacks = err.count("Traceback")
    report(
        "fuzz_queryable",
        queries=dict(fuzzed.queries),
        controller_stderr_tracebacks=tracebacks,
        sample=[ln for ln in err.splitlines() if "Error" in ln][:1],
    )
    assert fuzzed.queries["unknown robot"] > 0
    assert tracebacks == 0, err[-1500:]


def test_the_bridge_accounts_for_every_command_it_did_not_forward(fuzz_lab, fuzzed):
    """Every bad command sent on the command key is counted by the bridge: rejected, or dropped
    unread (superseded before its intake read it, as the burst of 200 makes it).  The controller's
    own commands are never rejected, but one of them can be superseded (dropped) too, so:
    rejected <= sent <= rejected + dropped.

    (Runs after the lab has stopped, so the stats files are complete.)
    """
    assert fuzz_lab["lab"].proc.poll() is not None
    c = read_json(fuzz_lab["run"] / "bridge-stats.json")["counters"].get(_cmd_key(), {})
    sent = fuzzed.sent[_cmd_key()]
    report(
        "fuzz_bridge_accounting",
        sent=sent,
        burst=fuzzed.burst,
        rejected=c.get("rejected"),
        dropped=c.get("dropped"),
    )
    assert c.get("rejected", 0) <= sent <= c.get("rejected", 0) + c.get("dropped", 0), (sent, c)


# --- a pose captured in the future ----------------------------------------------------------------

ATTACK_DURATION = 10.0


def test_a_pose_captured_in_the_future_is_rejected_and_tracking_goes_on(tmp_path):
    """One pose, correctly stamped now, whose capture time is an hour ahead.

    Its stamp passes the age and future checks, and it is newer than the
    last pose; only its capture time is absurd.  The controller must reject
    it (counted), keep the trajectory clock where it was, and keep driving
    the robot to the end of the trajectory.
    """
    run, lab, w = launch_watched(tmp_path, ATTACK_DURATION)
    states = record(w, f"{PREFIX}/robots/{ROBOT}/state", ControllerState)
    poses = record(w, _pose_key(), Pose)
    try:
        w.wait_for_poses(120, timeout=30)
        w.wait_for_node("controller")
        time.sleep(2.0)
        now = time.time()
        t_before = states.all()[-1][1].t
        Injector(w).put(
            _pose_key(),
            encode(
                msgspec.structs.replace(
                    valid("pose", now), capture_time=now + 3600.0, x=0.5, y=0.0, theta=1.57
                )
            ),
        )
        t_attack = time.time()
        time.sleep(1.5)
        after = states.since(t_attack + 0.2)
        rc = lab.wait(ATTACK_DURATION + 60)
        t_end = time.time()
    finally:
        w.close()
        lab.close()
    s = lab.summary()
    ctl = read_json(run / "controller-stats.json")
    track = [
        p for p in poses.track(t_attack) if p[0] < t_attack + 60.0
    ]  # not the injected pose itself
    still = stopped_at(track, t_attack)
    by_reason = ctl["counters"][_pose_key()]["rejected_by_reason"]
    report(
        "capture_time_attack",
        t_traj_before=t_before,
        states_after=[(round(m.t, 3), m.mode) for _, m in after[:3]],
        lab_ended_after_attack_s=round(t_end - t_attack, 2),
        t_end=ctl["robots"][ROBOT].get("t_end"),
        rejected_by_reason=by_reason,
        robot_stopped_after_attack_s=None if still is None else round(still - t_attack, 3),
        stopped_by=s["stopped_by"],
    )
    assert rc == 0
    assert ctl["robots"][ROBOT]["t_end"] > ATTACK_DURATION - 0.5, ctl["robots"][
        ROBOT
    ]  # ran to the end
    assert sum(by_reason.values()) == 1, by_reason  # the forged pose, and no real pose after it
    assert after and all(m.mode == "tracking" and m.t < t_before + 5.0 for _, m in after), after[:3]
    assert s["settle_s"] is not None


# --- UDP frames straight at the robot -------------------------------------------------------------

# The command frame, written here from docs/link-protocol.md (not with the codec under test).
_CMD = struct.Struct("!4sBBH32sQdddd")
MOVE = (10.0, 10.0)  # wheel speeds of the forged frames, rad/s: 0.35 m/s straight ahead


def frame(
    key: bytes,
    seq: int,
    send_time: float,
    wl: float = MOVE[0],
    wr: float = MOVE[1],
    flags: int = 0,
    robot: str = ROBOT,
    magic: bytes = b"ADPC",
    version: int = 1,
    pose_time: float = 0.0,
) -> bytes:
    body = _CMD.pack(
        magic, version, flags, 0, robot.encode().ljust(32, b"\0"), seq, send_time, pose_time, wl, wr
    )
    return body + hmac.new(key, body, hashlib.sha256).digest()


def garbage_reason(b: bytes) -> str:
    """The reason the documented checks give for arbitrary bytes."""
    if len(b) < 5:
        return "truncated"
    if b[:4] != b"ADPC":
        return "bad_magic"
    if b[4] != 1:
        return "bad_version"
    return "truncated" if len(b) < 112 else ("bad_length" if len(b) > 112 else "bad_tag")


@st.composite
def forged(draw, key: bytes, s0: int):
    """(defect, frame builder(now) -> bytes, expected reason); s0 is the last sequence number
    accepted."""
    name = draw(
        st.sampled_from(
            [
                "garbage",
                "truncated",
                "long",
                "unsigned",
                "tampered",
                "wrong_robot",
                "non_finite",
                "replay_exact",
                "replay_old",
                "stale_time",
            ]
        )
    )
    newer = s0 + draw(
        st.integers(1, 10**9)
    )  # above the last accepted: only its other defect can refuse it
    if name == "garbage":
        b = draw(
            st.one_of(
                st.binary(max_size=200),
                st.binary(min_size=112, max_size=112),
                st.binary(max_size=120).map(lambda x: b"ADPC\x01" + x),
            )
        )
        return name, (lambda now: b), garbage_reason(b)
    if name == "truncated":
        k = draw(st.integers(0, 111))
        return name, (lambda now: frame(key, newer, now)[:k]), "truncated"
    if name == "long":
        extra = draw(st.binary(min_size=1, max_size=64))
        return name, (lambda now: frame(key, newer, now) + extra), "bad_length"
    if name == "unsigned":
        how = draw(st.sampled_from(["zero", "random", "other_key"]))
        tag = draw(st.binary(min_size=32, max_size=32))

        def build(now, how=how, tag=tag):
            f = frame(key if how != "other_key" else b"k" * 32, newer, now)
            return f[:80] + (b"\0" * 32 if how == "zero" else tag if how == "random" else f[80:])

        return name, build, "bad_tag"
    if name == "tampered":
        i = draw(st.integers(0, 111))
        x = draw(st.integers(1, 255))

        def build(now, i=i, x=x):
            f = bytearray(frame(key, newer, now))
            f[i] ^= x
            return bytes(f)

        return name, build, "bad_magic" if i < 4 else "bad_version" if i == 4 else "bad_tag"
    if name == "wrong_robot":
        rid = draw(
            st.from_regex(r"[A-Za-z0-9_-]{1,32}", fullmatch=True).filter(lambda r: r != ROBOT)
        )
        return name, (lambda now: frame(key, newer, now, robot=rid)), "wrong_robot"
    if name == "non_finite":
        field = draw(st.sampled_from(["send_time", "pose_time", "wl", "wr"]))
        bad = draw(st.sampled_from([math.nan, math.inf, -math.inf]))

        def build(now, field=field, bad=bad):
            kw = {"send_time": now, "pose_time": 0.0, "wl": MOVE[0], "wr": MOVE[1], field: bad}
            return frame(key, newer, kw.pop("send_time"), **kw)

        return name, build, "non_finite"
    if name == "replay_exact":
        return name, None, "replay"  # the accepted frame itself, sent again
    if name == "replay_old":
        old = draw(st.integers(0, s0))
        return name, (lambda now: frame(key, old, now)), "replay"
    skew = draw(st.floats(1.5, 1e6)) * draw(st.sampled_from([-1, 1]))
    return name, (lambda now: frame(key, newer, now + skew)), "stale_time"


@pytest.fixture(scope="module")
def udp_ledger():
    """The frames the UDP fuzzing test sent (``sent``: by expected reason, ``defects``: by kind,
    ``ran``), checked by the test after it, which takes it through ``udp_fuzzed``."""
    return {"sent": collections.Counter(), "defects": collections.Counter(), "ran": False}


@pytest.fixture(scope="module")
def robot_alone(tmp_path_factory):
    """The sim robot alone, never driven: one valid stop frame accepted, so replays have something
    to replay."""
    import socket

    tmp = tmp_path_factory.mktemp("udp")
    run = tmp / "run"
    cfg_path = write_config(tmp, mirror="off")
    from adp_service.config import load_config

    cfg = load_config(cfg_path)
    key = write_key(run)
    nodes = Nodes(run)
    w = Watcher(cfg_path, retry_ms=100)
    poses = record(w, _pose_key(), Pose)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = ("127.0.0.1", cfg.robots[0].link.port)
    try:
        nodes.start("sim", cfg_path)
        w.wait_for_node("sim")
        w.wait_for_poses(60, timeout=20)
        s0 = time.time_ns()
        first = frame(key, s0, time.time(), 0.0, 0.0, flags=0x01)  # a stop: accepted, moves nothing
        sock.sendto(first, addr)
        time.sleep(0.2)
        yield {
            "nodes": nodes,
            "poses": poses,
            "sock": sock,
            "addr": addr,
            "key": key,
            "s0": s0,
            "first": first,
            "run": run,
            "t0": time.time(),
        }
    finally:
        sock.close()
        w.close()
        nodes.close()


@settings(FUZZ, max_examples=2 * EXAMPLES)
@given(data=st.data())
def test_fuzz_udp_frames_at_the_robot(robot_alone, udp_ledger, data):
    """Garbage, truncated, over-long, unsigned, tampered, foreign, non-finite, replayed and stale
    frames."""
    o, UDP = robot_alone, udp_ledger
    name, build, reason = data.draw(forged(o["key"], o["s0"]))
    o["sock"].sendto(o["first"] if build is None else build(time.time()), o["addr"])
    UDP["sent"][reason] += 1
    UDP["defects"][name] += 1
    UDP["ran"] = True
    time.sleep(0.001)


@pytest.fixture(scope="module")
def udp_fuzzed(robot_alone, udp_ledger):
    """The UDP ledger, full: the fuzzing test runs here first if it did not run before (this check
    run alone); an empty ledger fails here."""
    if not udp_ledger["ran"]:
        test_fuzz_udp_frames_at_the_robot(robot_alone=robot_alone, udp_ledger=udp_ledger)
    if not udp_ledger["ran"] or not udp_ledger["sent"]:
        pytest.fail("the UDP fuzz ledger is empty: nothing to check")
    return udp_ledger


def test_no_forged_frame_moved_the_robot_and_each_was_counted_by_reason(robot_alone, udp_fuzzed):
    o, UDP = robot_alone, udp_fuzzed
    time.sleep(0.3)
    still = o["poses"].track(o["t0"])
    x0, y0 = still[0][1], still[0][2]
    drift = max(math.hypot(x - x0, y - y0) for _, x, y in still)
    # The control: a valid frame does move it (so a forged one that got through would have shown).
    seq = o["s0"] + 2 * 10**9
    t_go = time.time()
    o["sock"].sendto(frame(o["key"], seq, t_go), o["addr"])
    time.sleep(0.3)
    o["sock"].sendto(frame(o["key"], seq + 1, time.time(), 0.0, 0.0, flags=0x01), o["addr"])
    time.sleep(0.2)
    moved = o["poses"].track(t_go)
    gone = math.hypot(moved[-1][1] - x0, moved[-1][2] - y0)
    assert o["nodes"].stop("sim") == 0
    sim = read_json(o["run"] / "sim-stats.json")
    r = sim["robots"][ROBOT]
    report(
        "fuzz_udp",
        frames=sum(UDP["sent"].values()),
        defects=dict(UDP["defects"]),
        expected=dict(UDP["sent"]),
        counted=r["rejected_by_reason"],
        accepted=r["frames_accepted"],
        drift_during_fuzz_m=drift,
        poses_during_fuzz=len(still),
        control_moved_m=round(gone, 4),
    )
    assert len(still) > 100 and drift == 0.0, drift
    assert gone > 0.05, gone
    assert r["frames_accepted"] == 3  # the first stop, the control and its stop
    assert r["rejected_by_reason"] == dict(UDP["sent"]), (
        r["rejected_by_reason"],
        dict(UDP["sent"]),
    )
    assert sim["counters"][f"udp/127.0.0.1:{o['addr'][1]}"]["rejected"] == sum(UDP["sent"].values())


# --- malformed configs ----------------------------------------------------------------------------

BAD_CONFIGS = {  # case: what the file gets, and what the one line must name
    "bad_toml": ("append", "[bridge\ncmd_timeout = 0.5\n", "not valid TOML"),
    "wrong_type": ("append", '[bridge]\ncmd_timeout = "fast"\n', "$.bridge.cmd_timeout"),
    "unknown_field": ("append", "[bridge]\ncmd_timout = 0.5\n", "cmd_timout"),
    "out_of_range": ("append", "[sim]\ndropout = 1.5\n", "$.sim.dropout"),
    "wrong_enum": ("mirror", "loud", "$.mirror.mode"),
    "missing_trajectory_file": (
        "controller",
        'trajectory = "csv"\ntrajectory_file = "/nonexistent/ref.csv"',
        "/nonexistent/ref.csv",
    ),
    "missing_zenoh_config_file": (
        "zenoh",
        'config_file = "/nonexistent/zenoh.json5"',
        "/nonexistent/zenoh.json5",
    ),
    "missing_key_file": ("key", "/nonexistent/qbot1.key", "link key file not found"),
    "short_key_file": ("key", "short.key", "need at least 16"),
    "missing_config": ("none", None, "config file not found"),
}


def _bad_config(tmp: Path, case: str) -> Path:
    how, what, _ = BAD_CONFIGS[case]
    if how == "none":
        return tmp / "no-such-config.toml"
    if how == "append":
        return write_config(tmp, extra=what)
    if how == "mirror":
        return write_config(tmp, mirror=what)
    if how == "controller":
        return write_config(tmp, controller=what)
    cfg = write_config(tmp)
    text = cfg.read_text()
    if how == "zenoh":
        text = text.replace("[zenoh]\n", f"[zenoh]\n{what}\n", 1)
    else:  # key: the robot's link names a key file that is missing or too short
        if not what.startswith("/"):
            (tmp / what).write_bytes(b"abcd")
            what = str(tmp / what)
        text = text.replace("port = ", f'key_file = "{what}", port = ', 1)
    cfg.write_text(text)
    return cfg


@pytest.fixture(scope="module")
def bad_config_runs(tmp_path_factory):
    """``adp-service --config BAD --duration 5`` for every case, all at once."""
    with Nodes(tmp_path_factory.mktemp("cfg-runs")) as nodes:
        for case in BAD_CONFIGS:
            tmp = tmp_path_factory.mktemp(f"cfg-{case}")
            path = _bad_config(tmp, case)
            nodes.spawn(
                case,
                "adp_service.cli",
                "--config",
                str(path),
                "--duration",
                "5",
                "--run-dir",
                str(tmp / "run"),
                split=True,
                cwd=tmp,
            )
        out = {}
        for case in BAD_CONFIGS:
            rc = nodes.procs[case].wait(timeout=90)
            out[case] = (rc, nodes.output(case, "stdout"), nodes.output(case))
    return out


@pytest.mark.parametrize("case", list(BAD_CONFIGS))
def test_malformed_config_is_one_line_on_stderr_and_exit_2(bad_config_runs, case):
    rc, so, se = bad_config_runs[case]
    lines = [ln for ln in se.splitlines() if ln.strip()]
    report("bad_config", case=case, rc=rc, stderr=lines)
    assert rc == 2, (rc, se[-2000:])
    assert len(lines) == 1 and lines[0].startswith("adp-service: error: "), se
    assert BAD_CONFIGS[case][2] in lines[0], lines[0]
