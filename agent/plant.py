"""Simulated vehicle plant: the paper's planar AUV model (Eqs. 12-15, Table 2), vectorised.

State per vehicle ``j``: position ``x`` (north, m), ``y`` (east, m), heading ``psi`` (compass,
rad, clockwise from north, kept in [0, 2pi)), surge ``u`` and sway ``v`` (m/s, body axes).
Commands: surge force ``f_x`` (N) and an absolute heading command (rad).

One step of length ``dt`` (explicit Euler, in the paper's order):

1. Eq. 12: the heading slews towards the command at the constant rate ``heading_rate_rad_s``
   along the shorter way round and lands exactly on it once within ``rate * dt``.
2. Eq. 13: forces from the *previous* velocities,
   ``F_u = f_x - X_uu u|u| - X_u u``, ``F_v = - Y_vv v|v| - Y_v v``.
3. Eq. 14: ``u += F_u / m dt``, ``v += F_v / m dt``.
4. Eq. 15 (as printed, with the updated velocities and heading, which makes sway positive to
   port): ``x += (u cos psi + v sin psi) dt``, ``y += (u sin psi - v cos psi) dt``, plus the
   uniform current ``(current_x_mps, current_y_mps)`` (a ground-frame drift, it does not enter
   the hydrodynamic drag), plus an optional wave disturbance (below).

Waves (beyond the paper, optional; the field tests "experienced weak underwater currents and
small waves", section 4): one long-crested linear wave train travelling towards compass
``wave_direction_rad`` with period ``T`` adds its horizontal orbital velocity at the vehicle's
depth, ``U_w cos(omega t - k s)`` along the travel direction, ``omega = 2 pi / T``, deep-water
``k = omega^2 / g``, ``s`` the position along the travel direction. ``U_w =
wave_velocity_mps`` is the amplitude at depth (``a omega exp(-k z)`` for a wave of amplitude
``a``: 0.1 m at 3 s and 1 m depth gives about 0.13 m/s). Like the current it is a ground-frame
drift: it moves the vehicle back and forth by ``U_w / omega`` and makes the instantaneous radial
speed (and every Doppler sample) oscillate, which is what breaks Eq. 5's constant-speed
assumption; because the phase follows the vehicle, a passive vehicle also creeps along with the
waves (below the Stokes drift ``U_w^2 k / omega``, 4 mm/s in the example). Off by default (``U_w =
0``).

This is simulation ground truth: it goes to the acoustic channel emulator only, never to an
agent's controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.angles import wrap_2pi

__all__ = ["Plant", "PlantParams", "steady_surge", "terminal_surge_speed"]

FloatArray = NDArray[np.float64]


_TWO_PI = 2.0 * math.pi
_SCALAR_MAX_N = 16  # up to this many vehicles, advance() integrates in plain floats


@dataclass(frozen=True)
class PlantParams:
    """Plant parameters. Hydrodynamic coefficients from Table 2.

    ``mass_kg`` (dry plus added mass, Eq. 14) is not given in the paper: we chose 8 kg, i.e. a
    4 kg dry vehicle plus roughly as much added mass in surge. It only sets the acceleration time
    constant (about 2.8 s at the 0.34 m/s cruise of f_x = 0.5 N), not the terminal speed.
    ``heading_rate_rad_s`` (Eq. 12's constant slew rate) is not given either: 30 deg/s chosen.
    """

    mass_kg: float = 8.0
    x_u: float = 0.1
    x_uu: float = 4.04
    y_v: float = 0.1
    y_vv: float = 20.0
    heading_rate_rad_s: float = math.radians(30.0)
    current_x_mps: float = 0.0
    current_y_mps: float = 0.0
    dt_s: float = 0.1
    wave_velocity_mps: float = 0.0
    wave_period_s: float = 4.0
    wave_direction_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("mass_kg", "heading_rate_rad_s", "dt_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"PlantParams.{name} = {value!r} invalid: must be finite and > 0")
        for name in ("x_u", "x_uu", "y_v", "y_vv"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"PlantParams.{name} = {value!r} invalid: must be finite and >= 0")
        for name in ("current_x_mps", "current_y_mps", "wave_direction_rad"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"PlantParams.{name} = {value!r} invalid: must be finite")
        if not (math.isfinite(self.wave_velocity_mps) and self.wave_velocity_mps >= 0.0):
            raise ValueError(f"PlantParams.wave_velocity_mps = {self.wave_velocity_mps!r} "
                             "invalid: must be finite and >= 0")
        if not (math.isfinite(self.wave_period_s) and self.wave_period_s > 0.0):
            raise ValueError(f"PlantParams.wave_period_s = {self.wave_period_s!r} invalid: must "
                             "be finite and > 0")


def steady_surge(x_u: float, x_uu: float, f_x: float) -> float:
    """Steady surge speed for a constant force: solves ``X_uu u|u| + X_u u = f_x`` (Eq. 13 = 0)."""
    f = abs(f_x)
    if x_uu == 0.0:
        u = f / x_u if x_u > 0.0 else math.inf
    else:
        u = (-x_u + math.sqrt(x_u**2 + 4.0 * x_uu * f)) / (2.0 * x_uu)
    return math.copysign(u, f_x)


def terminal_surge_speed(params: PlantParams, surge_n: float) -> float:
    """:func:`steady_surge` of the plant's hull."""
    return steady_surge(params.x_u, params.x_uu, surge_n)


def _array(name: str, value: ArrayLike, n: int | None) -> FloatArray:
    arr = np.array(value, dtype=np.float64, ndmin=1)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} has length {arr.shape[0]}, expected {n} (same as x)")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


