"""Every key expression of the system, defined once.

The modem keys map 1:1 to modem messages (see ``docs/keys.md``): the real serial modem drivers and
the acoustic channel emulator publish and consume exactly these, so nothing above the drivers can
tell hardware from simulation. Nobody else formats a key string.

Nodes are ``floater`` or ``agent<N>`` (``agent1``, ``agent2`` ...).
"""

from __future__ import annotations

import functools
import re
from collections.abc import Collection
from dataclasses import dataclass

ROOT = "hsurf"
FLOATER = "floater"
EMULATOR = "emulator"  # a process with a liveliness token (``alive/emulator``) but no node keys
_AGENT_RE = re.compile(r"^agent([1-9][0-9]{0,2})$")
_FLEET_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

# Modem message types, as they appear in the key (``modem/<node>/<direction>/<kind>``).
MODEM_TX_KINDS = ("ping", "unicast", "broadcast", "reply", "poll")
MODEM_RX_KINDS = ("range", "ping", "unicast", "broadcast")


class KeyError_(ValueError):
    """A node name, fleet name or key that is not part of the key space."""


def agent_node(agent_id: int) -> str:
    if not 1 <= agent_id <= 999:
        raise KeyError_(f"agent id {agent_id!r} out of range: allowed 1..999")
    return f"agent{agent_id}"


def agent_id_of(node: str) -> int:
    """``agent3`` -> 3; raises for ``floater`` or anything else."""
    m = _AGENT_RE.match(node)
    if not m:
        raise KeyError_(f"node {node!r} is not an agent: expected agent<N> with N in 1..999")
    return int(m.group(1))


def check_node(node: str) -> str:
    if node == FLOATER or _AGENT_RE.match(node):
        return node
    raise KeyError_(f"node {node!r} invalid: expected 'floater' or 'agent<N>'")


def check_fleet(fleet: str) -> str:
    if not _FLEET_RE.match(fleet):
        raise KeyError_(f"fleet {fleet!r} invalid: 1-64 characters from A-Z a-z 0-9 _ -")
    return fleet


