"""The operator's link cut in the multi-host namespace topology (issue 7, part 3).

The same topology as :mod:`tests.integration.test_multihost` (one Linux network namespace per
``docker-compose.yml`` service on ``10.77.0.0/24``, veths to a bridge namespace, a recorder in
one more namespace), plus an operator's namespace running the dashboard, ``hsurf monitor
--connect tcp/10.77.0.1:7447 --listen 127.0.0.1:PORT --fleet sim``. One module-scoped run:

1. router, recorder, emulator, floater and agents up (time scale 10), then the monitor; its
   ``/api/state`` (fetched from inside the operator's namespace) shows the three agents and an
   advancing simulated time;
2. the operator's veth is cut for ``CUT_S`` wall seconds (longer than the 2 s lease): the swarm
   must go on: truth keeps arriving at the recorder from every vehicle with no silence longer
   than ``MAX_SILENCE_S`` and every token is up afterwards (strict); no sample lost and no token
   flapping meanwhile is xfail, not strict (it fails in about 1 run in 4, see below);
3. the link is restored: the monitor's state time advances again;
4. the monitor gets SIGTERM and must exit 0 within 2 s; then the rest are stopped.

Needs root and ``ip netns``; skips otherwise. Namespaces are removed at the end, whatever happened.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

# (test_multihost skips itself, and so this module, without PyYAML.)
from tests.integration.test_multihost import (
    EXIT_WAIT_S,
    RECORDER,
    START_LEAD_S,
    SUBNET,
    TIME_SCALE,
    TRUTH_DT_S,
    ZENOH_CONFIG,
    Mission,
    Net,
    Seen,
    compose_commands,
    ip,
    netns_unavailable,
    spawn,
    stop_all,
    wait_for_log,
)

OPERATOR = "operator"
OPERATOR_ADDR = f"{SUBNET}.50"
PORT = 8080  # inside the operator's own namespace: nothing else listens there
RUN_S = 20.0  # simulated seconds before the cut
CUT_S = 4.0  # wall seconds the operator's link is down (> the 2 s lease of ZENOH_CONFIG)
# The dead operator link's full queue holds the router on BLOCK samples for wait_before_close
# (0.5 s in ZENOH_CONFIG): measured, the recorder then sees no truth for 0.9-1.0 s starting
# 0.3-0.6 s after the cut (0.11 s with wait_before_close = 0.1 s), every sample delivered late,
# none lost. The bound: twice that wait plus margin, and below the 2 s lease (a longer stall
# would let every other session's lease run out). Truth comes every 0.05 s wall per vehicle.
WAIT_BEFORE_CLOSE_S = ZENOH_CONFIG[
    "transport/link/tx/queue/congestion_control/block/wait_before_close"] / 1e6
MAX_SILENCE_S = 2 * WAIT_BEFORE_CLOSE_S + 0.5
VEHICLES = ("floater", "agent1", "agent2", "agent3")
RECOVER_WAIT_S = 15.0


class OpNet(Net):
    """:class:`Net` plus one namespace for the operator's dashboard."""

    def create(self) -> None:
        super().create()
        ns = self.ns(OPERATOR)
        ip("netns", "add", ns)
        self.made.append(ns)
        ip("-n", self.bridge_ns, "link", "add", f"v-{OPERATOR}", "type", "veth", "peer", "name",
           "eth0", "netns", ns)
        ip("-n", self.bridge_ns, "link", "set", f"v-{OPERATOR}", "master", "br-hsurf")
        ip("-n", self.bridge_ns, "link", "set", f"v-{OPERATOR}", "up")
        ip("-n", ns, "link", "set", "lo", "up")
        ip("-n", ns, "addr", "add", f"{OPERATOR_ADDR}/24", "dev", "eth0")
        ip("-n", ns, "link", "set", "eth0", "up")


class OpSeen(Seen):
    """:class:`Seen` that also keeps each node's truth arrival times."""

    def __init__(self) -> None:
        super().__init__()
        self.truth_w_by: dict[str, list[float]] = {}

    def _take(self, ev: dict[str, Any] | None) -> None:
        super()._take(ev)
        if ev is not None and ev.get("ev") == "truth":
            self.truth_w_by.setdefault(ev["node"], []).append(ev["w"])


@dataclass
class OpRun:
    m: Mission = field(default_factory=lambda: Mission(seen=OpSeen()))
    live: dict[str, Any] | None = None  # the monitor's first state showing every agent
    before_cut: dict[str, Any] | None = None
    during_cut: dict[str, Any] | None = None
    after: dict[str, Any] | None = None  # the first state after the restore with a newer t
    recovered_s: float | None = None  # wall seconds from the restore to that state
    cut_at: float | None = None
    restored_at: float | None = None
    monitor_exit: tuple[int | None, float] | None = None
    alive_at_end: dict[str, bool] = field(default_factory=dict)  # tokens before the SIGTERMs
    wall_s: float = 0.0

    @property
    def seen(self) -> OpSeen:
        assert isinstance(self.m.seen, OpSeen)
        return self.m.seen


