"""The processes of the real Floater and agents: ``hsurf floater|agent --config FILE``.

One TOML file per node says everything the process needs about its hardware and its network:
every serial port and baud rate, the modem driver and addresses, the vehicle link, the GPS, the
router endpoint and the credentials. :func:`load_node_config` validates it field by field; a wrong
value raises :class:`~common.config.ConfigError` naming the field (``modem.baudrate``), the
value and what is allowed, and the CLI exits with code 2. The services are those of the
simulation (``hsurf.nodes``) plus the node's drivers (:func:`driver_services`); a driver of kind
``sim`` means the emulator serves that part of the node, so nothing runs for it here.

See ``docs/deploy.md`` for every field and an example per node, and ``deploy/systemd/`` for the
units that run these processes on a Raspberry Pi.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.config import ConfigError
from common.drivers import GPS_KINDS, MODEM_KINDS, VEHICLE_KINDS
from common.keys import FLOATER, KeyError_, agent_node, check_fleet, check_node

BAUDRATES = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
# Highest modem address per driver (S2C: 1..254, 255 is broadcast; Micro-Modem: 1..127, 0 is).
MODEM_ADDRESS_MAX = {"s2c": 254, "micromodem": 127}
MODEM_BROADCAST = {"s2c": 255, "micromodem": 0}


@dataclass(frozen=True)
class NodeSection:
    kind: str = ""
    id: int | None = None
    fleet: str = "hsurf"
    agents: int = 3
    scenario: str | None = None
    log_level: str = "info"


@dataclass(frozen=True)
class RouterSection:
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    user: str | None = None
    password: str | None = None
    password_file: str | None = None
    zenoh_config: str | None = None


@dataclass(frozen=True)
class ModemSection:
    driver: str = "sim"
    port: str | None = None
    baudrate: int = 19200
    addresses: dict[str, int] = field(default_factory=dict)
    sound_speed_mps: float = 1500.0
    ping_timeout_s: float = 3.2
    airtime_s: float = 1.0
    airtime_per_byte_s: float = 0.0
    reply_airtime_s: float = 0.0
    command_timeout_s: float = 2.0
    doppler: bool = True
    data_mode: bool = False  # EvoLogics S2C data mode (+++AT framing)
    micromodem_rate: int = 1  # WHOI Micro-Modem packet rate 0..6
    # The Floater: a status poll slot every this many TDMA cycles (0: none; unset: the
    # driver's, 10 for the Micro-Modem, 0 for the S2C), docs/drivers.md.
    status_poll_every: int | None = None


@dataclass(frozen=True)
class VehicleSection:
    driver: str = "sim"
    port: str | None = None
    baudrate: int = 115200
    timeout_ms: int = 1000
    heartbeat_s: float = 0.2
    state_rate_hz: float = 5.0
    cmd_timeout_s: float = 3.0


@dataclass(frozen=True)
class GpsSection:
    driver: str = "none"
    port: str | None = None
    baudrate: int = 9600
    datum: tuple[float, float] | None = None


@dataclass(frozen=True)
class ReconnectSection:
    initial_s: float = 0.1
    max_s: float = 5.0
    factor: float = 2.0
    jitter: float = 0.25


@dataclass(frozen=True)
class NodeConfig:
    node: NodeSection = field(default_factory=NodeSection)
    router: RouterSection = field(default_factory=RouterSection)
    modem: ModemSection = field(default_factory=ModemSection)
    vehicle: VehicleSection = field(default_factory=VehicleSection)
    gps: GpsSection = field(default_factory=GpsSection)
    reconnect: ReconnectSection = field(default_factory=ReconnectSection)
    path: str = ""

    @property
    def name(self) -> str:
        """The node name (``floater``, ``agent3``)."""
        if self.node.kind == "agent":
            assert self.node.id is not None
            return agent_node(self.node.id)
        return FLOATER


_SECTIONS = {"node": NodeSection, "router": RouterSection, "modem": ModemSection,
             "vehicle": VehicleSection, "gps": GpsSection, "reconnect": ReconnectSection}


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _check_type(name: str, v: Any, default: Any, hint: str) -> Any:
    """Coerce TOML values to the field's type; raise ConfigError naming the field."""
    if "tuple[str" in hint:
        if isinstance(v, str):
            v = [v]
        if not isinstance(v, list) or not all(isinstance(x, str) and x for x in v) or not v:
            raise ConfigError(name, v, "a list of endpoint strings, e.g. [\"tcp/10.0.0.1:7447\"]")
        return tuple(v)
    if "tuple[float" in hint:
        if not (isinstance(v, list) and len(v) == 2 and all(_is_number(x) for x in v)):
            raise ConfigError(name, v, "[latitude, longitude] in degrees")
        return (float(v[0]), float(v[1]))
    if "dict" in hint:
        if not isinstance(v, dict):
            raise ConfigError(name, v, "a table of node = address")
        return dict(v)
    if hint.startswith("bool"):
        if not isinstance(v, bool):
            raise ConfigError(name, v, "true or false")
        return v
    if hint.startswith("int"):
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(name, v, "a whole number")
        return v
    if hint.startswith("float"):
        if not _is_number(v):
            raise ConfigError(name, v, "a finite number")
        return float(v)
    if not isinstance(v, str):
        raise ConfigError(name, v, "a string")
    return v


