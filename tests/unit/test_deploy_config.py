"""``hsurf floater|agent --config FILE``: the node configuration, its validation and the units."""

from __future__ import annotations

import configparser
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from common.config import ConfigError
from hsurf.cli import main
from hsurf.deploy import driver_services, load_node_config, to_toml

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "deploy" / "examples"

AGENT = {
    "node": {"kind": "agent", "id": 2, "fleet": "sea1", "agents": 3},
    "router": {"connect": ["tcp/192.168.4.1:7447"], "user": "agent2", "password": "pw"},
    "modem": {"driver": "s2c", "port": "/dev/hsurf-modem", "baudrate": 19200,
              "addresses": {"floater": 1, "agent1": 2, "agent2": 3, "agent3": 4}},
    "vehicle": {"driver": "serial", "port": "/dev/hsurf-esp32"},
}


def _write(tmp_path: Path, d: dict) -> Path:
    p = tmp_path / "node.toml"
    p.write_text(to_toml(d))
    return p


def _with(section: str, **fields: object) -> dict:
    d = {k: dict(v) for k, v in AGENT.items()}
    d.setdefault(section, {}).update(fields)
    return d


def test_the_examples_are_valid_and_build_their_drivers() -> None:
    fl = load_node_config(EXAMPLES / "floater.toml", "floater")
    ag = load_node_config(EXAMPLES / "agent2.toml", "agent")
    assert (fl.name, ag.name) == ("floater", "agent2")
    from common.bus import InProcessBus
    from common.clock import WallClock
    from common.keys import Keys

    kinds = [type(s).__name__ for s in driver_services(ag, InProcessBus(), WallClock(),
                                                        Keys("sea1"))]
    assert kinds == ["S2CDriver", "SerialVehicleLink"]
    kinds = [type(s).__name__ for s in driver_services(fl, InProcessBus(), WallClock(),
                                                        Keys("sea1"))]
    assert kinds == ["S2CDriver", "SerialGps"]


@pytest.mark.parametrize(("section", "fields", "named"), [
    ("modem", {"baudrate": 19201}, "modem.baudrate"),
    ("modem", {"driver": "delphis"}, "modem.driver"),
    ("modem", {"port": "loop://"}, "modem.port"),
    ("modem", {"port": None}, "modem.port"),
    ("modem", {"addresses": {"floater": 1, "agent1": 2, "agent2": 2, "agent3": 4}},
     "modem.addresses.agent2"),
    ("modem", {"addresses": {"floater": 1, "agent1": 2, "agent2": 255, "agent3": 4}},
     "modem.addresses.agent2"),
    ("modem", {"addresses": {"floater": 1, "agent1": 2}}, "modem.addresses"),
    ("modem", {"sound_speed_mps": -1.0}, "modem.sound_speed_mps"),
    ("modem", {"colour": "red"}, "modem.colour"),
    ("modem", {"status_poll_every": -1}, "modem.status_poll_every"),
    ("vehicle", {"timeout_ms": 50}, "vehicle.timeout_ms"),
    ("vehicle", {"heartbeat_s": 2.0}, "vehicle.heartbeat_s"),
    ("vehicle", {"baudrate": "fast"}, "vehicle.baudrate"),
    ("node", {"id": 7}, "node.id"),
    ("node", {"fleet": "no spaces"}, "node.fleet"),
    ("router", {"connect": ["192.168.4.1:7447"]}, "router.connect"),
    ("gps", {"driver": "serial", "port": "/dev/hsurf-gps"}, "gps.driver"),
    ("reconnect", {"initial_s": 0.0}, "reconnect.initial_s"),
])
def test_a_wrong_field_is_named(tmp_path: Path, section: str, fields: dict, named: str) -> None:
    d = _with(section, **fields)
    d[section] = {k: v for k, v in d[section].items() if v is not None}
    with pytest.raises(ConfigError) as e:
        load_node_config(_write(tmp_path, d), "agent")
    assert e.value.field == named


def test_micromodem_addresses_stop_at_127(tmp_path: Path) -> None:
    d = _with("modem", driver="micromodem",
              addresses={"floater": 1, "agent1": 2, "agent2": 3, "agent3": 200})
    with pytest.raises(ConfigError, match=r"1\.\.127"):
        load_node_config(_write(tmp_path, d), "agent")


def test_cli_exit_codes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = _write(tmp_path, AGENT)
    assert main(["agent", "--config", str(good), "--check"]) == 0
    out = capsys.readouterr().out
    assert "modem: s2c on /dev/hsurf-modem at 19200 baud, address 3" in out
    assert main(["floater", "--config", str(good), "--check"]) == 2
    assert "node.kind" in capsys.readouterr().err
    assert main(["agent", "--config", str(tmp_path / "missing.toml"), "--check"]) == 2
    bad = tmp_path / "bad.toml"
    bad.write_text("[modem]\ndriver = \n")
    assert main(["agent", "--config", str(bad), "--check"]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_systemd_units_run_the_documented_commands() -> None:
    units = ROOT / "deploy" / "systemd"
    want = {"hsurf-router.service": ["router", "--listen"],
            "hsurf-floater.service": ["floater", "--config", "/etc/hsurf/floater.toml"],
            "hsurf-agent@.service": ["agent", "--config", "/etc/hsurf/agent%i.toml"]}
    for name, args in want.items():
        cp = configparser.ConfigParser(interpolation=None, strict=False)
        cp.read(units / name)
        cmd = shlex.split(cp["Service"]["ExecStart"])
        assert cmd[0].endswith("/hsurf") and cmd[1:1 + len(args)] == args, (name, cmd)
        assert cp["Service"]["User"] == "hsurf"
        assert cp["Install"]["WantedBy"] == "multi-user.target"
    # The agent unit's command, with an instance filled in, is a valid command line.
    cp = configparser.ConfigParser(interpolation=None, strict=False)
    cp.read(units / "hsurf-agent@.service")
    cmd = shlex.split(cp["Service"]["ExecStartPre"].replace("%i", "2"))
    assert cmd[1:] == ["agent", "--config", "/etc/hsurf/agent2.toml", "--check"]
    r = subprocess.run([sys.executable, "-m", "hsurf.cli", "agent", "--config",
                        str(EXAMPLES / "agent2.toml"), "--check"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
