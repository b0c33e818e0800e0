"""Every role x every key family x concrete and wildcard forms x every operation, against a real
Zenoh router running the generated access control (``hsurf sim``'s ``router.json``).

The judge is the router's own session: Zenoh applies access control on the faces towards remote
sessions, never to the router's local subscribers, queryables and liveliness subscribers, so
they see whatever a client managed to get past the rules, under the key it wrote. A denied
message is dropped silently, so the test looks at what ARRIVES. Nothing here sleeps: a client's
ingress batch is complete at the router once the router sees that client's transport close (the
router processes a link's messages in order, its close last), and an egress batch once the
client receives a final sentinel the router sent after it.

What each role needs (``NEEDS_*``) is written out here by hand from what the services do, not
derived from :mod:`hsurf.access`: the table under test must give exactly that.
"""

from __future__ import annotations

import contextlib
import json
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from common.keys import FLOATER, MODEM_RX_KINDS, MODEM_TX_KINDS, Keys
from hsurf.access import write_access, write_credentials
from hsurf.launcher import free_tcp_port

F, OTHER = "f", "g"
K, KG = Keys(F), Keys(OTHER)
AGENTS = ["agent1", "agent2"]
NODES = [FLOATER, *AGENTS]
PROCESSES = ["emulator", *NODES]
WATCHERS = ["operator", "viewer", "observer", "recorder", "faults"]
USERS = [*PROCESSES, *WATCHERS]
WAIT_S = 30.0  # generous: only ever reached when something is broken
BLOCK = zenoh.CongestionControl.BLOCK


def families(k: Keys) -> list[str]:
    """One concrete key of every family, for every node: modem tx/rx/status, vehicle cmd/state,
    sim truth and fault, telemetry, operator command/ack, lockstep clock grant/report/progress."""
    return [*(k.modem_tx(n, x) for n in NODES for x in MODEM_TX_KINDS),
            *(k.modem_rx(n, x) for n in NODES for x in MODEM_RX_KINDS),
            *(k.modem_status(n) for n in NODES),
            *(k.vehicle_cmd(a) for a in AGENTS), *(k.vehicle_state(a) for a in AGENTS),
            *(k.sim_truth(n) for n in NODES), k.sim_fault(),
            *(k.agent_telemetry(a) for a in AGENTS), k.floater_schedule(), k.floater_mission(),
            k.floater_gps(), k.operator_command(), k.operator_ack(),
            *(k.clock_grant(n) for n in NODES), *(k.clock_report(n) for n in NODES),
            k.clock_progress()]


CONCRETE = families(K)


def wildcard_forms(key: str) -> list[str]:
    """What an attacker writes instead of ``key``: ``*`` in the fleet chunk, in the node chunk
    and in the last chunk, ``$*`` in the fleet and the node chunk, ``**`` after the section."""
    c = key.split("/")
    forms = {"/".join([c[0], "*", *c[2:]]), "/".join([c[0], c[1] + "$*", *c[2:]]),
             "/".join([*c[:-1], "*"]), "/".join([*c[:3], "**"])}
    if len(c) > 4:
        forms |= {"/".join([*c[:3], "*", *c[4:]]), "/".join([*c[:3], c[3][:2] + "$*", *c[4:]])}
    return sorted(forms - {key})


FORMS = sorted({*CONCRETE, *(w for k in CONCRETE for w in wildcard_forms(k)),
                "**", "hsurf/**", f"hsurf/{F}/**", "hsurf/*/**", *families(KG)})
ALIVE_FORMS = sorted({*(K.alive(p) for p in PROCESSES), K.alive("*"), K.alive("**"),
                      f"hsurf/*/alive/{FLOATER}", "hsurf/**", KG.alive(FLOATER),
                      K.alive("ag$*")})