@dataclass(frozen=True, slots=True)
class Keys:
    """Key builder for one fleet."""

    fleet: str

    def __post_init__(self) -> None:
        check_fleet(self.fleet)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.fleet}"

    # -- modem (1:1 with modem messages) -------------------------------------------------------
    def modem_tx(self, node: str, kind: str) -> str:
        if kind not in MODEM_TX_KINDS:
            raise KeyError_(f"modem tx kind {kind!r} unknown: allowed {MODEM_TX_KINDS}")
        return f"{self.prefix}/modem/{check_node(node)}/tx/{kind}"

    def modem_rx(self, node: str, kind: str) -> str:
        if kind not in MODEM_RX_KINDS:
            raise KeyError_(f"modem rx kind {kind!r} unknown: allowed {MODEM_RX_KINDS}")
        return f"{self.prefix}/modem/{check_node(node)}/rx/{kind}"

    def modem_status(self, node: str) -> str:
        return f"{self.prefix}/modem/{check_node(node)}/status"

    def modem_tx_all(self) -> str:
        """Every modem request of every node (what the emulator serves)."""
        return f"{self.prefix}/modem/*/tx/*"

    def modem_all(self, node: str = "*") -> str:
        return f"{self.prefix}/modem/{node if node == '*' else check_node(node)}/**"

    # -- vehicle link (host <-> ESP32 low-level controller) ------------------------------------
    def vehicle_cmd(self, node: str) -> str:
        return f"{self.prefix}/vehicle/{check_node(node)}/cmd"

    def vehicle_state(self, node: str) -> str:
        return f"{self.prefix}/vehicle/{check_node(node)}/state"

    def vehicle_cmd_all(self) -> str:
        return f"{self.prefix}/vehicle/*/cmd"

    # -- simulation ground truth (never readable by agents) ------------------------------------
    def sim_truth(self, node: str) -> str:
        return f"{self.prefix}/sim/truth/{check_node(node)}"

    def sim_truth_all(self) -> str:
        return f"{self.prefix}/sim/truth/*"

    def sim_fault(self) -> str:
        """Run-time fault injection into the emulator (acoustic_channel_emulator/faults.py)."""
        return f"{self.prefix}/sim/fault"

    # -- telemetry and operator ----------------------------------------------------------------
    def agent_telemetry(self, node: str) -> str:
        return f"{self.prefix}/telemetry/{check_node(node)}/controller"

    def floater_schedule(self) -> str:
        return f"{self.prefix}/telemetry/floater/schedule"

    def floater_gps(self) -> str:
        """The Floater's GPS position in local x/y around the datum (``GpsFix``)."""
        return f"{self.prefix}/telemetry/floater/gps"

    def telemetry_all(self) -> str:
        return f"{self.prefix}/telemetry/**"

    def operator_command(self) -> str:
        return f"{self.prefix}/operator/command"

    def operator_ack(self) -> str:
        """The Floater's answer to operator commands: accepted/refused, then per-agent state."""
        return f"{self.prefix}/operator/ack"

    def floater_mission(self) -> str:
        """What the Floater last told the swarm to do (behaviour, boundary), for operators."""
        return f"{self.prefix}/telemetry/floater/mission"

    def fleet_all(self) -> str:
        """Every key of this fleet (what a recorder or a dashboard listens to)."""
        return f"{self.prefix}/**"

    def alive(self, node: str) -> str:
        return f"{self.prefix}/alive/{node}"

    # -- views for Foxglove (written by the recorder to MCAP and its live servers, not the bus) --
    def foxglove_map(self, node: str) -> str:
        """A node's ``foxglove.LocationFix`` for Foxglove's map panel."""
        return f"{self.prefix}/foxglove/map/{check_node(node)}"

    def foxglove_scene(self) -> str:
        """The ``foxglove.SceneUpdate`` (boundary, range rings, vehicles) for the 3D panel."""
        return f"{self.prefix}/foxglove/scene"

    # -- lockstep virtual time across processes (common/lockstep.py, docs/distributed.md) -----
    def clock_grant(self, node: str) -> str:
        """The time master's grant to ``node``: it may run up to ``t`` (``ClockGrant``)."""
        return f"{self.prefix}/clock/{check_node(node)}/grant"

    def clock_report(self, node: str) -> str:
        """A node's ``ClockReport`` to the time master: idle, next timer, message counts."""
        return f"{self.prefix}/clock/{check_node(node)}/report"

    def clock_progress(self) -> str:
        """Simulated time for observers (recorders, progress bars), and the end of the run."""
        return f"{self.prefix}/clock/progress"

    def clock_all(self) -> str:
        return f"{self.prefix}/clock/**"

    def lockstep_inbox(self, node: str | None) -> str:
        """The one subscription through which a lockstep process hears what the barrier orders:
        for a node, everything addressed to it (modem events and status, vehicle state, its
        grants); for the emulator (``None``), every other process's keys (modem requests,
        vehicle commands, clock reports). One subscriber, because Zenoh keeps the order of one
        session's samples per subscriber, not across subscribers."""
        if node is None:
            return f"{self.prefix}/*/*/**"
        return f"{self.prefix}/*/{check_node(node)}/**"

    # -- the one check of every received key (defence in depth behind the router's ACL) -------
    def expect(self, key: str, section: str | None = None, *,
               nodes: Collection[str] | None = None,
               allowed: Collection[str] | None = None) -> KeyParts:
        """Check a key a service received before acting on it; raise :class:`KeyRejected`.

        The key must be concrete (:func:`is_concrete`: Zenoh hands a subscriber the key the
        publisher wrote, wildcards included), of this fleet, under ``section`` if given, of one
        of ``nodes`` if given (any valid node name otherwise), and one of the ``allowed`` keys
        if given. Services count a rejection on their error counters (``bad_key``) and ignore
        the sample."""
        return _expect(self, key, section, nodes, allowed)

    def refusal(self, key: str, allowed: Collection[str]) -> KeyRejected:
        """Why a service that takes only the ``allowed`` keys refuses ``key`` (for its error
        counter): the first failed check of :meth:`expect`."""
        try:
            self.expect(key, allowed=allowed)
        except KeyRejected as e:
            return e
        return KeyRejected(key, "unexpected", "not handled here")


# Barrier keys: ``hsurf/<fleet>/(modem|vehicle)/<node>/...``. ``True``: from <node> to the
# emulator (modem tx, vehicle cmd); ``False``: from the emulator to <node> (modem rx and status,
# vehicle state).
_TO_EMULATOR = {("modem", "tx"): True, ("modem", "rx"): False, ("modem", "status"): False,
                ("vehicle", "cmd"): True, ("vehicle", "state"): False}


def lockstep_route(key: str) -> tuple[str, bool] | None:
    """``(node, towards_emulator)`` of a key the lockstep barrier counts, else ``None``."""
    parts = key.split("/", 5)
    if len(parts) < 5 or parts[0] != ROOT or not is_concrete(key):
        return None  # a wildcard key is nobody's barrier sample (see Keys.expect)
    d = _TO_EMULATOR.get((parts[2], parts[4]))
    if d is None:
        return None
    return parts[3], d


