"""Who may connect to the router and what each user may do: one role -> key table, default deny.

Every user authenticates with a user name and password (``transport/auth/usrpwd``); the
router's access control (:func:`access_control`) denies everything (``default_permission``
``deny``) but what :func:`grant` lists for the user's role, built from :class:`common.keys.Keys`
only. Zenoh applies a rule to a request only when the rule's key expression *includes* the
requested one (eclipse-zenoh/roadmap, "Access Control Rules"), so an allow-list of concrete keys
also refuses every wildcard form (``hsurf/*/...``, ``hsurf/**``, ``$*``) of the same keys, and a
verbatim ``@`` chunk matches no rule at all. Denied messages are dropped without a word.

=========  ====================================================================================
role       may (``<me>``: the user's own node; every key under ``hsurf/<fleet>/``)
=========  ====================================================================================
floater    put ``modem/floater/tx/{ping,broadcast}``, ``telemetry/floater/{schedule,mission}``,
           ``operator/ack``, ``clock/floater/report``; receive ``modem/floater/rx/*``,
           ``modem/floater/status``, ``operator/command``, ``clock/floater/grant``; token
           ``alive/floater``; see the token ``alive/emulator``. With its drivers (the real
           Floater, ``--hil``) also put ``modem/floater/rx/*``, ``modem/floater/status``,
           ``telemetry/floater/gps`` and receive ``modem/floater/tx/*``
agent      put ``modem/<me>/tx/reply``, ``vehicle/<me>/cmd``, ``telemetry/<me>/controller``,
           ``clock/<me>/report``; receive ``modem/<me>/rx/*``, ``modem/<me>/status``,
           ``vehicle/<me>/state``, ``clock/<me>/grant``; token ``alive/<me>``; see the token
           ``alive/emulator``. With its drivers also put ``modem/<me>/rx/*``,
           ``modem/<me>/status``, ``vehicle/<me>/state`` and receive ``modem/<me>/tx/*``,
           ``vehicle/<me>/cmd``
emulator   (simulation only) put every node's ``modem/<n>/rx/*``, ``modem/<n>/status`` and
           ``clock/<n>/grant``, every agent's ``vehicle/<n>/state``, ``sim/truth/<n>``,
           ``telemetry/floater/gps``, ``clock/progress``; receive ``modem/*/tx/*``,
           ``vehicle/*/cmd``, ``sim/fault``, ``clock/<n>/report``; token ``alive/emulator``; see
           the tokens ``alive/*``. Under ``--hil`` (the nodes run their drivers) only put
           ``sim/truth/<n>``
operator   put ``operator/command``; watch
viewer     watch
observer   watch
recorder   watch
faults     put ``sim/fault`` (run-time fault injection by a test or a developer); watch
=========  ====================================================================================

A node receives every modem event and status addressed to it, not only those its services
read: the lockstep barrier (``common/lockstep.py``) counts each one. With its drivers a node has
no lockstep keys (``clock/**``, the inbox ``hsurf/<fleet>/*/<me>/**``, ``alive/emulator``).

*watch*: receive every key of the fleet (``hsurf/<fleet>/**``, the ground truth included) and
see every liveliness token (``alive/**``); put, delete, token, query, reply and queryable
nothing. Nobody may delete, query, reply or declare a queryable (the system uses none), watch
another fleet or anything outside ``hsurf/<fleet>/``; no credentials or a wrong password: no
connection at all. Agents never receive ``sim/**`` (the ground truth) nor another agent's keys.

:func:`write_access` writes, in one folder: ``credentials.txt`` (the router's user:password
dictionary), ``router.json`` (the router's Zenoh settings: listen endpoints, TLS certificate and
key, the dictionary and the access control; for ``hsurf router --zenoh-config``) and one
``<user>.json`` per user (its user name, password and the CA certificate that the router's
certificate must chain to; for ``--zenoh-config`` of ``hsurf monitor``, ``record``, the nodes).
:func:`write_credentials` does the same for ``hsurf sim`` (plain TCP on loopback). Every file
is readable by its owner only. :func:`make_certificates` makes a private CA and the router's
certificate with ``openssl`` (see ``docs/operators.md`` for doing it by hand).
"""

from __future__ import annotations

import dataclasses
import json
import secrets
import subprocess
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.files import private_dir, write_private
from common.keys import (
    EMULATOR,
    FLOATER,
    MODEM_RX_KINDS,
    MODEM_TX_KINDS,
    Keys,
    agent_id_of,
    check_node,
)