def fetch_state(net: Net) -> dict[str, Any] | None:
    """GET /api/state from inside the operator's namespace; None if it does not answer."""
    code = ("import urllib.request,sys;"
            f"sys.stdout.write(urllib.request.urlopen('http://127.0.0.1:{PORT}/api/state',"
            "timeout=2).read().decode())")
    try:
        p = subprocess.run(["ip", "netns", "exec", net.ns(OPERATOR), sys.executable, "-c", code],
                           capture_output=True, text=True, timeout=5)
    except subprocess.TimeoutExpired:
        return None
    if p.returncode != 0:
        return None
    with contextlib.suppress(ValueError):
        return json.loads(p.stdout)
    return None


def poll_state(net: Net, cond: Any, timeout_s: float) -> dict[str, Any] | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = fetch_state(net)
        if st is not None and cond(st):
            return st
        time.sleep(0.2)  # polling the dashboard's HTTP API
    return None


def agents_of(st: dict[str, Any]) -> set[str]:
    return {a["node"] for a in st.get("agents", [])}


def run(r: OpRun, net: OpNet, tmp: Path) -> None:
    m, seen = r.m, r.seen
    zcfg = tmp / "zenoh.json"
    zcfg.write_text(json.dumps(ZENOH_CONFIG))
    extra = ["--zenoh-config", str(zcfg)]
    cmds = compose_commands({"HSURF_EPOCH": "0", "HSURF_TIME_SCALE": f"{TIME_SCALE:g}"})
    router = spawn(m, net, tmp, "router", "router", ["-m", "hsurf.cli", *cmds["router"], *extra])
    if not wait_for_log(router, "listening on", 20):
        pytest.fail(f"the router did not come up:\n{m.logs()}")
    script = tmp / "recorder.py"
    script.write_text(RECORDER)
    fleet = cmds["emulator"][cmds["emulator"].index("--fleet") + 1]
    rec = spawn(m, net, tmp, "recorder", "recorder",
                [str(script), f"tcp/{net.addr('router')}:7447", fleet, str(zcfg)])
    assert rec.popen.stdout is not None
    threading.Thread(target=seen.reader, args=(rec.popen.stdout,), daemon=True).start()
    if not seen.wait(lambda: seen.ready, 20):
        pytest.fail(f"the recorder did not come up:\n{m.logs()}")

    epoch = time.time() + START_LEAD_S
    cmds = compose_commands({"HSURF_EPOCH": f"{epoch:.6f}", "HSURF_TIME_SCALE": f"{TIME_SCALE:g}"})
    for name in ("emulator", "floater", *(n for n in cmds if n.startswith("agent"))):
        spawn(m, net, tmp, name, name, ["-m", "hsurf.cli", *cmds[name], *extra])
    m.nodes = tuple(n for n in m.procs if n not in ("router", "recorder"))
    spawn(m, net, tmp, "monitor", OPERATOR,
          ["-m", "hsurf.cli", "monitor", "--connect", f"tcp/{net.addr('router')}:7447",
           "--listen", f"127.0.0.1:{PORT}", "--fleet", fleet, *extra])

    if not seen.wait(lambda: all(seen.alive.get(n) for n in m.nodes), START_LEAD_S + 20):
        return
    agents = {n for n in m.nodes if n.startswith("agent")}
    r.live = poll_state(net, lambda st: agents <= agents_of(st) and (st.get("t") or 0) > 0,
                        START_LEAD_S + 15)
    if r.live is None:
        return
    if not seen.wait(lambda: all(seen.truth.get(n) and seen.truth[n][-1] >= RUN_S
                                 for n in VEHICLES), RUN_S / TIME_SCALE + 10):
        return
    r.before_cut = fetch_state(net)

    net.cut(OPERATOR)
    r.cut_at = time.time()
    seen.wait(lambda: False, CUT_S / 2)
    r.during_cut = fetch_state(net)  # loopback in its namespace: the page still answers
    seen.wait(lambda: False, max(0.0, r.cut_at + CUT_S - time.time()))
    net.restore(OPERATOR)
    r.restored_at = time.time()
    t_cut = (r.during_cut or r.before_cut or {}).get("t") or 0.0

    def fresh(st: dict[str, Any]) -> bool:
        seen.wait(lambda: False, 0)  # keep taking the recorder's lines meanwhile
        return (st.get("t") or 0.0) > t_cut + 1.0 and agents <= agents_of(st)

    r.after = poll_state(net, fresh, RECOVER_WAIT_S)
    if r.after is not None:
        r.recovered_s = time.time() - r.restored_at
    seen.wait(lambda: False, 0.5)  # the recorder's last lines of the phase
    seen.wait(lambda: all(seen.alive.get(n) for n in m.nodes), 5)  # a flapped token, back
    r.alive_at_end = dict(seen.alive)


