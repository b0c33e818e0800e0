"""The water and every modem, as a discrete-event model with no I/O.

The emulator service hands every modem request of every node to :meth:`Medium.request` and calls
:meth:`Medium.advance` at :meth:`Medium.next_time`; the :class:`Output` records it gets back are
what it publishes on ``modem/<node>/rx/<kind>`` and ``modem/<node>/status`` at that time. Ground
truth comes in through two callbacks, ``position(node)`` and ``velocity(node)``, which are only
ever asked about the current time (:attr:`Medium.now`).

Physics
-------
* A transmission from ``s`` starting at ``ts`` with airtime ``a`` occupies ``s`` over
  ``[ts, ts + a]``: ``s`` cannot receive meanwhile (half duplex) and a new transmit request is
  rejected with ``status {state: "error", reason: "busy: transmitting"}``. Accepted transmissions
  report ``status busy`` at ``ts`` and ``status idle`` at ``ts + a``.
* It reaches every other node ``j`` over ``[ts + d/c, ts + a + d/c]``, ``d`` the true distance at
  ``ts``. Nodes farther than ``max_range_m`` hear nothing and are not disturbed by it.
* At the end of a reception it is lost when the receiver transmitted at any time during it (half
  duplex), when another reception overlapped it at that receiver (collision: both are lost), or
  at random with ``p = min(1, loss_base + loss_per_km * d / 1000)``. Intervals overlap when they
  share more than an instant, so a zero-airtime packet collides with nothing at its own instant.
* Ping: ``s`` pings ``dst`` (``ping_airtime_s``); when ``dst`` receives it, ``dst`` reports
  ``rx/ping`` and answers ``turnaround_s`` later with a ping answer (``ping_airtime_s``) carrying
  its reply payload (set by the ``reply`` request). When ``s`` receives the answer it reports
  ``rx/range`` with the two-way travel time ``(d_forward + d_back) / c``, each leg's distance taken
  between the sender's position when it sent and the receiver's position when it received;
  ``range_m = quantise(c * tt / 2 + noise)`` clipped at 0, and ``t`` is the instant ``dst``
  answered. If a leg is lost, or the answer comes after ``ping_timeout_s``, ``s`` reports
  ``rx/range {peer, timeout: true}`` at ``ts + ping_timeout_s`` and only then. A second ping
  before the first resolved is rejected (``busy: ping pending``); data may be sent meanwhile.
  With ``status_airtime_s`` (a modem that sends the status after its answer, as a Micro-Modem's
  mini-packet) an answer that carries a reply payload lasts that much longer.
  With ``status_gap_s`` the status starts that long after the answer (the pinged host's
  reaction; the water counts as held meanwhile) and with ``status_rx_latency_s`` the pinger's
  host has the range that long after the status ended (the modem's lines).
  With ``rx_latency_s`` / ``rx_latency_per_byte_s`` a received data packet reaches the host that
  much after its end (the modem's decoding and serial lines), still dated at its end.
  With ``tx_latency_s`` / ``tx_latency_per_byte_s`` (data) and ``ping_latency_s`` a requested
  packet starts in the water that long after the request (the host's lines to its modem first),
  the modem busy from the request; a cycle init of a given airtime (a poll) has none.
  During its turnaround a modem is committed to its answer and rejects transmit requests
  (``busy: answering ping``); a ping received while it is committed is not answered.
* Broadcasts are delivered to every node that receives them; unicasts only to ``dst`` (the others'
  receivers are still occupied and can suffer collisions). With ``doppler`` every delivered data
  packet carries ``doppler_mps``: the radial speed (positive when separating) from both nodes' true
  velocities at reception, plus noise, quantised.
* ``travel_time_s`` in ``rx/range`` is the *measured* two-way time, ``2 * range_m / c``, so that
  a consumer that recomputes a range from it gets the same noise and quantisation as a modem
  would give it, not the ground truth.

Randomness comes only from the ``rng`` given to :class:`Medium`: one uniform draw per addressed
reception (in event order), then one normal draw for range or Doppler noise where that noise is
non-zero. Same seed and same calls give identical outputs.

Profiles
--------
``paper`` -- the paper's simulator (Section 2.4, Table 3: "a delay and quantization of one second
  are incorporated into the estimation of ranging information for each AUV"): ``data_airtime_s``
  1.0 (one packet per agent per cycle, the Delphis V3 ~1 s packet time of Table 5),
  ``ping_airtime_s`` 0 and ``turnaround_s`` 0 (the paper models no ranging overhead), no loss, no
  quantum, no noise, no Doppler; ``max_range_m`` 2000 (Delphis V3 at sea, Table 5);
  if Doppler is switched on by override (``doppler = true``, for the ``doppler`` and ``fused``
  range rates), its noise is the pool's, 0.05 m/s with a 0.01 m/s resolution;
  ``ping_timeout_s`` ``2 * 2000 / 1500 + 0.5``. A ping plus a broadcast takes ``1 s + 2r/c``.
``pool`` -- the paper's pool tests: one agent is updated at about 0.625 Hz, a 1.6 s TDMA cycle
  that we split as ping 0.15 s + turnaround 0.1 s + answer 0.15 s + broadcast 1.0 s + 0.2 s
  scheduler guard (the split is our assumption; the total is the paper's). Range RMSE against the
  tracking system 0.2 m (Section 3.2) -> ``range_noise_std_m`` 0.2; ranging increment 4.7 cm
  (Table 5) -> ``range_quantum_m`` 0.047; no loss (ranging "generally continuous" in the pool);
  ``max_range_m`` 300 (a pool is tens of metres; anything beyond is surely out of the pool);
  Doppler on, noise 0.05 m/s, resolution 0.01 m/s (our assumption, no figure in the paper);
  ``ping_timeout_s`` ``2 * 300 / 1500 + 2 * 0.15 + 0.1 + 0.5`` = 1.3 s.
``field`` -- the paper's field tests: the update rate falls to 0.455 Hz with the same cycle
  (Section 4, "due to data loss in acoustic communication"). A range update needs three packets
  (ping, answer, broadcast), so ``(1 - l) ** 3 = 0.455 / 0.625`` gives ``loss_base`` 0.10, plus
  ``loss_per_km`` 0.05 for range dependence (our assumption); ``range_noise_std_m`` 0.3 (the paper
  reports more range fluctuation in the field), quantum 0.047, ``max_range_m`` 2000, Doppler noise
  0.08 m/s, resolution 0.01 m/s; ``ping_timeout_s`` ``2 * 2000 / 1500 + 2 * 0.15 + 0.1 + 0.5``.
  (The rate a scheduler really achieves also depends on how long it waits after a lost packet.)

Every preset can be overridden field by field with :func:`get_profile`.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.messages import (
    BroadcastEvent,
    Message,
    ModemStatus,
    PingEvent,
    RangeEvent,
    UnicastEvent,
)

MAX_PAYLOAD_BYTES = 64
"""Largest payload a modem accepts in one packet (Delphis V3, EvoLogics instant message)."""

REQUEST_KINDS = ("ping", "unicast", "broadcast", "reply")
OUTPUT_KINDS = ("range", "ping", "unicast", "broadcast", "status")

Vec = tuple[float, float]


class ChannelConfigError(ValueError):
    """A channel profile, profile name or override that is not allowed."""


# -- profiles ----------------------------------------------------------------------------------


def _positive(v: float) -> bool:
    return v > 0


def _non_negative(v: float) -> bool:
    return v >= 0


def _probability(v: float) -> bool:
    return 0 <= v <= 1


# field -> (predicate, what is allowed)
_FLOAT_RULES: dict[str, tuple[Callable[[float], bool], str]] = {
    "sound_speed_mps": (_positive, "a finite number > 0"),
    "ping_airtime_s": (_non_negative, "a finite number >= 0"),
    "data_airtime_s": (_non_negative, "a finite number >= 0"),
    "data_airtime_per_byte_s": (_non_negative, "a finite number >= 0"),
    "turnaround_s": (_non_negative, "a finite number >= 0"),
    "loss_base": (_probability, "a probability in [0, 1]"),
    "loss_per_km": (_non_negative, "a finite number >= 0 (probability per km)"),
    "max_range_m": (_positive, "a finite number > 0"),
    "range_quantum_m": (_non_negative, "a finite number >= 0 (0 = no quantisation)"),
    "range_noise_std_m": (_non_negative, "a finite number >= 0"),
    "doppler_noise_std_mps": (_non_negative, "a finite number >= 0"),
    "doppler_resolution_mps": (_non_negative, "a finite number >= 0 (0 = no quantisation)"),
    "ping_timeout_s": (_positive, "a finite number > 0"),
    "guard_s": (_non_negative, "a finite number >= 0"),
    "doppler_bias_std_mps": (_non_negative, "a finite number >= 0"),
    "water_sound_speed_mps": (_non_negative, "a finite number >= 0 (0 = sound_speed_mps)"),
    "doppler_corr_std_mps": (_non_negative, "a finite number >= 0"),
    "doppler_corr_tau_s": (_positive, "a finite number > 0"),
    "doppler_outlier_prob": (_probability, "a probability in [0, 1]"),
    "doppler_outlier_max_mps": (_non_negative, "a finite number >= 0"),
    "doppler_dropout_prob": (_probability, "a probability in [0, 1]"),
    "floater_wave_mps": (_non_negative, "a finite number >= 0"),
    "floater_wave_period_s": (_positive, "a finite number > 0"),
    "status_airtime_s": (_non_negative, "a finite number >= 0"),
    "rx_latency_s": (_non_negative, "a finite number >= 0"),
    "rx_latency_per_byte_s": (_non_negative, "a finite number >= 0"),
    "tx_latency_s": (_non_negative, "a finite number >= 0"),
    "tx_latency_per_byte_s": (_non_negative, "a finite number >= 0"),
    "ping_latency_s": (_non_negative, "a finite number >= 0"),
    "status_gap_s": (_non_negative, "a finite number >= 0"),
    "status_rx_latency_s": (_non_negative, "a finite number >= 0"),
}
_BOOL_FIELDS = ("doppler",)


@dataclass(frozen=True, kw_only=True)
class ChannelProfile:
    """Everything the emulator needs to know about the modems and the water. See module docs."""

    name: str
    sound_speed_mps: float = 1500.0
    ping_airtime_s: float
    data_airtime_s: float
    data_airtime_per_byte_s: float = 0.0
    turnaround_s: float
    loss_base: float
    loss_per_km: float
    max_range_m: float
    range_quantum_m: float
    range_noise_std_m: float
    doppler: bool
    doppler_noise_std_mps: float
    doppler_resolution_mps: float
    ping_timeout_s: float
    # The pause the Floater's scheduler leaves after each of its packets (TDMA guard). Not a
    # property of the water, but of how the paper's set-ups ran; the scenario can override it.
    guard_s: float = 0.05
    # Doppler as a real modem gives it (docs/channel.md, "Doppler errors"); all off by default.
    doppler_bias_std_mps: float = 0.0  # a fixed bias per link, drawn once (clock offsets)
    water_sound_speed_mps: float = 0.0  # the water's, for the Doppler conversion (0: exact)
    doppler_corr_std_mps: float = 0.0  # first-order Gauss-Markov noise per link: std ...
    doppler_corr_tau_s: float = 30.0  # ... and correlation time
    doppler_outlier_prob: float = 0.0  # a packet's Doppler is an outlier, uniform in +-max
    doppler_outlier_max_mps: float = 3.0
    doppler_dropout_prob: float = 0.0  # a delivered packet carries no Doppler
    floater_wave_mps: float = 0.0  # the Floater's transducer moves with the waves: amplitude
    floater_wave_period_s: float = 3.0  # ... and period (linear waves, pi H / T)
    # The airtime of an agent's status reply when its modem cannot carry it in the ping answer
    # and sends it right after, as a packet of its own (a Micro-Modem's 13-bit mini-packet: its
    # ping airtime). 0: the answer carries it (the paper's modem, the S2C's piggy-back message).
    # With a reply payload set, the answer lasts this much longer; the range is still dated at
    # the answer's start, and reported when the status has arrived.
    status_airtime_s: float = 0.0
    # From a data packet's end in the water to its delivery to the host: the modem's decoding
    # and the lines it prints on its serial port (a Micro-Modem's CACYC, CARXD and CACST), fixed
    # plus per payload byte. The event is still dated at the packet's end. 0: at once.
    rx_latency_s: float = 0.0
    rx_latency_per_byte_s: float = 0.0
    # From a host's request to the packet's start in the water: the lines the host and the
    # modem exchange first (a Micro-Modem's $CCCYC, $CACYC, $CADRQ and $CCTXD, two hex digits a
    # payload byte), fixed plus per payload byte; the modem is busy from the request. 0: at once.
    tx_latency_s: float = 0.0
    tx_latency_per_byte_s: float = 0.0
    ping_latency_s: float = 0.0  # the same for a ping (a Micro-Modem's $CCMPC line)
    # With status_airtime_s: from the end of the answer to the start of the status packet (the
    # pinged host's reaction: a Micro-Modem's $CAMPA line, its driver's wait, its $CCMUC line),
    # and from the status's end to the pinger's host having it ($CARXP and $CAMUA lines).
    status_gap_s: float = 0.0
    status_rx_latency_s: float = 0.0

    def __post_init__(self) -> None:
        for name in _FLOAT_RULES:  # accept ints for float fields, as TOML and CLIs give them
            v = getattr(self, name)
            if isinstance(v, int) and not isinstance(v, bool):
                object.__setattr__(self, name, float(v))
        self.validate()

    def _fail(self, name: str, value: Any, allowed: str) -> ChannelConfigError:
        return ChannelConfigError(
            f"channel profile {self.name!r}: {name} = {value!r} is not allowed: {allowed}"
        )

    def validate(self) -> None:
        """Raise :class:`ChannelConfigError` naming the first field that is not allowed."""
        if not isinstance(self.name, str) or not self.name:
            raise ChannelConfigError(
                f"channel profile name = {self.name!r} is not allowed: a non-empty string"
            )
        for name, (ok, allowed) in _FLOAT_RULES.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise self._fail(name, v, allowed)
            if not math.isfinite(v) or not ok(float(v)):
                raise self._fail(name, v, allowed)
        for name in _BOOL_FIELDS:
            v = getattr(self, name)
            if not isinstance(v, bool):
                raise self._fail(name, v, "true or false")
        shortest = 2 * self.ping_airtime_s + self.turnaround_s
        if self.ping_timeout_s <= shortest:
            raise self._fail(
                "ping_timeout_s",
                self.ping_timeout_s,
                f"more than 2 * ping_airtime_s + turnaround_s = {shortest:g} s "
                "(else no answer can ever arrive in time)",
            )

    def data_airtime(self, n_bytes: int) -> float:
        """Airtime of a data packet (unicast or broadcast) with ``n_bytes`` of payload."""
        return self.data_airtime_s + self.data_airtime_per_byte_s * n_bytes

    def loss_probability(self, distance_m: float) -> float:
        return min(1.0, self.loss_base + self.loss_per_km * distance_m / 1000.0)


PROFILE_FIELDS = tuple(f.name for f in dataclasses.fields(ChannelProfile))

PROFILES: dict[str, ChannelProfile] = {
    "paper": ChannelProfile(
        name="paper",
        ping_airtime_s=0.0,
        data_airtime_s=1.0,
        turnaround_s=0.0,
        loss_base=0.0,
        loss_per_km=0.0,
        max_range_m=2000.0,
        range_quantum_m=0.0,
        range_noise_std_m=0.0,
        doppler=False,
        doppler_noise_std_mps=0.05,  # used only if doppler is switched on: the pool's
        doppler_resolution_mps=0.01,
        ping_timeout_s=2 * 2000.0 / 1500.0 + 0.5,
    ),
    "pool": ChannelProfile(
        name="pool",
        ping_airtime_s=0.15,
        data_airtime_s=1.0,
        turnaround_s=0.1,
        loss_base=0.0,
        loss_per_km=0.0,
        max_range_m=300.0,
        range_quantum_m=0.047,
        range_noise_std_m=0.2,
        doppler=True,
        doppler_noise_std_mps=0.05,
        doppler_resolution_mps=0.01,
        ping_timeout_s=2 * 300.0 / 1500.0 + 2 * 0.15 + 0.1 + 0.5,
        guard_s=0.2,
    ),
    "field": ChannelProfile(
        name="field",
        ping_airtime_s=0.15,
        data_airtime_s=1.0,
        turnaround_s=0.1,
        loss_base=0.10,
        loss_per_km=0.05,
        max_range_m=2000.0,
        range_quantum_m=0.047,
        range_noise_std_m=0.3,
        doppler=True,
        doppler_noise_std_mps=0.08,
        doppler_resolution_mps=0.01,
        ping_timeout_s=2 * 2000.0 / 1500.0 + 2 * 0.15 + 0.1 + 0.5,
        guard_s=0.2,
    ),
}


# A Doppler as the modems give it (docs/channel.md): the sources of each number.
# * resolution 0.1 m/s, range +-3 m/s: the WHOI Micro-Modem's $CACST Doppler field (Goby3
#   src/acomms/protobuf/mm_driver.proto, ReceiveStatistics.doppler: min -3, max 3, precision 1;
#   the logged real sentence there reads -1.2).
# * sound speed: the modem converts the Doppler shift with its configured sound speed
#   (``sound_speed_mps``, 1500 m/s); the water's follows Medwin's formula (as in RDI's ADCP
#   manual, appendix C): 10 degC, salinity 30, 1 m: 1483.8 m/s, so every Doppler speed reads
#   1.1 % high. (The same error scales the ranges; that is not modelled: it scales the map.)
# * the Floater's transducer moves with the waves: horizontal orbital velocity pi H / T at the
#   surface (linear, deep-water waves), H = 0.2 m, T = 3 s (a light chop): 0.21 m/s.
# * per-link bias 0.02 m/s (std): a clock offset of eps between the two modems reads as c eps of
#   radial speed, 1500 m/s x 13 ppm; a crystal's +-20 ppm is typical, a TCXO's +-2 ppm. Our
#   assumption within that range, not a published modem figure.
# * correlated noise 0.03 m/s over 30 s, outliers 2 %, dropouts 5 %: our assumptions (no
#   published figure found), to exercise the estimator; white noise and resolution as the base.
MODEM_DOPPLER: dict[str, Any] = {
    "doppler": True, "doppler_resolution_mps": 0.1, "doppler_noise_std_mps": 0.05,
    "doppler_bias_std_mps": 0.02, "water_sound_speed_mps": 1483.8,
    "doppler_corr_std_mps": 0.03, "doppler_corr_tau_s": 30.0,
    "doppler_outlier_prob": 0.02, "doppler_outlier_max_mps": 3.0, "doppler_dropout_prob": 0.05,
    "floater_wave_mps": 0.21, "floater_wave_period_s": 3.0,
}
PROFILES["paper-modem-doppler"] = dataclasses.replace(
    PROFILES["paper"], name="paper-modem-doppler", **MODEM_DOPPLER)
PROFILES["field-modem-doppler"] = dataclasses.replace(
    PROFILES["field"], name="field-modem-doppler", **MODEM_DOPPLER)


def get_profile(name: str, **overrides: Any) -> ChannelProfile:
    """The preset ``name`` with ``overrides`` applied, validated."""
    base = PROFILES.get(name)
    if base is None:
        raise ChannelConfigError(
            f"channel profile {name!r} unknown: allowed {', '.join(sorted(PROFILES))}"
        )
    unknown = sorted(set(overrides) - set(PROFILE_FIELDS))
    if unknown:
        raise ChannelConfigError(
            f"channel profile {name!r}: unknown field(s) {', '.join(unknown)}; "
            f"allowed {', '.join(PROFILE_FIELDS)}"
        )
    return dataclasses.replace(base, **overrides)


# -- medium ------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Output:
    """``message`` to publish on ``modem/<node>/rx/<kind>`` (or ``modem/<node>/status``) now."""

    node: str
    kind: str
    message: Message


@dataclass(slots=True, eq=False)
class _Exchange:
    """One ranging ping from ``src`` to ``dst``."""

    src: str
    dst: str
    start: float
    resolved: bool = False
    d_forward: float = 0.0


@dataclass(slots=True, eq=False)
class _Tx:
    src: str
    kind: str  # "ping" | "answer" | "unicast" | "broadcast"
    dst: str | None
    payload: bytes
    start: float
    end: float
    src_pos: Vec
    exchange: _Exchange | None = None


@dataclass(slots=True, eq=False)
class _Rx:
    tx: _Tx
    node: str
    start: float
    end: float
    distance_m: float  # at the start of the transmission
    addressed: bool


@dataclass(slots=True, eq=False)
class _Modem:
    tx_until: float = -math.inf
    answer_until: float = -math.inf  # committed to a ping answer (turnaround + its airtime)
    reply: bytes = b""
    exchange: _Exchange | None = None  # own ping awaiting its answer
    txs: list[tuple[float, float]] = field(default_factory=list)
    rxs: list[_Rx] = field(default_factory=list)


BEACON = "floater"  # the node whose transducer moves with the waves (floater_wave_mps)


def _quantise(x: float, q: float) -> float:
    return x if q <= 0 else math.floor(x / q + 0.5) * q


_COUNTERS = (
    "transmissions",
    "delivered",
    "lost_random",
    "lost_range",
    "collisions",
    "half_duplex",
    "busy_rejects",
    "bad_requests",
    "timeouts",
    "late_answers",
    "answers_skipped",
)

_PRUNE_AT = 8  # small: _fate scans every kept interval of a modem


class Medium:
    """Discrete-event model of the water and every modem.

    The caller (the emulator service) calls :meth:`request` when a node's host asks its modem
    something, and :meth:`advance` at ``now == next_time()``. ``position(node)`` and
    ``velocity(node)`` must give the true (x, y) position and ground velocity at the current time,
    :attr:`now`; they are only called during ``request`` and ``advance``. Times never go back.
    """

    def __init__(
        self,
        profile: ChannelProfile,
        nodes: list[str],
        rng: np.random.Generator,
        position: Callable[[str], tuple[float, float]],
        velocity: Callable[[str], tuple[float, float]],
        faults: Any = None,
        *,
        max_payload_bytes: int = MAX_PAYLOAD_BYTES,
        positions: Callable[[], dict[str, tuple[float, float]]] | None = None,
    ) -> None:
        profile.validate()
        if not nodes:
            raise ValueError("Medium needs at least one node")
        if len(set(nodes)) != len(nodes):
            raise ValueError(f"duplicate node names in {nodes!r}")
        self.profile = profile
        self.nodes = list(nodes)
        self._rng = rng
        self._position = position
        self._velocity = velocity
        # Optional: every node's position at once, the same values as ``position`` (a
        # transmission needs all of them: one call instead of one per node).
        self._positions = positions
        self._modems = {n: _Modem() for n in self.nodes}
        self._events: list[tuple[float, int, str, Any]] = []
        self._seq = 0
        self._now = -math.inf
        # A modem whose packets hold more (the Micro-Modem's multi-frame packets) raises it.
        self.max_payload_bytes = max_payload_bytes
        self._max_airtime = max(profile.ping_airtime_s + profile.status_airtime_s,
                                profile.data_airtime(max_payload_bytes))
        self.counters: dict[str, int] = dict.fromkeys(_COUNTERS, 0)
        self._links: dict[tuple[str, str], list[float]] = {}  # Doppler: [bias, ar, t_last]
        self._doppler_rng: np.random.Generator | None = None
        self._wave: tuple[float, float] | None = None  # Floater wave: (direction, phase)
        # Injected faults (acoustic_channel_emulator/faults.py FaultPlan), None: none.
        self.faults = faults

    # -- public API ----------------------------------------------------------------------------

    @property
    def now(self) -> float:
        """The time being processed (the last ``advance``/``request`` time, or an event's)."""
        return self._now

    def next_time(self) -> float | None:
        """Time of the next internal event, or None when nothing is in flight."""
        ev = self._events
        while ev and ev[0][2] == "timeout" and ev[0][3].resolved:
            heapq.heappop(ev)  # a ping that was answered: its timeout is cancelled
        return ev[0][0] if ev else None

    def advance(self, t: float) -> list[Output]:
        """Process every internal event with time <= ``t`` in time order (ties: insertion)."""
        self._set_time(t)
        out: list[Output] = []
        while (nt := self.next_time()) is not None and nt <= t:
            et, _, kind, obj = heapq.heappop(self._events)
            self._now = et
            if kind == "arrival":
                self._on_arrival(obj, out)
            elif kind == "tx_end":
                out.append(Output(obj, "status", ModemStatus(state="idle", t=et)))
            elif kind == "answer":
                self._on_answer(obj, out)
            elif kind == "timeout":
                self._on_timeout(obj, out)
            elif kind == "deliver":
                out.append(obj)
            elif kind == "start":  # a request's packet after the host's lines (tx_latency_s)
                self._transmit(et, *obj)
        self._now = t
        return out

    def request(
        self,
        t: float,
        node: str,
        kind: str,
        dst: str | None = None,
        payload: bytes = b"",
        timeout_s: float | None = None,
        airtime_s: float | None = None,
    ) -> list[Output]:
        """A host's request to ``node``'s modem at time ``t``.

        ``timeout_s`` sets this ping's listen window (as a host configures a real modem's ping
        timeout); None uses the profile's ``ping_timeout_s``.
        ``kind``: ``ping`` (to ``dst``), ``unicast`` (``payload`` to ``dst``), ``broadcast``
        (``payload``) or ``reply`` (the payload this modem attaches to its ping answers; no
        airtime). Events due at or before ``t`` are processed first and their outputs lead the
        returned list. Bad requests (oversized payload, missing ``dst``, ``dst`` the node itself)
        and busy modems give a ``status error`` output; an unknown ``node`` or ``kind`` is a
        programming error (:class:`ValueError`).
        """
        if node not in self._modems:
            raise ValueError(f"node {node!r} unknown: the medium has {self.nodes}")
        if kind not in REQUEST_KINDS:
            raise ValueError(f"request kind {kind!r} unknown: allowed {REQUEST_KINDS}")
        out = self.advance(t)
        out.extend(self._request(t, node, kind, dst, bytes(payload), timeout_s, airtime_s))
        return out

    def reply_of(self, node: str) -> bytes:
        """The payload ``node``'s host gave its modem to attach to its answers (``reply``)."""
        return self._modems[node].reply

    def abandon_ping(self, t: float, node: str) -> list[Output]:
        """``node``'s host gave up its pending ping (a modem told to ping again stops listening
        for the old answer): no timeout is reported for it, a late answer is ignored."""
        out = self.advance(t)
        m = self._modems[node]
        if m.exchange is not None:
            m.exchange.resolved = True
            m.exchange = None
            self.counters["timeouts"] += 1
        return out

    # -- requests ------------------------------------------------------------------------------

    def _error(self, t: float, node: str, reason: str, counter: str) -> list[Output]:
        self.counters[counter] += 1
        return [Output(node, "status", ModemStatus(state="error", t=t, reason=reason))]

    def _request(
        self, t: float, node: str, kind: str, dst: str | None, payload: bytes,
        timeout_s: float | None = None, airtime_s: float | None = None,
    ) -> list[Output]:
        m = self._modems[node]
        if len(payload) > self.max_payload_bytes:
            return self._error(
                t,
                node,
                f"bad request: {kind} payload of {len(payload)} bytes exceeds "
                f"{self.max_payload_bytes}",
                "bad_requests",
            )
        if kind == "reply":
            m.reply = payload
            return []
        if kind in ("ping", "unicast"):
            if not dst:
                return self._error(t, node, f"bad request: {kind} needs dst", "bad_requests")
            if dst == node:
                return self._error(
                    t, node, f"bad request: {kind} to itself ({node})", "bad_requests"
                )
        if t < m.tx_until:
            return self._error(t, node, "busy: transmitting", "busy_rejects")
        if t < m.answer_until:
            return self._error(t, node, "busy: answering ping", "busy_rejects")
        exchange: _Exchange | None = None
        p = self.profile
        if kind == "ping":
            if m.exchange is not None:
                return self._error(t, node, "busy: ping pending", "busy_rejects")
            assert dst is not None
            exchange = _Exchange(src=node, dst=dst, start=t)
            m.exchange = exchange
            wait = p.ping_timeout_s if timeout_s is None else max(0.0, timeout_s)
            self._schedule(t + wait, "timeout", exchange)
            airtime = p.ping_airtime_s
            payload = b""
            lag = p.ping_latency_s
        else:
            # A packet of the modem's own frames (not a cycle init of a given airtime) waits
            # for the host's lines first.
            lag = (p.tx_latency_s + p.tx_latency_per_byte_s * len(payload)
                   if airtime_s is None else 0.0)
            airtime = (p.data_airtime(len(payload)) if airtime_s is None
                       else max(0.0, airtime_s))
            if kind == "broadcast":
                dst = None
        out = [Output(node, "status", ModemStatus(state="busy", t=t, reason=f"tx {kind}"))]
        if lag > 0:
            m.tx_until = t + lag + airtime  # busy from the request on
            self._schedule(t + lag, "start", (node, kind, dst, payload, airtime, exchange))
        else:
            self._transmit(t, node, kind, dst, payload, airtime, exchange)
        return out

    # -- internals -----------------------------------------------------------------------------

    def _set_time(self, t: float) -> None:
        if not math.isfinite(t):
            raise ValueError(f"time {t!r} is not finite")
        if t < self._now:
            raise ValueError(f"time went backwards: {t!r} < {self._now!r}")
        self._now = t

    def _schedule(self, t: float, kind: str, obj: Any) -> None:
        heapq.heappush(self._events, (t, self._seq, kind, obj))
        self._seq += 1

    def _pos(self, node: str) -> Vec:
        x, y = self._position(node)
        return (float(x), float(y))

    def _prune(self, m: _Modem) -> None:
        horizon = self._now - self._max_airtime - 1.0
        if len(m.txs) > _PRUNE_AT:
            m.txs = [iv for iv in m.txs if iv[1] >= horizon]
        if len(m.rxs) > _PRUNE_AT:
            m.rxs = [rx for rx in m.rxs if rx.end >= horizon]

    def _transmit(
        self,
        t: float,
        src: str,
        kind: str,
        dst: str | None,
        payload: bytes,
        airtime: float,
        exchange: _Exchange | None,
    ) -> None:
        p = self.profile
        m = self._modems[src]
        end = t + airtime
        m.tx_until = end
        m.txs.append((t, end))
        self._prune(m)
        self._max_airtime = max(self._max_airtime, airtime)
        self.counters["transmissions"] += 1
        allpos = self._positions() if self._positions is not None else None
        src_pos = self._pos(src) if allpos is None else allpos[src]
        tx = _Tx(src, kind, dst, payload, t, end, src_pos, exchange)
        self._schedule(end, "tx_end", src)
        for j in self.nodes:
            if j == src:
                continue
            pj = self._pos(j) if allpos is None else allpos[j]
            d = math.hypot(pj[0] - src_pos[0], pj[1] - src_pos[1])
            addressed = dst is None or j == dst
            if d > p.max_range_m:
                if addressed:
                    self.counters["lost_range"] += 1
                continue
            delay = d / p.sound_speed_mps
            rx = _Rx(tx, j, t + delay, end + delay, d, addressed)
            self._modems[j].rxs.append(rx)  # heard by j: it can collide with j's receptions
            if addressed:
                # Only an addressed reception has a fate to decide at its end. Another node's
                # (a ping or an answer overheard) is only an interval in j's list, pruned with
                # the rest; as an event of its own it made an instant at which nothing happens
                # (with N agents, N - 2 of them per ping and per answer).
                self._schedule(rx.end, "arrival", rx)

    def _fate(self, rx: _Rx) -> str | None:
        """Why ``rx`` is lost (a counter name), or None when it is received."""
        m = self._modems[rx.node]
        draw = float(self._rng.random())  # one draw per addressed reception, always
        # Two intervals overlap when each starts before the other ends (inlined: this scan
        # runs at every reception).
        start, end, tx = rx.start, rx.end, rx.tx
        for a, b in m.txs:
            if start < b and a < end:
                return "half_duplex"
        for other in m.rxs:
            if other.tx is not tx and start < other.end and other.start < end:
                return "collisions"
        p_loss = self.profile.loss_probability(rx.distance_m)
        if self.faults is not None:
            if self.faults.muted(self._now, rx.node) or self.faults.muted(self._now, rx.tx.src):
                self.faults.counters["fault_muted"] += 1
                return "lost_random"
            p_fault = self.faults.loss_probability(self._now, rx.tx.src, rx.node, p_loss)
            if p_loss <= draw < p_fault:
                self.faults.counters["fault_lost"] += 1
            p_loss = p_fault
        if draw < p_loss:
            return "lost_random"
        return None

    def _on_arrival(self, rx: _Rx, out: list[Output]) -> None:
        m = self._modems[rx.node]
        lost = self._fate(rx)  # (only addressed receptions are scheduled: _transmit)
        if lost is None:
            self.counters["delivered"] += 1
            self._deliver(rx, out)
        else:
            self.counters[lost] += 1
        self._prune(m)

    def _deliver(self, rx: _Rx, out: list[Output]) -> None:
        tx, node, now, p = rx.tx, rx.node, self._now, self.profile
        m = self._modems[node]
        if tx.kind == "ping":
            if now < m.answer_until or now < m.tx_until:
                self.counters["answers_skipped"] += 1
                return
            assert tx.exchange is not None
            pr = self._pos(node)
            tx.exchange.d_forward = math.hypot(pr[0] - tx.src_pos[0], pr[1] - tx.src_pos[1])
            m.answer_until = now + p.turnaround_s + p.ping_airtime_s + (
                p.status_airtime_s + (p.status_gap_s if p.status_airtime_s else 0.0)
                if m.reply else 0.0)
            out.append(Output(node, "ping", PingEvent(src=tx.src, t=now)))
            self._schedule(now + p.turnaround_s, "answer", (node, tx.exchange))
        elif tx.kind == "answer":
            ex = tx.exchange
            assert ex is not None
            if ex.resolved or m.exchange is not ex:
                self.counters["late_answers"] += 1
                return
            pr = self._pos(node)
            d_back = math.hypot(pr[0] - tx.src_pos[0], pr[1] - tx.src_pos[1])
            c = p.sound_speed_mps
            travel = (ex.d_forward + d_back) / c
            r = c * travel / 2
            if p.range_noise_std_m > 0:
                r += float(self._rng.normal(0.0, p.range_noise_std_m))
            if self.faults is not None:
                r += self.faults.range_offset(self._now, ex.dst)
            r = max(0.0, _quantise(r, p.range_quantum_m))
            ex.resolved = True
            m.exchange = None
            msg = RangeEvent(
                peer=ex.dst,
                t=tx.start,
                range_m=r,
                travel_time_s=2 * r / c,
                payload=tx.payload or None,
            )
            if tx.payload and p.status_airtime_s and p.status_rx_latency_s > 0:
                # the status packet's lines at the pinger's host come first
                self._schedule(now + p.status_rx_latency_s, "deliver", Output(node, "range", msg))
            else:
                out.append(Output(node, "range", msg))
        else:
            doppler = self._doppler(rx) if p.doppler else None
            if tx.kind == "unicast":
                ev: Message = UnicastEvent(
                    src=tx.src, payload=tx.payload, t=now, doppler_mps=doppler
                )
            else:
                ev = BroadcastEvent(src=tx.src, payload=tx.payload, t=now, doppler_mps=doppler)
            lag = p.rx_latency_s + p.rx_latency_per_byte_s * len(tx.payload)
            if lag > 0:  # the host has it once the modem has decoded and printed it
                self._schedule(now + lag, "deliver", Output(node, tx.kind, ev))
            else:
                out.append(Output(node, tx.kind, ev))

    def _doppler(self, rx: _Rx) -> float | None:
        p = self.profile
        pr = self._pos(rx.node)
        dx, dy = pr[0] - rx.tx.src_pos[0], pr[1] - rx.tx.src_pos[1]
        dist = math.hypot(dx, dy)
        radial = 0.0
        if dist > 0:
            vr = self._floater_wave(rx.node, self._velocity(rx.node), rx)
            vs = self._floater_wave(rx.tx.src, self._velocity(rx.tx.src), rx)
            radial = ((vr[0] - vs[0]) * dx + (vr[1] - vs[1]) * dy) / dist
        if p.doppler_noise_std_mps > 0:
            radial += float(self._rng.normal(0.0, p.doppler_noise_std_mps))
        if self._modem_errors():
            return self._modem_doppler(rx, radial)
        return _quantise(radial, p.doppler_resolution_mps)

    def _modem_errors(self) -> bool:
        p = self.profile
        return bool(p.doppler_bias_std_mps or p.water_sound_speed_mps or p.doppler_corr_std_mps
                    or p.doppler_outlier_prob or p.doppler_dropout_prob or p.floater_wave_mps)

    def _drng(self) -> np.random.Generator:
        """The Doppler errors' own generator (drawn from the medium's once, on first use, so
        that a profile without them keeps every other draw as it was)."""
        if self._doppler_rng is None:
            self._doppler_rng = np.random.default_rng(int(self._rng.integers(2**63)))
        return self._doppler_rng

    def _floater_wave(self, node: str, v: tuple[float, float], rx: _Rx) -> tuple[float, float]:
        """The Floater's transducer velocity with the waves' orbital motion, averaged over the
        packet (the modem measures the Doppler over its whole airtime)."""
        p = self.profile
        if node != BEACON or p.floater_wave_mps <= 0:
            return v
        if self._wave is None:
            g = self._drng()
            self._wave = (float(g.uniform(0, 2 * math.pi)), float(g.uniform(0, 2 * math.pi)))
        direction, phase = self._wave
        w = 2 * math.pi / p.floater_wave_period_s
        t1, t0 = rx.end, rx.start
        span = max(t1 - t0, 1e-9)
        mean = (math.sin(w * t1 + phase) - math.sin(w * t0 + phase)) / (w * span)
        u = p.floater_wave_mps * mean
        return v[0] + u * math.cos(direction), v[1] + u * math.sin(direction)

    def _modem_doppler(self, rx: _Rx, radial: float) -> float | None:
        p, g = self.profile, self._drng()
        if p.doppler_dropout_prob and float(g.random()) < p.doppler_dropout_prob:
            self.counters["doppler_dropouts"] = self.counters.get("doppler_dropouts", 0) + 1
            return None
        link = self._links.get((rx.tx.src, rx.node))
        if link is None:
            link = [float(g.normal(0.0, p.doppler_bias_std_mps)) if p.doppler_bias_std_mps
                    else 0.0, 0.0, rx.end]
            if p.doppler_corr_std_mps:
                link[1] = float(g.normal(0.0, p.doppler_corr_std_mps))
            self._links[(rx.tx.src, rx.node)] = link
        if p.doppler_corr_std_mps:  # first-order Gauss-Markov, exact discretisation
            a = math.exp(-max(0.0, rx.end - link[2]) / p.doppler_corr_tau_s)
            link[1] = a * link[1] + math.sqrt(1 - a * a) * float(
                g.normal(0.0, p.doppler_corr_std_mps))
        link[2] = rx.end
        if p.water_sound_speed_mps:  # the modem converts the shift with its own c
            radial *= p.sound_speed_mps / p.water_sound_speed_mps
        value = radial + link[0] + link[1]
        if p.doppler_outlier_prob and float(g.random()) < p.doppler_outlier_prob:
            self.counters["doppler_outliers"] = self.counters.get("doppler_outliers", 0) + 1
            value = float(g.uniform(-p.doppler_outlier_max_mps, p.doppler_outlier_max_mps))
        lim = p.doppler_outlier_max_mps or math.inf
        return _quantise(max(-lim, min(lim, value)), p.doppler_resolution_mps)

    def _on_answer(self, obj: tuple[str, _Exchange], out: list[Output]) -> None:
        node, ex = obj
        m = self._modems[node]
        now = self._now
        out.append(
            Output(node, "status", ModemStatus(state="busy", t=now, reason="answering ping"))
        )
        p = self.profile
        # A modem that sends the status after its answer (status_airtime_s) holds the water
        # that much longer; the pinger has the range once both are in.
        airtime = p.ping_airtime_s + (
            p.status_airtime_s + (p.status_gap_s if p.status_airtime_s else 0.0)
            if m.reply else 0.0)
        self._transmit(now, node, "answer", ex.src, m.reply, airtime, ex)

    def _on_timeout(self, ex: _Exchange, out: list[Output]) -> None:
        if ex.resolved:
            return
        ex.resolved = True
        m = self._modems[ex.src]
        if m.exchange is ex:
            m.exchange = None
        self.counters["timeouts"] += 1
        out.append(Output(ex.src, "range", RangeEvent(peer=ex.dst, t=self._now, timeout=True)))