# -- what each role needs (by hand, from the services) -------------------------------------------
NEEDS_PUT: dict[str, set[str]] = {
    FLOATER: {K.modem_tx(FLOATER, "ping"), K.modem_tx(FLOATER, "broadcast"),
              K.modem_tx(FLOATER, "poll"),
              K.floater_schedule(), K.floater_mission(), K.operator_ack(),
              K.clock_report(FLOATER)},
    **{a: {K.modem_tx(a, "reply"), K.vehicle_cmd(a), K.agent_telemetry(a), K.clock_report(a)}
       for a in AGENTS},
    "emulator": {*(K.modem_rx(n, x) for n in NODES for x in MODEM_RX_KINDS),
                 *(K.modem_status(n) for n in NODES), *(K.vehicle_state(a) for a in AGENTS),
                 *(K.sim_truth(n) for n in NODES), K.floater_gps(),
                 *(K.clock_grant(n) for n in NODES), K.clock_progress()},
    "operator": {K.operator_command()}, "faults": {K.sim_fault()},
    "viewer": set(), "observer": set(), "recorder": set(),
}
# What each process must receive: its services' subscriptions and, for a node, every modem event
# addressed to it (the lockstep barrier counts them) and its clock grants; a watcher: the fleet.
NEEDS_SUB: dict[str, list[str]] = {
    FLOATER: [K.modem_rx(FLOATER, "range"), K.modem_status(FLOATER), K.operator_command(),
              *(K.modem_rx(FLOATER, x) for x in MODEM_RX_KINDS), K.clock_grant(FLOATER)],
    **{a: [K.modem_rx(a, "broadcast"), K.vehicle_state(a), K.modem_status(a),
           *(K.modem_rx(a, x) for x in MODEM_RX_KINDS), K.clock_grant(a)] for a in AGENTS},
    "emulator": [K.modem_tx_all(), K.vehicle_cmd_all(), K.sim_fault(),
                 *(K.clock_report(n) for n in NODES)],
    **{w: [K.fleet_all()] for w in WATCHERS},
}
# Wider expressions a process may declare (its lockstep inbox): still only NEEDS_SUB arrives.
NEEDS_DECLARE: dict[str, list[str]] = {
    **{n: [K.lockstep_inbox(n)] for n in NODES}, "emulator": [K.lockstep_inbox(None)],
    **{w: [] for w in WATCHERS}}
# Whose liveliness tokens each sees: a node the time master's, the master every node's.
NEEDS_WATCH: dict[str, list[str]] = {
    **{n: [K.alive("emulator")] for n in NODES}, "emulator": [K.alive("*")],
    **{w: [K.alive("**")] for w in WATCHERS},
}
NEEDS_TOKEN = {p: {K.alive(p)} for p in PROCESSES}


def ke(s: str) -> zenoh.KeyExpr:
    return zenoh.KeyExpr(s)


def may_receive(user: str, sub_expr: str, key: str) -> bool:
    """Whether ``key`` may reach a subscriber on ``sub_expr`` of this role's session: only keys
    inside the role's subscriptions are ever sent to it. (The session hands a sample it got to
    every local subscriber it matches, so one on a refused expression may see some too.)"""
    return ke(sub_expr).intersects(ke(key)) and any(
        ke(e).includes(ke(key)) for e in NEEDS_SUB[user])


def declared(user: str, sub_expr: str) -> bool:
    """Whether the router accepts the role's subscriber on ``sub_expr`` (a rule includes it)."""
    return any(ke(n).includes(ke(sub_expr)) for n in [*NEEDS_SUB[user], *NEEDS_DECLARE[user]])


def want_tokens(user: str, alive_forms: list[str]) -> set[tuple[str, str]]:
    """The (liveliness subscription, token) pairs the role must see: this fleet's tokens it
    watches, on the forms the router accepts."""
    return {(e, k) for e in alive_forms for k in (K.alive("agent1"), K.alive("emulator"))
            if ke(e).intersects(ke(k)) and any(ke(n).includes(ke(k)) for n in NEEDS_WATCH[user])
            and any(ke(n).includes(ke(e)) for n in NEEDS_WATCH[user])}


def conf(d: dict[str, object]) -> zenoh.Config:
    c = zenoh.Config()
    for k, v in d.items():
        c.insert_json5(k, json.dumps(v))
    return c


@dataclass
class Judge:
    """The router and what its own session sees."""

    session: zenoh.Session
    endpoint: str
    files: dict[str, Path]
    lock: threading.Lock = field(default_factory=threading.Lock)
    samples: list[tuple[str, str, str]] = field(default_factory=list)  # (kind, key, payload)
    tokens: list[str] = field(default_factory=list)
    queries: list[str] = field(default_factory=list)
    closed: dict[str, threading.Event] = field(default_factory=dict)

    def client(self, user: str | None, password: str | None = None) -> zenoh.Session:
        d: dict[str, object] = {"mode": "client", "connect/endpoints": [self.endpoint],
                                "scouting/multicast/enabled": False}
        if user is not None:
            d |= {k: v for k, v in json.loads(self.files[user].read_text()).items()
                  if not k.startswith("hsurf/")}  # H-SURF's own fields (hsurf/role)
            if password is not None:
                d["transport/auth/usrpwd/password"] = password
        return zenoh.open(conf(d))

    def closed_event(self, zid: str) -> threading.Event:
        with self.lock:
            return self.closed.setdefault(zid, threading.Event())