_STATE_ATTRS = {n: (f"_{n}_l", f"_{n}_a") for n in ("x", "y", "psi", "u", "v")}


def _state(name: str) -> property:
    """A state array of :class:`Plant` (``x``, ``y``, ``psi``, ``u``, ``v``) that the scalar
    integration may hold as a list of floats instead: the array is made from it when first read
    (then it is the state again, so writes into it count), and ``Plant.values`` reads the list
    without making one. Converting to and from numpy was most of a few vehicles' step."""
    arr, lst = f"_{name}_a", f"_{name}_l"

    def get(self: Plant) -> FloatArray:
        a = getattr(self, arr)
        if a is None:
            a = np.array(getattr(self, lst))
            setattr(self, arr, a)
            setattr(self, lst, None)
        return a

    def set_(self: Plant, value: FloatArray) -> None:
        setattr(self, arr, value)
        setattr(self, lst, None)

    return property(get, set_)


class Plant:
    """N vehicles integrated together. Arrays are public and may be read (and, with care, set)."""

    x = _state("x")
    y = _state("y")
    psi = _state("psi")
    u = _state("u")
    v = _state("v")

    def __init__(
        self,
        params: PlantParams,
        x: ArrayLike,
        y: ArrayLike,
        psi: ArrayLike,
        u: ArrayLike | None = None,
        v: ArrayLike | None = None,
    ) -> None:
        self.params = params
        # The state as Python lists after a float-path step (the arrays made only if read).
        self._x_l: list[float] | None = None
        self._y_l: list[float] | None = None
        self._psi_l: list[float] | None = None
        self._u_l: list[float] | None = None
        self._v_l: list[float] | None = None
        self.x = _array("x", x, None)
        n = self.x.shape[0]
        self.y = _array("y", y, n)
        self.psi = wrap_2pi(_array("psi", psi, n))
        self.u = np.zeros(n) if u is None else _array("u", u, n)
        self.v = np.zeros(n) if v is None else _array("v", v, n)
        self.surge_n = np.zeros(n)  # f_x, Eq. 13
        self.heading_cmd = self.psi.copy()  # hold the initial heading until commanded
        self.t = 0.0  # time integrated so far (s)

    @property
    def n(self) -> int:
        return int(self.surge_n.shape[0])

    def values(self, name: str) -> list[float]:
        """State ``name`` (``x``, ``y``, ``psi``, ``u``, ``v``) as Python floats: the same
        numbers as ``getattr(plant, name).tolist()``, without making the array."""
        lst_name, arr_name = _STATE_ATTRS[name]
        lst = getattr(self, lst_name)
        if lst is not None:
            return lst
        return getattr(self, arr_name).tolist()

    def set_command(self, i: int, surge_n: float, heading_cmd_rad: float) -> None:
        """Command vehicle ``i``: surge force (N) and absolute compass heading (rad)."""
        if not (math.isfinite(surge_n) and math.isfinite(heading_cmd_rad)):
            raise ValueError(
                f"command for vehicle {i} must be finite: surge_n={surge_n!r}, "
                f"heading_cmd_rad={heading_cmd_rad!r}"
            )
        self.surge_n[i] = surge_n
        self.heading_cmd[i] = wrap_2pi(float(heading_cmd_rad))

    def step(self, dt: float) -> None:
        """One explicit Euler step of Eqs. 12-15 (see the module docstring for the order)."""
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt = {dt!r} invalid: must be finite and >= 0")
        if dt == 0.0:
            return
        p = self.params
        # Eq. 12: constant-rate slew the shorter way, landing exactly on the command.
        max_turn = p.heading_rate_rad_s * dt
        # (-pi, pi] error; np.mod is the hot path here, so the generic helpers are inlined.
        err = math.pi - np.mod(math.pi - (self.heading_cmd - self.psi), _TWO_PI)
        arrived = np.abs(err) <= max_turn
        slewed = np.mod(self.psi + np.clip(err, -max_turn, max_turn), _TWO_PI)
        self.psi = np.where(arrived, self.heading_cmd, slewed)
        # Eq. 13: forces from the previous velocities.
        f_u = self.surge_n - p.x_uu * self.u * np.abs(self.u) - p.x_u * self.u
        f_v = -p.y_vv * self.v * np.abs(self.v) - p.y_v * self.v
        # Eq. 14
        self.u = self.u + f_u / p.mass_kg * dt
        self.v = self.v + f_v / p.mass_kg * dt
        # Eq. 15 (+ uniform current)
        vx, vy = self.ground_velocity()
        self.x = self.x + vx * dt
        self.y = self.y + vy * dt
        self.t += dt

    def advance(self, dt_total: float) -> None:
        """Integrate ``dt_total`` seconds in sub-steps of at most ``params.dt_s``.

        All sub-steps are ``dt_s`` except the last, which takes the remainder, so any time can be
        reached exactly (``advance(1.0)`` with ``dt_s = 0.05`` is 20 steps of 0.05 s).
        """
        if not (math.isfinite(dt_total) and dt_total >= 0.0):
            raise ValueError(f"dt_total = {dt_total!r} invalid: must be finite and >= 0")
        if dt_total == 0.0:
            return
        h = self.params.dt_s
        n_steps = max(1, math.ceil(dt_total / h - 1e-9))
        steps = [h] * (n_steps - 1) + [dt_total - (n_steps - 1) * h]
        if self.n <= _SCALAR_MAX_N and self.params.wave_velocity_mps == 0.0:
            self._advance_scalar(steps)  # (it has no wave term: waves take step())
            return
        for dt in steps:
            self.step(dt)

    def _advance_scalar(self, steps: list[float]) -> None:
        """The same Euler steps as :meth:`step`, one vehicle at a time in plain floats: for a few
        vehicles numpy's per-call overhead dominates (about 3x slower here)."""
        p = self.params
        rate, x_u, x_uu, y_v, y_vv, m = (p.heading_rate_rad_s, p.x_u, p.x_uu, p.y_v, p.y_vv,
                                         p.mass_kg)
        cx, cy = p.current_x_mps, p.current_y_mps
        pi, tau = math.pi, _TWO_PI
        values = self.values
        # copies: the loop below writes into them
        psis, us, vs = list(values("psi")), list(values("u")), list(values("v"))
        xs, ys = list(values("x")), list(values("y"))
        cmds, fxs = self.heading_cmd.tolist(), self.surge_n.tolist()
        cos, sin = math.cos, math.sin
        for i in range(self.n):
            psi, u, v, x, y, cmd, f_x = psis[i], us[i], vs[i], xs[i], ys[i], cmds[i], fxs[i]
            psi_cs, c, s = None, 0.0, 0.0
            for dt in steps:
                if dt <= 0.0:
                    continue
                # The same arithmetic as step(); what cannot change is skipped: the slew once
                # on the command (err = 0), the sway once zero (no force acts on it: it stays
                # 0.0), cos and sin while the heading holds.
                if psi != cmd:
                    max_turn = rate * dt
                    err = pi - (pi - (cmd - psi)) % tau  # Eq. 12, (-pi, pi]
                    if abs(err) <= max_turn:
                        psi = cmd
                    else:
                        psi = (psi + (max_turn if err > 0 else -max_turn)) % tau
                u += (f_x - x_uu * u * abs(u) - x_u * u) / m * dt  # Eqs. 13-14
                if psi != psi_cs:
                    c, s, psi_cs = cos(psi), sin(psi), psi
                if v != 0.0:
                    v += (-y_vv * v * abs(v) - y_v * v) / m * dt
                    x += (u * c + v * s + cx) * dt  # Eq. 15
                    y += (u * s - v * c + cy) * dt
                else:
                    x += (u * c + cx) * dt
                    y += (u * s + cy) * dt
            psis[i], us[i], vs[i], xs[i], ys[i] = psi, u, v, x, y
        # Held as lists: the arrays are made only if read (_state).
        self._psi_a = self._u_a = self._v_a = self._x_a = self._y_a = None
        self._psi_l, self._u_l, self._v_l, self._x_l, self._y_l = psis, us, vs, xs, ys
        self.t += sum(d for d in steps if d > 0.0)

    def ground_velocity(self) -> tuple[FloatArray, FloatArray]:
        """(vx north, vy east) in m/s over ground: Eq. 15's body-to-world map plus the current."""
        c, s = np.cos(self.psi), np.sin(self.psi)
        vx = self.u * c + self.v * s + self.params.current_x_mps
        vy = self.u * s - self.v * c + self.params.current_y_mps
        p = self.params
        if p.wave_velocity_mps > 0.0:
            omega = _TWO_PI / p.wave_period_s
            k = omega * omega / 9.81  # deep water
            cb, sb = math.cos(p.wave_direction_rad), math.sin(p.wave_direction_rad)
            w = p.wave_velocity_mps * np.cos(omega * self.t - k * (self.x * cb + self.y * sb))
            vx = vx + w * cb
            vy = vy + w * sb
        return vx, vy
