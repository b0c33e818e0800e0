"""What an agent receives and does in the Doppler range rate: ``hsurf run`` against a recorded
HIL run (``hil_micromodem_doppler.py --record``), per agent.

For each agent: broadcasts received, how many carry a Doppler, the Doppler's error against the
true radial speed at the broadcast's ``t`` (truth: positions differenced), its quantisation,
the broadcast's ``t`` against the agent's action (telemetry ``t``: the reception latency),
the heading the vehicle link reports against the truth (its lag), and the controller's range
against the true distance.

    python benchmarks/doppler_timeline.py --mcap OUT/hil-1/try0/bus.mcap --seed 1 \\
        --range-rate doppler --shape circle:30 --duration 1000
"""

from __future__ import annotations

import argparse
import math
import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from common.config import load
from common.keys import Keys
from hsurf.hil import modem_scenario

Series = dict[str, dict[str, list[tuple[float, ...]]]]


def _empty() -> Series:
    return defaultdict(lambda: defaultdict(list))


def _take(out: Series, key: str, d: dict[str, Any], now: float | None) -> None:
    parts = key.split("/")
    # hsurf/<fleet>/modem/<node>/rx/broadcast, .../telemetry/<node>/controller,
    # .../vehicle/<node>/state, .../sim/truth/<node>
    if parts[2] == "modem" and parts[-2:] == ["rx", "broadcast"]:
        dop = d.get("doppler_mps")
        out[parts[3]]["rx"].append((d["t"], math.nan if dop is None else dop,
                                    math.nan if now is None else now))
    elif parts[2] == "telemetry" and parts[-1] == "controller":
        out[parts[3]]["tel"].append((d["t"], _f(d.get("range_m")), _f(d.get("range_rate_mps")),
                                     _f(d.get("range_age_s"))))
    elif parts[2] == "vehicle" and parts[-1] == "state":
        out[parts[3]]["state"].append((d["t"], d["heading_rad"]))
    elif parts[2] == "sim" and parts[3] == "truth":
        out[parts[4]]["truth"].append((d["t"], d["x"], d["y"], d["psi"]))


def _f(v: Any) -> float:
    return math.nan if v is None else float(v)


def from_mcap(path: Path) -> Series:
    from hsurf.recording import read_mcap

    out = _empty()
    for r in read_mcap(path):
        if "t" in r.data:
            _take(out, r.topic, r.data, None)
    return out


def in_process(cfg: Any) -> Series:
    """``hsurf run`` of ``cfg`` (lockstep order) with a subscriber on the keys read here
    (an observer changes nothing in lockstep order: tests/test_observers.py)."""
    import asyncio

    from common import messages as m
    from common.bus import BusClosed
    from common.clock import VirtualClock, run_on
    from hsurf.simulation import Swarm
    from hsurf.simulation import in_process as make

    loop, bus = make("lockstep")
    clock = VirtualClock(loop)
    swarm = Swarm.build(cfg, bus, clock, truth_on_bus=True)
    keys = Keys(cfg.fleet)
    out = _empty()
    subs = [bus.subscribe(k) for k in (f"{keys.prefix}/modem/*/rx/broadcast",
                                       f"{keys.prefix}/telemetry/*/controller",
                                       f"{keys.prefix}/vehicle/*/state",
                                       keys.sim_truth_all())]
    classes = {"broadcast": m.BroadcastEvent, "controller": m.AgentTelemetry,
               "state": m.VehicleState}

    async def watch(sub: Any) -> None:
        try:
            async for s in sub:
                leaf = s.key.rsplit("/", 1)[1]
                cls = classes.get(leaf, m.Truth)
                msg = m.take(cls, s, s.key)
                _take(out, s.key, {f: getattr(msg, f) for f in msg.__dataclass_fields__},
                      clock.now())
        except BusClosed:
            pass

    async def main() -> None:
        tasks = [asyncio.create_task(watch(s)) for s in subs]
        await swarm.run(cfg.duration_s)
        for s in subs:
            s.close()
        await asyncio.gather(*tasks, return_exceptions=True)

    run_on(loop, main())
    return out


def _interp_angle(t: np.ndarray, tt: np.ndarray, psi: np.ndarray) -> np.ndarray:
    un = np.unwrap(psi)
    return np.interp(t, tt, un)