def _section(name: str, cls: type, raw: Any) -> Any:
    if not isinstance(raw, dict):
        raise ConfigError(name, raw, f"a [{name}] table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise ConfigError(f"{name}.{unknown[0]}", raw[unknown[0]],
                          f"unknown field; allowed: {', '.join(fields)}")
    kwargs = {k: _check_type(f"{name}.{k}", v, None, str(fields[k].type))
              for k, v in raw.items()}
    return cls(**kwargs)


def _positive(name: str, v: float) -> None:
    if not v > 0:
        raise ConfigError(name, v, "must be > 0")


def _check_port(section: str, driver: str, port: str | None, baud: int) -> None:
    if driver in ("sim", "none"):
        return
    if not port:
        raise ConfigError(f"{section}.port", port,
                          f"a serial device (e.g. /dev/ttyUSB0) or socket://HOST:PORT, required "
                          f"for {section}.driver = {driver!r}")
    if port.startswith("loop://"):
        raise ConfigError(f"{section}.port", port,
                          "loop:// has no file descriptor and does not work with asyncio; use a "
                          "device path or socket://HOST:PORT")
    if "://" in port and not port.startswith(("socket://", "rfc2217://")):
        raise ConfigError(f"{section}.port", port, "a device path or socket://HOST:PORT")
    if baud not in BAUDRATES:
        raise ConfigError(f"{section}.baudrate", baud, f"one of {', '.join(map(str, BAUDRATES))}")