@contextlib.contextmanager
def running_judge(files: dict[str, Path]) -> Iterator[Judge]:
    """A router in this process with ``files["router"]``'s settings, and its own observers."""
    port = free_tcp_port()
    rc = json.loads(files["router"].read_text())
    rc |= {"mode": "router", "listen/endpoints": [f"tcp/127.0.0.1:{port}"],
           "scouting/multicast/enabled": False, "scouting/delay": 0}
    router = zenoh.open(conf(rc))
    j = Judge(router, f"tcp/127.0.0.1:{port}", files)

    def on_sample(s: zenoh.Sample) -> None:
        with j.lock:
            j.samples.append((str(s.kind), str(s.key_expr), s.payload.to_bytes().decode()))

    def on_token(s: zenoh.Sample) -> None:
        if s.kind == zenoh.SampleKind.PUT:
            with j.lock:
                j.tokens.append(str(s.key_expr))

    def on_query(q: zenoh.Query) -> None:
        with j.lock:
            j.queries.append(str(q.key_expr))

    def on_transport(ev: object) -> None:
        if getattr(ev, "kind", None) == zenoh.SampleKind.DELETE:
            j.closed_event(str(ev.transport.zid)).set()  # type: ignore[attr-defined]

    held = [router.declare_subscriber("**", on_sample),
            router.liveliness().declare_subscriber("**", on_token),
            router.declare_queryable("**", on_query),
            router.info.declare_transport_events_listener(on_transport)]
    try:
        yield j
    finally:
        for h in held:
            h.undeclare()
        router.close()


@pytest.fixture(scope="module")
def judge(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Judge]:
    tmp = tmp_path_factory.mktemp("acl")
    with running_judge(write_credentials(tmp / "zenoh", F, PROCESSES)) as j:
        yield j


def attack(j: Judge, user: str, tokens_needed: set[str] | None = None) -> None:
    """Put, delete, query every form; hold a token on every alive form; close (the sentinel)."""
    s = j.client(user)
    zid = str(s.info.zid())
    done = j.closed_event(zid)
    tokens = []
    try:
        for k in FORMS:
            s.put(k, f"{user}", congestion_control=BLOCK)
            s.delete(k, congestion_control=BLOCK)
            s.get(k, handler=lambda _r: None)
        tokens = [s.liveliness().declare_token(k) for k in ALIVE_FORMS]
        # A token is seen by the judge only while it exists: wait for the ones that must pass.
        mine = NEEDS_TOKEN.get(user, set()) if tokens_needed is None else tokens_needed
        while mine and not mine <= set(j.tokens):
            assert not done.is_set()
            threading.Event().wait(0.01)  # poll the judge's record (a condition, not a delay)
    finally:
        for t in tokens:
            t.undeclare()
        s.close()
    assert done.wait(WAIT_S), f"{user}: the router never saw the session close"


def test_ingress_only_what_the_role_needs_passes(judge: Judge) -> None:
    for user in USERS:
        attack(judge, user)
    with judge.lock:
        samples, tokens, queries = list(judge.samples), list(judge.tokens), list(judge.queries)
    puts: dict[str, set[str]] = {u: set() for u in USERS}
    for kind, key, who in samples:
        assert kind == "SampleKind.PUT", f"a delete on {key} passed"
        if who in puts:  # (not the router's own puts of the other tests)
            puts[who].add(key)
    for user in USERS:
        assert puts[user] == NEEDS_PUT[user], (
            f"{user}: passed but not needed {sorted(puts[user] - NEEDS_PUT[user])}, "
            f"needed but dropped {sorted(NEEDS_PUT[user] - puts[user])}")
    assert sorted(tokens) == sorted(K.alive(p) for p in PROCESSES), tokens
    assert queries == [], f"queries that passed: {sorted(set(queries))[:10]}"


def test_strangers_cannot_connect(judge: Judge) -> None:
    with pytest.raises(zenoh.ZError):
        judge.client(None)  # no credentials
    for user in ("viewer", "agent1"):
        with pytest.raises(zenoh.ZError):
            judge.client(user, password="guess")
    with pytest.raises(zenoh.ZError):
        judge.client("viewer", password="")


