"""Every key expression of the system, defined once.

The modem keys map 1:1 to modem messages (see ``docs/keys.md``): the real serial modem drivers and
the acoustic channel emulator publish and consume exactly these, so nothing above the drivers can
tell hardware from simulation. Nobody else formats a key string.

Nodes are ``floater`` or ``agent<N>`` (``agent1``, ``agent2`` ...).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "hsurf"
FLOATER = "floater"
_AGENT_RE = re.compile(r"^agent([1-9][0-9]{0,2})$")
_FLEET_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

# Modem message types, as they appear in the key (``modem/<node>/<direction>/<kind>``).
MODEM_TX_KINDS = ("ping", "unicast", "broadcast", "reply")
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


# Barrier keys: ``hsurf/<fleet>/(modem|vehicle)/<node>/...``. ``True``: from <node> to the
# emulator (modem tx, vehicle cmd); ``False``: from the emulator to <node> (modem rx and status,
# vehicle state).
_TO_EMULATOR = {("modem", "tx"): True, ("modem", "rx"): False, ("modem", "status"): False,
                ("vehicle", "cmd"): True, ("vehicle", "state"): False}


def lockstep_route(key: str) -> tuple[str, bool] | None:
    """``(node, towards_emulator)`` of a key the lockstep barrier counts, else ``None``."""
    parts = key.split("/", 5)
    if len(parts) < 5 or parts[0] != ROOT:
        return None
    d = _TO_EMULATOR.get((parts[2], parts[4]))
    if d is None:
        return None
    return parts[3], d


def parse_modem_key(key: str) -> tuple[str, str, str, str]:
    """``hsurf/<fleet>/modem/<node>/<tx|rx>/<kind>`` -> (fleet, node, direction, kind)."""
    parts = key.split("/")
    if len(parts) != 6 or parts[0] != ROOT or parts[2] != "modem" or parts[4] not in ("tx", "rx"):
        raise KeyError_(f"key {key!r} is not a modem tx/rx key")
    fleet, node, direction, kind = parts[1], parts[3], parts[4], parts[5]
    check_node(node)
    kinds = MODEM_TX_KINDS if direction == "tx" else MODEM_RX_KINDS
    if kind not in kinds:
        raise KeyError_(f"key {key!r}: unknown modem {direction} kind {kind!r}")
    return fleet, node, direction, kind


def parse_node_key(key: str, section: str) -> str:
    """Node of ``hsurf/<fleet>/<section>/<node>/...`` (e.g. section ``vehicle``)."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT or parts[2] != section:
        raise KeyError_(f"key {key!r} is not under {section}/")
    return check_node(parts[3])