def validate(cfg: NodeConfig, expect_kind: str | None = None) -> None:
    n = cfg.node
    if n.kind not in ("floater", "agent"):
        raise ConfigError("node.kind", n.kind, "floater or agent")
    if expect_kind is not None and n.kind != expect_kind:
        raise ConfigError("node.kind", n.kind, f"this is 'hsurf {expect_kind}': the file must "
                                               f"say kind = \"{expect_kind}\"")
    try:
        check_fleet(n.fleet)
    except KeyError_ as e:
        raise ConfigError("node.fleet", n.fleet, str(e)) from None
    if not 1 <= n.agents <= 127:
        raise ConfigError("node.agents", n.agents, "allowed range 1..127")
    if n.kind == "agent":
        if n.id is None or not 1 <= n.id <= n.agents:
            raise ConfigError("node.id", n.id, f"the agent's number, 1..{n.agents} (node.agents)")
    elif n.id is not None:
        raise ConfigError("node.id", n.id, "only agents have an id")
    if n.log_level.lower() not in ("debug", "info", "warning", "error"):
        raise ConfigError("node.log_level", n.log_level, "debug, info, warning or error")
    for ep in cfg.router.connect:
        proto, _, rest = ep.partition("/")
        if proto not in ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream") or not rest:
            raise ConfigError("router.connect", ep, "expected PROTO/ADDRESS, e.g. "
                                                    "tcp/192.168.4.1:7447")
    r = cfg.router
    if r.password is not None and r.password_file is not None:
        raise ConfigError("router.password_file", r.password_file,
                          "give router.password or router.password_file, not both")
    if (r.password is not None or r.password_file is not None) and not r.user:
        raise ConfigError("router.user", r.user, "a user name is needed with a password")
    md = cfg.modem
    if md.driver not in MODEM_KINDS:
        raise ConfigError("modem.driver", md.driver, f"one of {', '.join(MODEM_KINDS)}")
    _check_port("modem", md.driver, md.port, md.baudrate)
    for name in ("sound_speed_mps", "ping_timeout_s", "command_timeout_s"):
        _positive(f"modem.{name}", getattr(md, name))
    if not 0 <= md.micromodem_rate <= 6:
        raise ConfigError("modem.micromodem_rate", md.micromodem_rate, "allowed range 0..6")
    if md.status_poll_every is not None and not 0 <= md.status_poll_every <= 1000:
        raise ConfigError("modem.status_poll_every", md.status_poll_every,
                          "allowed range 0..1000 (cycles; 0: no status polls)")
    for name in ("airtime_s", "airtime_per_byte_s", "reply_airtime_s"):
        if getattr(md, name) < 0:
            raise ConfigError(f"modem.{name}", getattr(md, name), "must be >= 0")
    if md.driver != "sim":
        _check_addresses(cfg)
    vh = cfg.vehicle
    if vh.driver not in VEHICLE_KINDS:
        raise ConfigError("vehicle.driver", vh.driver, f"one of {', '.join(VEHICLE_KINDS)}")
    if n.kind == "floater" and vh.driver != "sim":
        raise ConfigError("vehicle.driver", vh.driver, "the Floater has no vehicle link: leave "
                                                       "[vehicle] out")
    _check_port("vehicle", vh.driver, vh.port, vh.baudrate)
    if not 100 <= vh.timeout_ms <= 60000:
        raise ConfigError("vehicle.timeout_ms", vh.timeout_ms, "allowed range 100..60000")
    for name in ("heartbeat_s", "state_rate_hz", "cmd_timeout_s"):
        _positive(f"vehicle.{name}", getattr(vh, name))
    if vh.heartbeat_s * 1000 >= vh.timeout_ms:
        raise ConfigError("vehicle.heartbeat_s", vh.heartbeat_s,
                          f"must be shorter than vehicle.timeout_ms = {vh.timeout_ms} ms, or the "
                          "ESP32's failsafe fires between heartbeats")
    g = cfg.gps
    if g.driver not in GPS_KINDS:
        raise ConfigError("gps.driver", g.driver, f"one of {', '.join(GPS_KINDS)}")
    if n.kind == "agent" and g.driver != "none":
        raise ConfigError("gps.driver", g.driver, "agents have no GPS (they are underwater)")
    _check_port("gps", g.driver, g.port, g.baudrate)
    if g.datum is not None and not (abs(g.datum[0]) <= 89 and abs(g.datum[1]) <= 180):
        raise ConfigError("gps.datum", list(g.datum), "[latitude -89..89, longitude -180..180]")
    rc = cfg.reconnect
    if not 0 < rc.initial_s <= rc.max_s:
        raise ConfigError("reconnect.initial_s", rc.initial_s, "0 < initial_s <= max_s")
    if rc.factor < 1:
        raise ConfigError("reconnect.factor", rc.factor, "must be >= 1")
    if not 0 <= rc.jitter < 1:
        raise ConfigError("reconnect.jitter", rc.jitter, "0 <= jitter < 1")


def _check_addresses(cfg: NodeConfig) -> None:
    md = cfg.modem
    hi = MODEM_ADDRESS_MAX[md.driver]
    seen: dict[int, str] = {}
    for node, addr in md.addresses.items():
        try:
            check_node(node)
        except KeyError_ as e:
            raise ConfigError(f"modem.addresses.{node}", addr, str(e)) from None
        if isinstance(addr, bool) or not isinstance(addr, int) or not 1 <= addr <= hi:
            raise ConfigError(f"modem.addresses.{node}", addr,
                              f"a {md.driver} modem address 1..{hi}")
        if addr in seen:
            raise ConfigError(f"modem.addresses.{node}", addr,
                              f"already the address of {seen[addr]}")
        seen[addr] = node
    wanted = [FLOATER, *(agent_node(i) for i in range(1, cfg.node.agents + 1))]
    missing = [w for w in wanted if w not in md.addresses]
    if missing:
        raise ConfigError("modem.addresses", md.addresses,
                          f"every node needs a modem address; missing {', '.join(missing)}")