class KeyRejected(KeyError_):
    """A received key a service must not act on; ``reason`` says why (for error counters).

    Reasons: ``wildcard`` (a ``*``, ``**``, ``$*`` or other non-concrete chunk: Zenoh delivers a
    put on ``hsurf/*/vehicle/agent1/cmd`` to the subscriber of ``hsurf/f/vehicle/agent1/cmd``
    with that key), ``fleet`` (another fleet's), ``node`` (not the node expected), ``unexpected``
    (concrete and of this fleet, but not a key this service takes), ``malformed``.
    """

    def __init__(self, key: str, reason: str, detail: str = "") -> None:
        self.key, self.reason = key, reason
        super().__init__(f"key {key!r} refused ({reason}){': ' + detail if detail else ''}")


_RESERVED = frozenset("*$?#@")


def is_concrete(key: str) -> bool:
    """True when ``key`` names exactly one key: non-empty chunks with no wildcard (``*``,
    ``**``, ``$*``), no reserved character (``?`` ``#``) and no verbatim ``@`` chunk."""
    if not key or key.startswith("/") or key.endswith("/") or "//" in key:
        return False
    return _RESERVED.isdisjoint(key)


@dataclass(frozen=True, slots=True)
class KeyParts:
    """A received key that passed :meth:`Keys.expect`: ``hsurf/<fleet>/<section>/<node>/<rest>``
    (``node`` is None for sections without one, e.g. ``operator``)."""

    key: str
    section: str
    node: str | None
    rest: tuple[str, ...]


def _expect(keys: Keys, key: object, section: str | None = None,
            nodes: Collection[str] | None = None,
            allowed: Collection[str] | None = None) -> KeyParts:
    if not isinstance(key, str) or not is_concrete(key):
        raise KeyRejected(str(key), "wildcard", "not a concrete key")
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise KeyRejected(key, "malformed", f"not under {ROOT}/<fleet>/")
    if parts[1] != keys.fleet:
        raise KeyRejected(key, "fleet", f"fleet {parts[1]!r}, this is {keys.fleet!r}")
    if allowed is not None and key not in allowed:
        raise KeyRejected(key, "unexpected", "not a key this service takes")
    if section is not None and parts[2] != section:
        raise KeyRejected(key, "unexpected", f"not under {section}/")
    node: str | None = None
    if parts[2] in _NODE_SECTIONS:
        if len(parts) < 4:
            raise KeyRejected(key, "malformed", f"{parts[2]}/ key without a node")
        node = parts[3] if parts[2] != "sim" else (parts[4] if len(parts) > 4 else None)
        if node is not None and not (parts[2] == "alive" and node == EMULATOR):
            try:
                check_node(node)
            except KeyError_ as e:
                raise KeyRejected(key, "node", str(e)) from None
        if nodes is not None and node not in nodes:
            raise KeyRejected(key, "node", f"node {node!r} is not one of this service's")
    rest = tuple(parts[4:] if parts[2] in _NODE_SECTIONS and parts[2] != "sim" else parts[3:])
    return KeyParts(key, parts[2], node, rest)


# Sections whose 4th chunk is a node name (``sim/truth/<node>``: the 5th).
_NODE_SECTIONS = frozenset(("modem", "vehicle", "telemetry", "alive", "sim"))


@functools.lru_cache(maxsize=4096)
def parse_modem_key(key: str, fleet: str) -> tuple[str, str, str]:
    """``hsurf/<fleet>/modem/<node>/<tx|rx>/<kind>`` -> (node, direction, kind), through
    :meth:`Keys.expect` (concrete, this fleet); raises :class:`KeyRejected`. A pure function of
    its arguments, cached: a service parses the same few keys on every sample (a refused key
    raises every time, nothing is cached for it)."""
    p = Keys(fleet).expect(key, "modem")
    if len(p.rest) != 2 or p.rest[0] not in ("tx", "rx"):
        raise KeyRejected(key, "unexpected", "not a modem tx/rx key")
    direction, kind = p.rest
    kinds = MODEM_TX_KINDS if direction == "tx" else MODEM_RX_KINDS
    if kind not in kinds:
        raise KeyRejected(key, "unexpected", f"unknown modem {direction} kind {kind!r}")
    assert p.node is not None
    return p.node, direction, kind


@functools.lru_cache(maxsize=4096)
def parse_node_key(key: str, section: str, fleet: str) -> str:
    """Node of ``hsurf/<fleet>/<section>/<node>/...`` (e.g. section ``vehicle``), through
    :meth:`Keys.expect`; raises :class:`KeyRejected`. Cached, as :func:`parse_modem_key`."""
    p = Keys(fleet).expect(key, section)
    if p.node is None:
        raise KeyRejected(key, "malformed", f"no node in a {section}/ key")
    return p.node