ROLE_FIELD = "hsurf/role"  # a credential file's role, for the dashboard (not a Zenoh setting)
ROLES = ("floater", "agent", "emulator", "operator", "viewer", "observer", "recorder", "faults")
WATCH_ROLES = ("operator", "viewer", "observer", "recorder", "faults")
# The users hsurf sim writes beside one per process: the launcher's recorder, an independent
# watching client, a dashboard operator and viewer, and the privileged fault injector.
SIM_USERS = {"recorder": "recorder", "observer": "observer", "operator": "operator",
             "viewer": "viewer", "faults": "faults"}
# Every message kind Zenoh 1.x's access control knows (an unknown one is refused at start-up).
MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


@dataclass(frozen=True)
class Grant:
    """What one user may do, as key expressions; everything else is denied.

    ``put``: publish (concrete keys only, so no wildcard form of them passes); ``receive``:
    declare a subscriber on and be sent samples of (the expressions the services subscribe to);
    ``token``: hold a liveliness token; ``watch_alive``: see liveliness tokens (subscriber with
    history, liveliness query)."""

    put: tuple[str, ...] = ()
    receive: tuple[str, ...] = ()
    token: tuple[str, ...] = ()
    watch_alive: tuple[str, ...] = ()
    subscriptions: tuple[str, ...] = ()  # whose subscriber declarations it is told of
    # Wider expressions it may declare a subscriber on, beside ``receive`` (the lockstep inbox,
    # hsurf/<fleet>/*/<node>/**): it is still sent only the ``receive`` keys.
    declare: tuple[str, ...] = ()


def grant(keys: Keys, role: str, node: str | None = None, *, nodes: Sequence[str] = (),
          drivers: bool = False) -> Grant:
    """The role table (module doc): what ``role`` needs, for ``node`` (floater, agent).

    ``nodes``: every node of the swarm (the emulator puts for each); ``drivers``: the nodes run
    their own modem, vehicle and GPS drivers (the real vehicles, ``hsurf sim --hil``) rather
    than the emulator standing in for them."""
    if role not in ROLES:
        raise ValueError(f"role {role!r} unknown: allowed {', '.join(ROLES)}")
    if role in WATCH_ROLES:
        return Grant(put=(keys.operator_command(),) if role == "operator" else
                     (keys.sim_fault(),) if role == "faults" else (),
                     receive=(keys.fleet_all(),), watch_alive=(keys.alive("**"),))
    if role == "emulator":
        agents = [n for n in nodes if n != FLOATER]
        truth = tuple(keys.sim_truth(n) for n in nodes)
        if drivers:  # the devices on ptys stand in for the water; the drivers publish
            return Grant(put=truth, token=(keys.alive(EMULATOR),))
        # The time master of lockstep runs: grants to every node, reports from every node.
        return Grant(
            put=(*(keys.modem_rx(n, k) for n in nodes for k in MODEM_RX_KINDS),
                 *(keys.modem_status(n) for n in nodes),
                 *(keys.vehicle_state(n) for n in agents), *truth, keys.floater_gps(),
                 *(keys.clock_grant(n) for n in nodes), keys.clock_progress()),
            receive=(keys.modem_tx_all(), keys.vehicle_cmd_all(), keys.sim_fault(),
                     *(keys.clock_report(n) for n in nodes)),
            token=(keys.alive(EMULATOR),), watch_alive=(keys.alive("*"),),
            declare=(keys.lockstep_inbox(None),))
    if node is None:
        raise ValueError(f"role {role!r} needs its node")
    check_node(node)
    # Everything the world addresses to this node: the lockstep barrier counts every modem
    # event and status the emulator sends it, so it must receive all of them (its own only);
    # with its own drivers they come from its own process.
    world = (*(keys.modem_rx(node, k) for k in MODEM_RX_KINDS), keys.modem_status(node))
    # Lockstep (common/lockstep.py), simulation only (hardware and --hil run on the wall or
    # scaled clock): its grants in, its reports out, its inbox, the time master's token.
    clock_in: tuple[str, ...] = () if drivers else (keys.clock_grant(node),)
    clock_out: tuple[str, ...] = () if drivers else (keys.clock_report(node),)
    master: tuple[str, ...] = () if drivers else (keys.alive(EMULATOR),)
    inbox: tuple[str, ...] = () if drivers else (keys.lockstep_inbox(node),)
    driver_put: tuple[str, ...] = ()
    driver_receive: tuple[str, ...] = ()
    if drivers:
        driver_put = (*(keys.modem_rx(node, k) for k in MODEM_RX_KINDS), keys.modem_status(node))
        driver_receive = tuple(keys.modem_tx(node, k) for k in MODEM_TX_KINDS)
    if role == "floater":
        if node != FLOATER:
            raise ValueError(f"role floater is the node {FLOATER!r}, not {node!r}")
        return Grant(
            put=(keys.modem_tx(node, "ping"), keys.modem_tx(node, "broadcast"),
                 keys.modem_tx(node, "poll"),
                 keys.floater_schedule(), keys.floater_mission(), keys.operator_ack(),
                 *clock_out, *driver_put, *((keys.floater_gps(),) if drivers else ())),
            receive=(*world, keys.operator_command(), *clock_in, *driver_receive),
            token=(keys.alive(node),), watch_alive=master, declare=inbox)
    agent_id_of(node)  # role agent: an agent<N> node
    return Grant(
        put=(keys.modem_tx(node, "reply"), keys.vehicle_cmd(node), keys.agent_telemetry(node),
             *clock_out, *driver_put, *((keys.vehicle_state(node),) if drivers else ())),
        receive=(*world, keys.vehicle_state(node), *clock_in, *driver_receive,
                 *((keys.vehicle_cmd(node),) if drivers else ())),
        token=(keys.alive(node),), watch_alive=master, declare=inbox)