def load_node_config(path: str | Path, expect_kind: str | None = None) -> NodeConfig:
    p = Path(path)
    try:
        if p.is_dir():
            raise ConfigError("--config", str(path), "is a folder: a node config file is required")
        raw_bytes = p.read_bytes()
        raw = tomllib.loads(raw_bytes.decode("utf-8"))
    except OSError as e:
        raise ConfigError("--config", str(path), f"cannot read the file ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise ConfigError("--config", str(path), f"not UTF-8 text (byte "
                          f"{raw_bytes[e.start]:#04x} at offset {e.start})") from None
    except RecursionError:
        raise ConfigError("--config", str(path), "not valid TOML (nested too deeply)") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("--config", str(path), f"not valid TOML ({e})") from None
    unknown = sorted(set(raw) - set(_SECTIONS))
    if unknown:
        raise ConfigError(unknown[0], raw[unknown[0]],
                          f"unknown section; allowed: {', '.join(_SECTIONS)}")
    kwargs = {name: _section(name, cls, raw[name]) for name, cls in _SECTIONS.items()
              if name in raw}
    cfg = NodeConfig(**kwargs, path=str(p))
    validate(cfg, expect_kind)
    return cfg


def _relative(cfg: NodeConfig, f: str) -> Path:
    q = Path(f)
    return q if q.is_absolute() else Path(cfg.path).parent / q


def password(cfg: NodeConfig) -> str | None:
    r = cfg.router
    if r.password_file is None:
        return r.password
    try:
        return _relative(cfg, r.password_file).read_text().strip()
    except OSError as e:
        raise ConfigError("router.password_file", r.password_file,
                          f"cannot read it ({e.strerror})") from None


def zenoh_config(cfg: NodeConfig) -> dict[str, Any] | None:
    f = cfg.router.zenoh_config
    if not f:
        return None
    try:
        data = json.loads(_relative(cfg, f).read_text())
    except (OSError, ValueError) as e:
        raise ConfigError("router.zenoh_config", f, f"unreadable JSON ({e})") from None
    if not isinstance(data, dict):
        raise ConfigError("router.zenoh_config", f, "a JSON map of Zenoh config paths to values")
    return data


def scenario_path(cfg: NodeConfig) -> str | None:
    return None if cfg.node.scenario is None else str(_relative(cfg, cfg.node.scenario))


def _backoff(cfg: NodeConfig) -> Any:
    from common.drivers.serial_link import Backoff

    rc = cfg.reconnect
    return Backoff(initial_s=rc.initial_s, max_s=rc.max_s, factor=rc.factor, jitter=rc.jitter)


def driver_services(cfg: NodeConfig, bus: Any, clock: Any, keys: Any) -> list[Any]:
    """The node's drivers as services (none for the parts of kind ``sim`` / ``none``)."""
    from common.drivers import modem_driver_class

    out: list[Any] = []
    md = cfg.modem
    if md.driver != "sim":
        from common.drivers.modem import AddressBook, ModemSettings

        book = AddressBook(md.addresses, MODEM_BROADCAST[md.driver])
        settings = ModemSettings(
            url=md.port or "", baudrate=md.baudrate, book=book,
            sound_speed_mps=md.sound_speed_mps, ping_timeout_s=md.ping_timeout_s,
            airtime_s=md.airtime_s, airtime_per_byte_s=md.airtime_per_byte_s,
            reply_airtime_s=md.reply_airtime_s, data_mode=md.data_mode,
            micromodem_rate=md.micromodem_rate,
            command_timeout_s=md.command_timeout_s, doppler=md.doppler, backoff=_backoff(cfg))
        out.append(modem_driver_class(md.driver)(bus, clock, keys, cfg.name, settings))
    vh = cfg.vehicle
    if vh.driver == "serial":
        from common.drivers.vehicle import SerialVehicleLink, VehicleLinkSettings

        out.append(SerialVehicleLink(bus, clock, keys, cfg.name, VehicleLinkSettings(
            url=vh.port or "", baudrate=vh.baudrate, timeout_ms=vh.timeout_ms,
            heartbeat_s=vh.heartbeat_s, state_rate_hz=vh.state_rate_hz,
            cmd_timeout_s=vh.cmd_timeout_s, backoff=_backoff(cfg))))
    g = cfg.gps
    if g.driver == "serial":
        from common.drivers.gps import GpsSettings, SerialGps

        out.append(SerialGps(bus, clock, keys, GpsSettings(
            url=g.port or "", baudrate=g.baudrate, datum=g.datum, backoff=_backoff(cfg))))
    return out


def describe(cfg: NodeConfig) -> list[str]:
    """What the drivers are, for ``--check``."""
    md, vh, g = cfg.modem, cfg.vehicle, cfg.gps
    lines = []
    if md.driver == "sim":
        lines.append("  modem: sim (served by the acoustic channel emulator)")
    else:
        lines.append(f"  modem: {md.driver} on {md.port} at {md.baudrate} baud, address "
                     f"{md.addresses[cfg.name]}")
    if cfg.node.kind == "agent":
        lines.append("  vehicle link: sim (the emulator's simulated vehicles)" if vh.driver == "sim"
                     else f"  vehicle link: ESP32 on {vh.port} at {vh.baudrate} baud, failsafe "
                          f"{vh.timeout_ms} ms")
    else:
        lines.append({"none": "  gps: none", "sim": "  gps: sim (the World's Floater, emulator)"}
                     .get(g.driver, f"  gps: NMEA on {g.port} at {g.baudrate} baud, datum "
                                    f"{'first fix' if g.datum is None else list(g.datum)}"))
    return lines


def to_toml(d: dict[str, Any]) -> str:
    """A small TOML writer for node configs (tables of scalars, lists and one nested table)."""
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return json.dumps(str(v))

    out: list[str] = []
    for sec, body in d.items():
        out.append(f"[{sec}]")
        subs = {k: v for k, v in body.items() if isinstance(v, dict)}
        out += [f"{k} = {val(v)}" for k, v in body.items() if not isinstance(v, dict)
                and v is not None]
        for k, v in subs.items():
            out.append(f"\n[{sec}.{k}]")
            out += [f"{kk} = {val(vv)}" for kk, vv in v.items()]
        out.append("")
    return "\n".join(out)


def exposed_secrets(cfg: NodeConfig, cli_password: str | None = None) -> list[str]:
    """Where this node's password can be read by other users of the machine (warnings: the node
    still starts, as the operator may have no other way on a field laptop)."""
    import stat

    def others(f: str | Path) -> int | None:
        try:
            mode = stat.S_IMODE(Path(f).stat().st_mode)
        except OSError:
            return None
        return mode if mode & 0o044 else None

    out = []
    r = cfg.router
    if r.password and (mode := others(cfg.path)) is not None:
        out.append(f"router.password is in {cfg.path}, which other users can read (mode {mode:o}): "
                   "put it in router.password_file (chmod 600)")
    if r.password_file and (mode := others(_relative(cfg, r.password_file))) is not None:
        out.append(f"router.password_file {r.password_file} can be read by other users (mode "
                   f"{mode:o}): chmod 600 it")
    if r.zenoh_config and (mode := others(_relative(cfg, r.zenoh_config))) is not None:
        with contextlib.suppress(OSError, ValueError):
            if "transport/auth/usrpwd/password" in json.loads(
                    _relative(cfg, r.zenoh_config).read_text()):
                out.append(f"router.zenoh_config {r.zenoh_config} holds a password and can be "
                           f"read by other users (mode {mode:o}): chmod 600 it")
    if cli_password:
        out.append("--password is on the command line, which every user sees (ps): use "
                   "router.password_file")
    return out


def cmd_configured(a: Any) -> int:
    """``hsurf floater|agent --config FILE [SCENARIO] [--check]``."""
    import logging

    from common.config import load
    from hsurf.cli import _overrides
    from hsurf.nodes import NodeOptions, check, main_node, plan

    kind = a.command
    ncfg = load_node_config(a.config, kind)
    if getattr(a, "id", None) is not None and a.id != ncfg.node.id:
        raise ConfigError("--id", a.id, f"{a.config} says node.id = {ncfg.node.id}")
    overrides = {**_overrides(a), "agents": ncfg.node.agents, "fleet": a.fleet or ncfg.node.fleet}
    cfg = load(a.scenario or scenario_path(ncfg), overrides)
    zcfg = zenoh_config(ncfg)
    if a.zenoh_config:
        try:
            zcfg = {**(zcfg or {}), **json.loads(Path(a.zenoh_config).read_text())}
        except (OSError, ValueError) as e:
            raise ConfigError("--zenoh-config", a.zenoh_config, f"unreadable JSON ({e})") from e
    opts = NodeOptions(
        kind=kind,
        connect=tuple(a.connect) or ncfg.router.connect,
        fleet=cfg.fleet,
        agent_id=ncfg.node.id,
        epoch=a.epoch,
        epoch_file=getattr(a, "epoch_file", None),
        time_scale=a.time_scale,
        wait_s=getattr(a, "wait", 0.0) or 0.0,  # hsurf sim --hil starts them with the router
        user=a.user or ncfg.router.user,
        password=a.password or password(ncfg),
        zenoh_config=zcfg,
        hardware=ncfg,
    )
    check(opts, cfg)
    for w in exposed_secrets(ncfg, a.password):
        print(f"hsurf {kind}: warning: {w}", file=sys.stderr)
    if a.check:
        print(plan(opts, cfg))
        print("\n".join(describe(ncfg)))
        return 0
    logging.getLogger("hsurf").setLevel(ncfg.node.log_level.upper())
    return main_node(opts, cfg)