def summary(s: Series, agent: str) -> dict[str, float]:
    tr = np.array(s[agent]["truth"], dtype=float)
    fl = np.array(s["floater"]["truth"], dtype=float)
    tr = tr[np.argsort(tr[:, 0], kind="stable")]
    fl = fl[np.argsort(fl[:, 0], kind="stable")]
    rx = np.array(s[agent]["rx"], dtype=float).reshape(-1, 3)
    tel = np.array(s[agent]["tel"], dtype=float).reshape(-1, 4)
    st = np.array(s[agent]["state"], dtype=float).reshape(-1, 2)
    t = rx[:, 0]

    def pos(arr: np.ndarray, tq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.interp(tq, arr[:, 0], arr[:, 1]), np.interp(tq, arr[:, 0], arr[:, 2])

    h = 0.25
    xa, ya = pos(tr, t)
    xb, yb = pos(tr, t - h)
    xc, yc = pos(tr, t + h)
    vx, vy = (xc - xb) / (2 * h), (yc - yb) / (2 * h)
    fx, fy = pos(fl, t)
    dx, dy = xa - fx, ya - fy
    dist = np.hypot(dx, dy)
    radial = (vx * dx + vy * dy) / np.maximum(dist, 1e-9)
    dop = rx[:, 1]
    ok = np.isfinite(dop)
    err = dop[ok] - radial[ok]
    out: dict[str, float] = {
        "broadcasts": float(len(rx)), "with_doppler": float(ok.sum()),
        "dop_err_mean": float(err.mean()) if len(err) else math.nan,
        "dop_err_std": float(err.std()) if len(err) else math.nan,
        "dop_zero_frac": float(np.mean(dop[ok] == 0.0)) if ok.any() else math.nan,
        "dop_abs_mean": float(np.mean(np.abs(dop[ok]))) if ok.any() else math.nan,
        "radial_abs_mean": float(np.mean(np.abs(radial))) if len(radial) else math.nan,
        "rx_gap_med": float(np.median(np.diff(t))) if len(t) > 1 else math.nan,
    }
    if np.isfinite(rx[:, 2]).any():
        out["rx_host_lag_med"] = float(np.nanmedian(rx[:, 2] - t))
    # the agent's action after each broadcast: its telemetry's t less the broadcast's t
    if len(tel) and len(rx):
        idx = np.searchsorted(t, tel[:, 0], side="right") - 1
        good = idx >= 0
        lag = tel[good, 0] - t[idx[good]]
        out["act_lag_med"] = float(np.median(lag))
        out["act_lag_p90"] = float(np.quantile(lag, 0.9))
        out["telemetry"] = float(len(tel))
        # range the controller used against the true distance at the telemetry's t
        ax, ay = pos(tr, tel[:, 0])
        bx, by = pos(fl, tel[:, 0])
        rerr = tel[:, 1] - np.hypot(ax - bx, ay - by)
        rerr = rerr[np.isfinite(rerr)]
        out["range_err_mean"] = float(rerr.mean())
        out["range_err_std"] = float(rerr.std())
        out["range_age_med"] = float(np.nanmedian(tel[:, 3]))
    if len(st):
        truth_psi = _interp_angle(st[:, 0], tr[:, 0], tr[:, 3])
        e = (st[:, 1] - truth_psi + math.pi) % (2 * math.pi) - math.pi
        out["state_rate_hz"] = float(len(st) / max(st[-1, 0] - st[0, 0], 1e-9))
        out["heading_err_deg_mean"] = float(np.degrees(e.mean()))
        out["heading_err_deg_rms"] = float(np.degrees(np.sqrt(np.mean(e * e))))
        best, lag_best = math.inf, 0.0
        for lag in np.arange(-0.5, 0.501, 0.02):
            tp = _interp_angle(st[:, 0] - lag, tr[:, 0], tr[:, 3])
            ee = (st[:, 1] - tp + math.pi) % (2 * math.pi) - math.pi
            v = float(np.mean(ee * ee))
            if v < best:
                best, lag_best = v, float(lag)
        out["heading_lag_s"] = lag_best
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mcap", default=None, help="a recorded HIL run")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--range-rate", default="doppler")
    ap.add_argument("--shape", default="circle:30")
    ap.add_argument("--duration", type=float, default=1000.0)
    ap.add_argument("--profile", default="pool")
    a = ap.parse_args()
    cfg = modem_scenario(load(None, {"agents": 3, "duration_s": a.duration, "profile": a.profile,
                                     "range_rate": a.range_rate, "shape": a.shape,
                                     "seed": a.seed}), "micromodem")
    runs = {"run": in_process(cfg)}
    if a.mcap:
        runs["hil"] = from_mcap(Path(a.mcap))
    agents = sorted(k for k in runs["run"] if k.startswith("agent"))
    rows: dict[str, dict[str, list[float]]] = {}
    for name, s in runs.items():
        for ag in agents:
            for k, v in summary(s, ag).items():
                rows.setdefault(k, {}).setdefault(name, []).append(v)
    print(f"{'':22s}" + "".join(f"{n + ' ' + ag[-1]:>10s}" for n in runs for ag in agents))
    for k, by in rows.items():
        print(f"{k:22s}" + "".join(f"{v:10.4g}" for n in runs for v in by.get(n, [])))
    for n in runs:
        print(n, {k: round(statistics.mean(by[n]), 4) for k, by in rows.items() if n in by})


if __name__ == "__main__":
    main()