def _with_interest(keys: Keys, g: Grant) -> Grant:
    return dataclasses.replace(g, subscriptions=(keys.fleet_all(),)) if g.put else g


def _rules(user: str, g: Grant) -> list[dict[str, Any]]:
    """The Zenoh rules of one grant: ingress is what the user sends, egress what it is sent."""
    out = []
    for suffix, messages, flow, exprs in (
            ("put", ["put"], "ingress", g.put),
            # A declared publisher sends only once it knows of a matching subscriber (write-side
            # filtering): the router must pass it the subscriptions that cover its keys, and
            # those are expressions (``sim/truth/*``, ``hsurf/<fleet>/**``). Declarations only:
            # the user learns what the fleet subscribes to, receives no data.
            ("put-interest", ["declare_subscriber"], "egress", g.subscriptions),
            ("subscribe", ["declare_subscriber"], "ingress", (*g.receive, *g.declare)),
            ("receive", ["put"], "egress", g.receive),
            ("token", ["liveliness_token"], "ingress", g.token),
            ("watch-alive", ["declare_liveliness_subscriber", "liveliness_query"], "ingress",
             g.watch_alive),
            ("see-alive", ["liveliness_token", "reply"], "egress", g.watch_alive)):
        if exprs:
            out.append({"id": f"{user}/{suffix}", "permission": "allow", "messages": messages,
                        "flows": [flow], "key_exprs": sorted(set(exprs))})
    return out


def access_control(fleet: str, users: Mapping[str, str], *, drivers: bool = False
                   ) -> dict[str, Any]:
    """Zenoh ``access_control`` for ``users`` (user name -> role, :data:`ROLES`), default deny.

    Users of role ``floater`` and ``agent`` are named after their node (``floater``,
    ``agent<N>``): their rules are that node's keys. ``drivers`` as in :func:`grant`."""
    keys = Keys(fleet)
    nodes = [u for u, r in users.items() if r in ("floater", "agent")]
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for user, role in users.items():
        own = user if role in ("floater", "agent") else None
        r = _rules(user, _with_interest(keys, grant(keys, role, own, nodes=nodes,
                                                    drivers=drivers)))
        if not r:
            continue
        rules += r
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "rules": [x["id"] for x in r], "subjects": [user]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


@dataclass(frozen=True)
class TlsFiles:
    ca_cert: Path  # the CA every client trusts
    cert: Path  # the router's certificate (signed by the CA, names the Floater's address)
    key: Path  # the router's private key


