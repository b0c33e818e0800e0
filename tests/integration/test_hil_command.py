"""An operator's command confirmed as applied by every agent over the serial modems.

``hsurf sim --hil``: the real serial drivers on ptys. Neither modem's ping answer carries the
agent's status by itself: over the Micro-Modem it follows the answer as a mini-packet, over the
S2C it rides the acknowledgement as a piggy-back message (``docs/drivers.md``); without them
the Floater could only say ``sent``, never ``applied``.
"""

from __future__ import annotations

import asyncio
import json
import threading
from pathlib import Path
from typing import Any

import pytest

from common import messages as m
from common.config import load
from common.keys import Keys
from hsurf.launcher import connect_endpoint, run_distributed


@pytest.mark.parametrize("modem", ["micromodem", "s2c"])
def test_an_operator_command_is_confirmed_over_the_serial_modems(tmp_path: Path,
                                                                  modem: str) -> None:
    cfg = load(None, {"agents": 2, "duration_s": 40.0, "fleet": "hc", "output.figure": False})
    keys = Keys(cfg.fleet)
    result: dict[str, Any] = {}

    async def operate(endpoint: str, creds: dict[str, Any]) -> None:
        from common.zenoh_bus import ZenohBus

        bus = await ZenohBus.open(mode="client", connect=[endpoint], config_json=creds)
        try:
            acks = bus.subscribe(keys.operator_ack())
            cmd = m.OperatorCommand(t=0.0, op="start", request_id="hil-start").encode()
            while True:
                if "accepted" not in result:  # until the Floater has it (subscriptions settle)
                    bus.put(keys.operator_command(), cmd)
                s = await acks.get_timeout(1.0)
                if s is None:
                    continue
                ack = m.decode(m.OperatorAck, s.payload)
                if ack.request_id != "hil-start":
                    continue
                result.setdefault("states", []).append(dict(ack.agents))
                result["accepted"] = ack.accepted
                if ack.agents and all(v == "applied" for v in ack.agents.values()):
                    result["applied"] = ack.agents
                    return
        finally:
            await bus.close()

    def ready(launcher: Any) -> None:
        endpoint = connect_endpoint(launcher.listen)
        creds = json.loads(launcher.zenoh_files["operator"].read_text())

        def run() -> None:
            try:
                asyncio.run(asyncio.wait_for(operate(endpoint, creds), 120.0))
            except Exception as e:  # reported by the assertion below
                result["error"] = repr(e)

        t = threading.Thread(target=run, name="operator", daemon=True)
        t.start()
        result["thread"] = t

    # Scale 2, as the other HIL test: pty and process latency count in simulated time.
    met = run_distributed(cfg, tmp_path, time_scale=2.0, start_delay_s=15.0, hil=modem,
                          ready=ready)
    result["thread"].join(30.0)
    assert met["distributed"]["hil"] == modem
    assert result.get("accepted") is True, result
    assert result.get("applied") == {"agent1": "applied", "agent2": "applied"}, result
    # It went through the states a real command goes through, ending confirmed.
    assert any("sent" in s.values() for s in result["states"]), result["states"]