@dataclass
class Egress:
    data: set[tuple[str, str]]  # (subscription, key) of every data sample that arrived
    tokens: set[tuple[str, str]]  # (liveliness subscription, token key)
    served: list[str]  # queries that reached the user's queryable
    replies: list[object]  # replies the router's query got
    alive_replies: set[tuple[str, str]]  # (liveliness query, token) the user's queries got


def egress_round(j: Judge, user: str, forms: list[str], alive_forms: list[str],
                 data_keys: list[str], must: set[tuple[str, str]] | None = None) -> Egress:
    """The user subscribes (data and liveliness) on ``forms`` and serves a queryable on the
    fleet; the router publishes ``data_keys``, holds tokens and queries; the user queries the
    tokens on ``alive_forms``. What arrived."""
    router = j.session
    sentinel = NEEDS_SUB[user][0].replace("**", "x").replace("*", FLOATER)
    assert "*" not in sentinel and ke(NEEDS_SUB[user][0]).includes(ke(sentinel))
    got: list[tuple[str, str, str]] = []  # (subscription, key, payload)
    seen_tokens: list[tuple[str, str]] = []
    served: list[str] = []
    start, end = threading.Event(), threading.Event()
    s = j.client(user)
    held: list[object] = []
    tokens: list[object] = []
    try:
        for expr in forms:
            def cb(smp: zenoh.Sample, expr: str = expr) -> None:
                got.append((expr, str(smp.key_expr), smp.payload.to_bytes().decode()))
            held.append(s.declare_subscriber(expr, cb))
        for expr in alive_forms:
            def lcb(smp: zenoh.Sample, expr: str = expr) -> None:
                seen_tokens.append((expr, str(smp.key_expr)))
            # With history: the tokens held when the subscription lands count too (it is an
            # interest, not ordered with the data subscriber's declaration).
            held.append(s.liveliness().declare_subscriber(expr, lcb, history=True))
        held.append(s.declare_queryable(K.fleet_all(), lambda q: (
            served.append(str(q.key_expr)), q.reply(q.key_expr, b"forged"))))

        def on_sentinel(smp: zenoh.Sample) -> None:
            (end if smp.payload.to_bytes() == b"end" else start).set()

        # Declared last: once it is known at the router, so is every declaration before it.
        held.append(s.declare_subscriber(sentinel, on_sentinel))
        for _ in range(int(WAIT_S / 0.05)):
            router.put(sentinel, b"start", congestion_control=BLOCK)
            if start.wait(0.05):  # a retry pacing: the put goes out again until one arrives
                break
        assert start.is_set(), f"{user}: its sentinel subscription never reached the router"
        got.clear()
        for k in data_keys:
            router.put(k, b"data", congestion_control=BLOCK)
        # A declaration takes effect at the router on its own time (seen here: one of 300
        # subscriptions a few ms after the sentinel's): what must arrive is put again until
        # it has (the upper bound below is checked on everything that ever arrived).
        for _ in range(int(WAIT_S / 0.05)):
            missing = {k for e, k in (must or set())} - {k for _, k, p in got if p == "data"}
            if not missing:
                break
            for k in sorted(missing):
                router.put(k, b"data", congestion_control=BLOCK)
            end.wait(0.05)  # retry pacing (nothing sets ``end`` yet)
        tokens = [router.liveliness().declare_token(k) for k in (
            K.alive("agent1"), K.alive("emulator"), KG.alive("agent1"))]
        replies = list(router.get(K.fleet_all()))  # ends at once when no queryable matches
        # Same priority as the data: one queue, so it leaves the router after all of it.
        router.put(sentinel, b"end", congestion_control=BLOCK)
        assert end.wait(WAIT_S), f"{user}: the end sentinel never arrived"
        # Tokens are declarations (another queue): wait for the ones the role must see.
        must = want_tokens(user, alive_forms)
        for _ in range(int(WAIT_S / 0.05)):
            if must <= set(seen_tokens):
                break
            end.clear()
            end.wait(0.05)  # polls the record; nothing sets it now
        assert must <= set(seen_tokens), (user, must - set(seen_tokens))
        # Liveliness queries (a refused one is answered at once, with nothing).
        alive_replies = {(e, str(x.ok.key_expr)) for e in alive_forms
                         for x in s.liveliness().get(e, timeout=WAIT_S) if x.ok}
    finally:
        for t in tokens:
            t.undeclare()  # type: ignore[attr-defined]
        for h in held:
            h.undeclare()  # type: ignore[attr-defined]
        s.close()
    return Egress({(e, k) for e, k, p in got if p == "data"}, set(seen_tokens), served, replies,
                  alive_replies)