def make_certificates(out: Path, hosts: list[str], *, days: int = 825) -> TlsFiles:
    """A private CA and a router certificate for ``hosts`` (IP addresses or DNS names), by
    ``openssl``; keys are EC P-256, readable by their owner only."""
    out.mkdir(parents=True, exist_ok=True)
    ca_key, ca_cert = out / "ca.key", out / "ca.crt"
    key, csr, cert = out / "router.key", out / "router.csr", out / "router.crt"
    san = ",".join(("IP:" if _is_ip(h) else "DNS:") + h for h in hosts)

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)

    run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
        "-keyout", str(ca_key), "-out", str(ca_cert), "-days", str(days),
        "-subj", "/CN=H-SURF Floater CA")
    run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
        "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={hosts[0]}")
    ext = out / "router.ext"
    ext.write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\n"
                   "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")
    run("x509", "-req", "-in", str(csr), "-CA", str(ca_cert), "-CAkey", str(ca_key),
        "-CAcreateserial", "-out", str(cert), "-days", str(days), "-extfile", str(ext))
    for f in (ca_key, key):
        f.chmod(0o600)
    csr.unlink()
    ext.unlink()
    return TlsFiles(ca_cert, cert, key)


def _is_ip(h: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(h.strip("[]"))
        return True
    except ValueError:
        return False


def node_role(node: str) -> str:
    """The role of a process of ``hsurf sim`` named after its node (or ``emulator``)."""
    return "emulator" if node == "emulator" else "floater" if node == FLOATER else "agent"


def write_access(out: Path, fleet: str, users: Mapping[str, str], *, listen: list[str],
                 tls: TlsFiles | None = None, passwords: Mapping[str, str] | None = None,
                 drivers: bool = True) -> dict[str, Path]:
    """The router's and every user's Zenoh settings (see the module doc).

    ``users`` maps user names to roles (:data:`ROLES`); users of role ``floater`` and
    ``agent`` must be named after their node. ``passwords`` defaults to a random one per user.
    ``drivers``: the nodes run their own drivers (the real Floater and vehicles; False for a
    simulation whose emulator stands in for them). Returns ``{"router": router.json,
    user: <user>.json ...}``."""
    bad = {u: r for u, r in users.items() if r not in ROLES}
    if bad:
        raise ValueError(f"unknown role(s) {bad}: allowed {', '.join(ROLES)}")
    for u, r in users.items():
        if not u or ":" in u or any(c.isspace() for c in u):
            raise ValueError(f"user name {u!r}: no spaces or ':'")
        if r in ("floater", "agent") and node_role(u) != r:
            raise ValueError(f"user {u!r} of role {r}: must be named after its node "
                             f"({'floater' if r == 'floater' else 'agent<N>'})")
    acl = access_control(fleet, users, drivers=drivers)  # raises on a bad node name
    private_dir(out)
    pw = {u: (passwords or {}).get(u) or secrets.token_urlsafe(16) for u in users}
    dictionary = write_private(out / "credentials.txt", "".join(f"{u}:{pw[u]}\n" for u in users))
    router: dict[str, object] = {
        "transport/auth/usrpwd/dictionary_file": str(dictionary.resolve()),
        "access_control": acl,
    }
    if listen:
        router["listen/endpoints"] = listen
    if tls is not None:
        router["transport/link/tls/listen_certificate"] = str(Path(tls.cert).resolve())
        router["transport/link/tls/listen_private_key"] = str(Path(tls.key).resolve())
    files = {"router": write_private(out / "router.json", json.dumps(router, indent=1) + "\n")}
    for u in users:
        d: dict[str, object] = {"transport/auth/usrpwd/user": u,
                                "transport/auth/usrpwd/password": pw[u],
                                ROLE_FIELD: users[u]}  # what hsurf monitor's page offers
        if tls is not None:
            d["transport/link/tls/root_ca_certificate"] = str(Path(tls.ca_cert).resolve())
        files[u] = write_private(out / f"{u}.json", json.dumps(d, indent=1) + "\n")
    return files


def sim_users(nodes: Sequence[str]) -> dict[str, str]:
    """The users of a simulation: one per process (named after it) and :data:`SIM_USERS`."""
    return {**{n: node_role(n) for n in nodes}, **SIM_USERS}


def write_credentials(zdir: Path, fleet: str, nodes: list[str], *, drivers: bool = False
                      ) -> dict[str, Path]:
    """``hsurf sim``'s users: one random password per process (``emulator``, ``floater``,
    ``agent<N>``) and for :data:`SIM_USERS` (``recorder`` for the launcher, ``observer`` for an
    independent watching client, ``operator`` and ``viewer`` for dashboards, ``faults`` to
    inject faults at run time); the router's file carries the dictionary and the access control
    (:func:`access_control`; ``drivers`` under ``--hil``). Returns every user's config file and
    ``router``."""
    return write_access(zdir, fleet, sim_users(nodes), listen=[], drivers=drivers)
