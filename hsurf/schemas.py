"""JSON schemas of what a recording holds: our bus messages, and Foxglove's published ones.

* :func:`json_schema` describes one bus message (:mod:`common.messages`) for an MCAP channel or a
  live Foxglove client: every field with what it is and its unit, every object typed (the
  schedule's per-agent entries, the mission's per-agent overrides, a command's arguments, an
  acknowledgement's per-agent states). Fields that are ``None`` are left out of a message rather
  than written as null, so an optional field is simply not ``required``.
* :func:`foxglove_schema` is Foxglove's own JSON schema of ``foxglove.LocationFix`` or
  ``foxglove.SceneUpdate``, vendored unchanged from ``@foxglove/schemas`` (``foxglove_schemas/``).

Times: ``t`` is the fleet's time in seconds: simulated seconds since the run's epoch in
simulation (the Unix time of simulated t = 0 is in the recording's ``hsurf`` metadata record,
``epoch_unix_s``), Unix seconds on hardware.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import typing
from pathlib import Path
from typing import Any

from common import messages as m
from common.config import BEHAVIOURS

FOXGLOVE_SCHEMAS = Path(__file__).resolve().parent / "foxglove_schemas"
T_FLEET = ("fleet time, s (simulated seconds since the run's epoch, epoch_unix_s in the "
           "recording's hsurf metadata; Unix seconds on hardware)")
NODE = "node name: 'floater' or 'agent<N>'"
PAYLOAD = "acoustic packet bytes, base64 (docs/acoustic-packets.md)"
NUM_OR_NULL = ("number", "null")

# What each message is, in a sentence (the class docstrings are for programmers, and some
# dataclasses have none: Python then puts the signature there).
MESSAGE_DOCS: dict[str, str] = {
    "PingRequest": "A request to this node's modem: start a two-way ranging ping to dst",
    "UnicastRequest": "A request to this node's modem: send one packet to dst",
    "BroadcastRequest": "A request to this node's modem: broadcast one packet to every modem",
    "ReplyPayload": "The short payload this node's modem attaches to its ping answers",
    "PollRequest": "A request to this node's modem: poll dst for its data (an uplink)",
    "RangeEvent": "This node's modem measured the range to peer (or the ping timed out)",
    "PingEvent": "This node's modem was pinged by src (and answered)",
    "UnicastEvent": "This node's modem received a packet addressed to it",
    "BroadcastEvent": "This node's modem received a broadcast packet",
    "ModemStatus": "This node's modem changed state (busy sending, idle, or in error)",
    "VehicleCommand": "The host's set-points to the vehicle's low-level controller (ESP32)",
    "VehicleState": "What the vehicle's low-level controller reports (compass, depth, thrust)",
    "Truth": "Simulation ground truth of one vehicle (never visible to agents)",
    "AgentTelemetry": "What an agent's controller knows and decided, at each range update",
    "GpsFix": "The Floater's GPS position, x north / y east metres from the datum",
    "ScheduleTelemetry": "The Floater's TDMA ranging schedule: cycle time and per-agent ranging",
    "Mission": "What the Floater last told the swarm to do (behaviour, boundary), for operators",
    "OperatorCommand": "An operator's request to the Floater (docs/operators.md, Commands)",
    "OperatorAck": "The Floater's answer to an operator command (same request_id)",
}

# Field descriptions, with units; (message, field) first, then the field name alone.
FIELD_DOCS: dict[str, str] = {
    "t": T_FLEET,
    "dst": "destination " + NODE,
    "src": "sending " + NODE,
    "peer": "the pinged " + NODE,
    "payload": PAYLOAD,
    "timeout_s": "listen window for the ping's answer, s (absent: the modem's default)",
    "PollRequest.timeout_s": "how long the polled node's answer may take, s",
    "PollRequest.dst": "the polled " + NODE,
    "range_m": "range, m (straight line from the Floater to the agent)",
    "travel_time_s": "one-way acoustic travel time, s",
    "timeout": "true when the peer did not answer within the listen window",
    "doppler_mps": "Doppler radial speed of the sender, m/s (positive: approaching)",
    "state": "state",
    "reason": "why, in words",
    "surge_n": "surge force set-point, N",
    "heading_rad": "compass heading, rad clockwise from north",
    "depth_m": "depth, m (positive down)",
    "thrust_n": "thrust applied, N",
    "battery_v": "battery voltage, V",
    "faults": "fault bit field of the low-level controller (0: none)",
    "x": "position north of the datum, m",
    "y": "position east of the datum, m",
    "psi": "true heading, rad clockwise from north",
    "u": "surge speed through the water, m/s",
    "v": "sway speed through the water, m/s",
    "behaviour": "behaviour: " + ", ".join(BEHAVIOURS),
    "range_rate_mps": "range rate dr/dt, m/s (positive: moving away from the Floater)",
    "range_age_s": "age of the newest range the controller used, s",
    "theta_rad": "bearing estimate theta of the agent from the Floater, rad clockwise from north",
    "heading_cmd_rad": "heading command, rad clockwise from north",
    "outside": "true when the agent believes it is outside the boundary",
    "cmd_seq": "sequence number of the last operator command applied",
    "errors": "bad inputs counted so far (malformed packets, out-of-range values)",
    "failsafe": "in state failsafe: why (no_range, abort_radius)",
    "lat": "latitude, degrees north",
    "lon": "longitude, degrees east",
    "t_fix": "the receiver's UTC time of the fix, Unix s",
    "speed_mps": "speed over ground, m/s",
    "course_rad": "course over ground, rad clockwise from north",
    "hdop": "horizontal dilution of precision (dimensionless)",
    "sats": "satellites used in the fix",
    "source": "where the fix comes from: 'serial' (a GPS receiver) or 'sim' (simulation truth)",
    "cycle_s": "duration of the last TDMA cycle (every agent pinged once), s",
    "shape": "boundary spec, e.g. circle:30 (docs/scenarios.md): metres",
    "direction": "rotation direction D: +1 clockwise, -1 counter-clockwise (seen from above)",
    "k_deg_per_m": "HEB milling gain k, deg/m",
    "k_rate_deg_s": "RVB milling turn-rate term k_rate, deg/s",
    "dpsi_deg": "RVB fencing heading step dpsi, deg",
    "op": "operation: start, stop, abort, set_behaviour or set_shape",
    "target": "target agent number (0: all agents)",
    "request_id": "the operator's request identifier (the acknowledgement carries it back)",
    "accepted": "true when the Floater accepted the command (false: refused, see reason)",
    "ModemStatus.state": "modem state: " + ", ".join(m.MODEM_STATES),
    "ModemStatus.reason": "why the modem is in error, in words",
    "AgentTelemetry.state": "controller state (e.g. running, stopped, failsafe)",
    "AgentTelemetry.range_m": "newest range the controller used, m",
    "AgentTelemetry.errors": "bad inputs the agent counted so far",
    "VehicleCommand.heading_rad": "heading set-point, rad clockwise from north",
    "GpsFix.t": T_FLEET + "; when the host received the fix",
    "ScheduleTelemetry.errors": "bad inputs the Floater counted so far",
    "ScheduleTelemetry.agents": "per agent, keyed by agent number ('1', '2', ...): its ranging",
    "Mission.state": "last of running, stopped or aborted commanded to all agents",
    "Mission.agents": "agents whose behaviour or boundary differs from the fleet's, by node",
    "OperatorCommand.args": "the operation's arguments (set_behaviour, set_shape)",
    "OperatorAck.reason": "why the command was refused (empty when accepted)",
    "OperatorAck.op": "the command's operation",
    "OperatorAck.cmd_seq": "the command's sequence number in the broadcasts (when accepted)",
    "OperatorAck.agents": "the command's state at each target agent, by node",
}


def _num(desc: str, *, null: bool = False) -> dict[str, Any]:
    return {"type": list(NUM_OR_NULL) if null else "number", "description": desc}


SCHEDULE_ENTRY: dict[str, Any] = {
    "type": "object", "title": "hsurf.ScheduleAgent",
    "description": "The Floater's ranging of one agent",
    "properties": {
        "active": {"type": "boolean",
                   "description": "still in the schedule (false: link lost after missed pings)"},
        "range_m": _num("newest range the Floater measured, m", null=True),
        "range_rate_mps": _num("range rate dr/dt, m/s (positive: moving away)", null=True),
        "age_s": _num("age of the newest range at t, s", null=True),
        "success_rate": _num("answered pings / pings, 0..1", null=True),
        "attempts": {"type": "integer", "minimum": 0, "description": "pings sent"},
        "successes": {"type": "integer", "minimum": 0, "description": "pings answered"},
        "misses": {"type": "integer", "minimum": 0,
                   "description": "consecutive pings unanswered"},
    },
    "required": ["active", "attempts", "successes", "misses"],
    "additionalProperties": False,
}
MISSION_AGENT: dict[str, Any] = {
    "type": "object", "title": "hsurf.MissionAgent",
    "description": "What differs for one agent from the fleet's mission",
    "properties": {"behaviour": {"type": "string", "enum": list(BEHAVIOURS),
                                 "description": FIELD_DOCS["behaviour"]},
                   "shape": {"type": "string", "description": FIELD_DOCS["shape"]}},
    "additionalProperties": False,
}
COMMAND_ARGS: dict[str, Any] = {
    "type": "object", "title": "hsurf.CommandArgs",
    "description": "Arguments of set_behaviour (behaviour, direction, gains) and set_shape",
    "properties": {
        "behaviour": {"type": "string", "description": FIELD_DOCS["behaviour"]},
        "direction": {"type": "integer", "description": FIELD_DOCS["direction"]},
        "k_deg_per_m": _num(FIELD_DOCS["k_deg_per_m"]),
        "k_rate_deg_s": _num(FIELD_DOCS["k_rate_deg_s"]),
        "dpsi_deg": _num(FIELD_DOCS["dpsi_deg"]),
        "shape": {"type": "string", "description": "shape: circle, square, star, ellipse"},
        "a_m": _num("circle radius, square side, star tip or ellipse semi-axis A, m"),
        "b_m": _num("star concave point or ellipse semi-axis B, m"),
    },
}
OBJECTS: dict[str, dict[str, Any]] = {
    "ScheduleTelemetry.agents": {"type": "object", "patternProperties": {
        "^[1-9][0-9]*$": SCHEDULE_ENTRY}, "additionalProperties": False},
    "Mission.agents": {"type": "object", "patternProperties": {
        "^agent[1-9][0-9]*$": MISSION_AGENT}, "additionalProperties": False},
    "OperatorAck.agents": {"type": "object", "patternProperties": {
        "^agent[1-9][0-9]*$": {"type": "string", "enum": list(m.COMMAND_STATES)}},
        "additionalProperties": False},
    "OperatorCommand.args": COMMAND_ARGS,
}


def _json_type(hint: Any) -> dict[str, Any]:
    origin = typing.get_origin(hint)
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if args and origin is not dict and origin is not list:
        return _json_type(args[0])
    if hint is float:
        return {"type": "number"}
    if hint is int:
        return {"type": "integer"}
    if hint is bool:
        return {"type": "boolean"}
    if hint is str:
        return {"type": "string"}
    if hint is bytes:
        return {"type": "string", "contentEncoding": "base64"}
    if hint is dict or origin is dict:
        return {"type": "object"}
    if hint is list or origin is list:
        return {"type": "array"}
    return {}


def field_doc(cls_name: str, name: str) -> str:
    return FIELD_DOCS.get(f"{cls_name}.{name}") or FIELD_DOCS[name]


_SCHEMAS: dict[type[m.Message], dict[str, Any]] = {}


def json_schema(cls: type[m.Message]) -> dict[str, Any]:
    """JSON schema of a bus message (optional fields are absent rather than null); one dict per
    class, shared: do not modify it."""
    if cls not in _SCHEMAS:
        _SCHEMAS[cls] = _build_schema(cls)
    return _SCHEMAS[cls]


def _build_schema(cls: type[m.Message]) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    props: dict[str, Any] = {}
    required = []
    name = cls.__name__
    for f in dataclasses.fields(cls):
        where = f"{name}.{f.name}"
        props[f.name] = {**_json_type(hints[f.name]), **OBJECTS.get(where, {}),
                         "description": field_doc(name, f.name)}
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.append(f.name)
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "type": "object", "title": f"hsurf.{name}", "description": MESSAGE_DOCS[name],
            "properties": props, "required": required, "additionalProperties": False}


RAW_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object", "title": "hsurf.Raw",
    "description": "A bus sample of no known message (or not the message its key should carry): "
                   "its MessagePack bytes",
    "properties": {"msgpack": {"type": "string", "contentEncoding": "base64",
                               "description": "the sample's payload, MessagePack, base64"}},
    "required": ["msgpack"], "additionalProperties": False}
ALIVE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object", "title": "hsurf.Alive",
    "description": "A node's process came online (its liveliness token appeared) or went offline "
                   "(the token vanished: the process stopped, died or lost its link)",
    "properties": {"alive": {"type": "boolean", "description": "true: online; false: offline"}},
    "required": ["alive"], "additionalProperties": False}


@functools.cache
def foxglove_schema(name: str) -> dict[str, Any]:
    """Foxglove's published JSON schema of ``foxglove.<name>`` (vendored, unchanged)."""
    return dict(json.loads((FOXGLOVE_SCHEMAS / f"{name.removeprefix('foxglove.')}.json")
                           .read_text()))


__all__ = ["ALIVE_SCHEMA", "FIELD_DOCS", "MESSAGE_DOCS", "RAW_SCHEMA", "foxglove_schema",
           "json_schema"]