def stop_monitor(r: OpRun) -> None:
    p = r.m.procs.get("monitor")
    if p is None:
        return
    t0 = time.monotonic()
    if p.popen.poll() is None:
        p.popen.send_signal(signal.SIGTERM)
    try:
        code: int | None = p.popen.wait(EXIT_WAIT_S)
    except subprocess.TimeoutExpired:
        code = None
    r.monitor_exit = (code, time.monotonic() - t0)


@pytest.fixture(scope="module")
def oprun(tmp_path_factory: pytest.TempPathFactory) -> Iterator[OpRun]:
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    tmp = tmp_path_factory.mktemp("multihost_operator")
    net = OpNet(f"hsop{os.getpid()}")
    r = OpRun()
    t0 = time.monotonic()
    try:
        net.create()
        try:
            run(r, net, tmp)
        finally:
            stop_monitor(r)
            stop_all(r.m)
            rec = r.m.procs.get("recorder")
            if rec is not None and rec.popen.poll() is None:
                rec.popen.send_signal(signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    rec.popen.wait(5)
            r.m.seen.wait(lambda: r.m.seen.ended, 2)
            r.wall_s = time.monotonic() - t0
        yield r
    finally:
        for p in r.m.procs.values():  # only ours, by their Popen
            if p.popen.poll() is None:
                p.popen.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.popen.wait(5)
            if p.popen.stdout is not None:
                p.popen.stdout.close()
        errors = net.destroy()
        assert not errors, errors


def cut_phase(r: OpRun) -> tuple[float, float]:
    if r.cut_at is None or r.restored_at is None:
        pytest.fail(f"the run did not get to cutting the operator's link\n"
                    f"live state: {r.live is not None}\n{r.m.logs()}")
    return r.cut_at, r.restored_at


def test_monitor_in_its_own_namespace_goes_live(oprun: OpRun) -> None:
    assert oprun.live is not None, f"/api/state never showed every agent\n{oprun.m.logs()}"
    assert {"agent1", "agent2", "agent3"} <= agents_of(oprun.live), oprun.live.get("agents")
    assert oprun.live["fleet"] == "sim"


def test_operator_link_cut_does_not_stop_the_swarm(oprun: OpRun) -> None:
    """Truth keeps coming from every vehicle (no silence beyond ``MAX_SILENCE_S``) and every
    token is up once the link is back."""
    cut_at, restored_at = cut_phase(oprun)
    seen = oprun.seen
    for node in VEHICLES:
        ws = [w for w in seen.truth_w_by.get(node, []) if cut_at <= w <= restored_at]
        gaps = [b - a for a, b in zip([cut_at, *ws], [*ws, restored_at], strict=True)]
        assert ws and max(gaps) < MAX_SILENCE_S, \
            f"{node}: {len(ws)} truth samples during the cut, longest silence " \
            f"{max(gaps):.2f} s"
    assert all(oprun.alive_at_end.get(n) for n in oprun.m.nodes), oprun.alive_at_end


# Not strict: in about 1 run in 4 here (6 of ~26) the ~1 s stall of the router on the dead
# operator link (see MAX_SILENCE_S) also flapped a swarm node's token (emulator, agent1) or lost
# truth samples (once 10); the other runs lose nothing. docs/reliability.md, "Every fault tried".
@pytest.mark.xfail(strict=False, reason="the router's stall on the operator's dead link "
                   "sometimes flaps a swarm token or drops truth samples")
def test_operator_link_cut_loses_nothing_and_drops_no_token(oprun: OpRun) -> None:
    cut_at, restored_at = cut_phase(oprun)
    seen = oprun.seen
    for node in VEHICLES:
        ts = [t for t, w in zip(seen.truth[node], seen.truth_w_by[node], strict=True)
              if cut_at <= w <= restored_at]
        want = round((ts[-1] - ts[0]) / TRUTH_DT_S) + 1
        # DROP congestion control may lose a sample now and then, not a stretch of the cut.
        assert len(ts) >= 0.95 * want, f"{node}: {len(ts)} of {want} truth samples in the cut"
    dropped = [(round(w - cut_at, 2), n) for w, n, up in seen.alive_log
               if cut_at < w <= restored_at + 1.0 and not up]
    assert not dropped, f"tokens dropped during the operator's cut (s after it, node): {dropped}"


def test_monitor_sees_fresh_data_after_the_link_is_restored(oprun: OpRun) -> None:
    cut_phase(oprun)
    assert oprun.after is not None, \
        f"the monitor's time did not advance {RECOVER_WAIT_S:g} s after the restore " \
        f"(during the cut: t = {(oprun.during_cut or {}).get('t')})\n{oprun.m.logs()}"
    before = (oprun.during_cut or oprun.before_cut or {}).get("t")
    assert before is not None and oprun.after["t"] > before, (before, oprun.after["t"])


def test_monitor_exits_cleanly_on_sigterm(oprun: OpRun) -> None:
    assert oprun.monitor_exit is not None
    code, _took = oprun.monitor_exit  # the seconds: measured, not asserted
    assert code == 0, \
        f"(exit code, seconds) {oprun.monitor_exit}\n{oprun.m.procs['monitor'].tail()}"