ALL_KEYS = [*CONCRETE, *families(KG)]


@pytest.mark.parametrize("user", USERS)
def test_egress_only_what_the_role_needs_arrives(judge: Judge, user: str) -> None:
    """Every form at once: only what the role needs arrives; the rest is dropped at the
    router. (A sample that reaches the session goes to every local subscriber it matches.)"""
    may = {(e, k) for e in FORMS for k in ALL_KEYS if may_receive(user, e, k)}
    must = {(e, k) for e, k in may if declared(user, e)}
    r = egress_round(judge, user, FORMS, ALIVE_FORMS, ALL_KEYS, must)
    assert r.data <= may, f"{user}: arrived but not needed {sorted(r.data - may)[:8]}"
    assert must <= r.data, f"{user}: needed but dropped {sorted(must - r.data)[:8]}"
    # Liveliness: only the tokens of this fleet the role watches (all of them: egress_round).
    tok_may = {(e, k) for e in ALIVE_FORMS for k in (K.alive("agent1"), K.alive("emulator"))
               if ke(e).intersects(ke(k)) and any(ke(n).includes(ke(k))
                                                  for n in NEEDS_WATCH[user])}
    assert r.tokens <= tok_may, f"{user}: tokens not needed {r.tokens - tok_may}"
    # Liveliness queries on every form reveal no token the role does not watch. (What they do
    # return is not asserted: the session also answers from the tokens it already knows, and
    # the router's answers came late now and then.)
    assert r.alive_replies <= tok_may, (user, r.alive_replies - tok_may)
    # Nobody may serve queries: the router's query never reached the user's queryable.
    assert r.served == [] and not any(x.ok for x in r.replies), user  # type: ignore[attr-defined]


WIDE = sorted({"**", "hsurf/**", "hsurf/*/**", K.fleet_all(), K.modem_tx_all(),
               K.vehicle_cmd_all(), K.sim_truth_all(), K.lockstep_inbox("agent1"),
               K.lockstep_inbox(None)})


@pytest.mark.parametrize("user", USERS)
def test_a_wide_subscription_alone_is_refused_unless_the_role_declares_it(
        judge: Judge, user: str) -> None:
    """One wide subscription per session (so no other subscriber of the session lets a sample
    in): it gets the role's keys only if the role may declare it at all, and then only those
    keys."""
    for e in WIDE:
        sentinel = NEEDS_SUB[user][0].replace("**", "x").replace("*", FLOATER)
        keys = [k for k in ALL_KEYS if k != sentinel]
        want = {(e, k) for k in keys if declared(user, e) and may_receive(user, e, k)}
        r = egress_round(judge, user, [e], [], keys, want)
        assert r.data == want, (user, e, sorted(r.data ^ want)[:6])


def test_on_the_real_vehicles_a_node_also_publishes_its_own_drivers_keys(
        tmp_path: Path) -> None:
    """``hsurf access`` for the real Floater (the nodes run their modem, vehicle and GPS
    drivers, no emulator, no lockstep): each node may put its own drivers' keys, still only its
    own, and the watchers nothing."""
    users = {"floater": "floater", "agent1": "agent", "agent2": "agent", "alice": "operator",
             "deck": "viewer"}
    files = write_access(tmp_path / "access", F, users, listen=[])
    drivers = {FLOATER: {K.modem_status(FLOATER), K.floater_gps(),
                         *(K.modem_rx(FLOATER, x) for x in MODEM_RX_KINDS)},
               **{a: {K.modem_status(a), K.vehicle_state(a),
                      *(K.modem_rx(a, x) for x in MODEM_RX_KINDS)} for a in AGENTS}}
    needs = {u: (NEEDS_PUT[u] - {K.clock_report(u)}) | drivers[u] for u in NODES}
    needs |= {"alice": {K.operator_command()}, "deck": set()}
    with running_judge(files) as j:
        for user in users:
            attack(j, user, {K.alive(user)} if user in NODES else set())
        with j.lock:
            samples = list(j.samples)
    puts: dict[str, set[str]] = {u: set() for u in users}
    for kind, key, who in samples:
        assert kind == "SampleKind.PUT", f"a delete on {key} passed"
        puts[who].add(key)
    for user in users:
        assert puts[user] == needs[user], (user, sorted(puts[user] ^ needs[user]))
