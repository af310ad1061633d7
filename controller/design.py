"""Gain design for the outer loop, with its margins checked *after* discretisation.

The loop the design is for: every camera frame (period ``dt``, 30 Hz) the sensor measures the joint,
the filter estimates it, the law adds a correction ``C(z)·e`` to the feed-forward command. Between
the image being taken and the command acting lie the camera's latency, the computing time and the
servo's dead time: all of it is one transport delay ``L`` in front of the servo's lag. The feedback
path therefore sees

    P(z) = exact ZOH equivalent of gain·e^{−Ls}/(tau·s + 1)      (``ServoPlant.discrete``)
    C(z) = c2d(Kp + Ki/s + Kd·s/(Tf·s + 1), dt, "zoh")             (what ``law.py`` runs)

and the margins are those of ``C(z)·P(z)``, from ``control.stability_margins`` on the discrete
loop — the zero-order hold and the delay both cost phase that a continuous design would not see.
Gains come from :func:`design_pid` (the largest integral gain that keeps a target phase and gain
margin) or are given and checked; a design below the stated bounds is refused with
:class:`DesignError`.

python-control 0.10 has no ``pid`` helper; the controller is built from ``control.tf('s')``.
python-control is imported inside the functions that design (it costs ~1.5 s of a start): a
:class:`Design` read back from ``controller.design_cache`` carries its figures without it, and
makes its transfer functions only when they are asked for. The law's discrete parts
(:func:`pid_discrete_parts`) are closed-form numpy, tested equal to ``control.c2d``'s.
"""

from __future__ import annotations

import copy
import functools
import math
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from controller.plant import ServoPlant

if TYPE_CHECKING:
    import control

# Bounds below which a design is refused (classical robustness floor), and the targets the
# automatic design aims for (margin for model error: tau, dead time and latency are estimates).
PM_MIN_DEG = 45.0
GM_MIN_DB = 6.0
PM_TARGET_DEG = 60.0
GM_TARGET_DB = 10.0


class DesignError(ValueError):
    """A controller design is unstable or its margins are below the bounds; exit status 2."""

    exit_code = 2


@dataclass
class Design:
    """A discrete PI(D) design for one joint and its margins after discretisation.

    Attributes:
        joint: joint name.
        kp (rad/rad), ki (1/s), kd (s), tf (s): continuous gains ``Kp + Ki/s + Kd·s/(Tf·s+1)``.
        dt: loop period, s.  loop_delay: total transport delay in the loop, s.
        gm_db, pm_deg: gain margin (dB; inf when the phase never crosses −180°), phase margin (°).
        wcg, wcp: phase- and gain-crossover frequencies, rad/s.
        closed_loop_poles: poles of ``L/(1+L)`` (all inside the unit circle for a stable loop).
        servo: the plant designed for; extra_delay: the loop's delay besides its dead time, s.

    Properties ``controller`` (``C(z)``), ``plant`` (``P(z)``) and ``loop`` (``C(z)·P(z)``):
    python-control transfer functions at ``dt``, made on first use where the design was read
    from the cache.
    """

    joint: str
    kp: float
    ki: float
    kd: float
    tf: float
    dt: float
    loop_delay: float
    gm_db: float = math.nan
    pm_deg: float = math.nan
    wcg: float = math.nan
    wcp: float = math.nan
    closed_loop_poles: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    bounds: dict = field(default_factory=dict)
    servo: ServoPlant | None = field(default=None, repr=False)
    extra_delay: float = 0.0
    _tf: dict = field(default_factory=dict, repr=False, compare=False)

    def _transfer(self, which: str) -> control.TransferFunction:
        if not self._tf:
            self._tf.update(evaluate(self.servo, self.dt, self.extra_delay, self.kp, self.ki, self.kd, self.tf)._tf)
        return self._tf[which]

    @property
    def controller(self) -> control.TransferFunction:
        return self._transfer("controller")

    @property
    def plant(self) -> control.TransferFunction:
        return self._transfer("plant")

    @property
    def loop(self) -> control.TransferFunction:
        return self._transfer("loop")

    @property
    def stable(self) -> bool:
        return bool(np.all(np.abs(self.closed_loop_poles) < 1.0))

    def summary(self) -> dict:
        """Plain figures (for JSON, logs and docs)."""
        return {"kp": self.kp, "ki": self.ki, "kd": self.kd, "tf": self.tf, "dt": self.dt,
                "loop_delay": self.loop_delay, "gm_db": self.gm_db, "pm_deg": self.pm_deg,
                "wcp": self.wcp, "wcg": self.wcg, "stable": self.stable,
                "max_pole": float(np.max(np.abs(self.closed_loop_poles))) if len(self.closed_loop_poles) else 0.0,
                "bounds": dict(self.bounds)}

    def check(self, pm_min: float = PM_MIN_DEG, gm_min_db: float = GM_MIN_DB) -> "Design":
        """Raise :class:`DesignError` unless the discrete loop is stable with PM ≥ ``pm_min`` (°)
        and GM ≥ ``gm_min_db`` (dB)."""
        self.bounds = {"pm_min_deg": pm_min, "gm_min_db": gm_min_db}
        what = (f"joint {self.joint!r}: Kp={self.kp:.3g}, Ki={self.ki:.3g}/s, Kd={self.kd:.3g}s at "
                f"dt={self.dt * 1e3:.1f} ms with {self.loop_delay * 1e3:.0f} ms loop delay")
        if not self.stable:
            raise DesignError(f"{what}: the discretised closed loop is unstable "
                              f"(largest pole |z| = {np.max(np.abs(self.closed_loop_poles)):.3f}); lower the gains")
        if not self.pm_deg >= pm_min or not self.gm_db >= gm_min_db:
            raise DesignError(f"{what}: margins after discretisation GM = {self.gm_db:.1f} dB, PM = {self.pm_deg:.1f}° "
                              f"are below the bounds GM ≥ {gm_min_db} dB, PM ≥ {pm_min}°; lower the gains "
                              "or shorten the loop delay")
        return self


def pid_continuous(kp: float, ki: float, kd: float = 0.0, tf: float = 0.01) -> control.TransferFunction:
    """``Kp + Ki/s + Kd·s/(Tf·s + 1)`` built from ``control.tf('s')``."""
    import control

    s = control.tf("s")
    c = kp + 0 * s
    if ki:
        c = c + ki / s
    if kd:
        c = c + kd * s / (tf * s + 1)
    return control.minreal(c, verbose=False) if (ki or kd) else c


def pid_discrete_parts(kp: float, ki: float, kd: float, tf: float, dt: float) -> dict:
    """The discrete controller as the law runs it: each part's exact ZOH equivalent at ``dt`` (s),
    closed form, in the state-space realisation ``control.c2d(control.ss(...), dt, "zoh")`` gives
    (tested equal to it to 1e-12).

    Returns ``{"kp", "i": (a, b, c) | None, "d": (a, b, c, d) | None}`` for ``x⁺ = a·x + b·e``,
    ``y = c·x (+ d·e)``: the integral part ``Ki/s`` is ``(1, dt, Ki)``; the derivative part
    ``Kd·s/(Tf·s+1) = Kd/Tf − (Kd/Tf²)/(s + 1/Tf)``, with ``a = e^{−dt/Tf}``, is
    ``(a, Tf·(1 − a), −Kd/Tf², Kd/Tf)``.
    """
    out: dict = {"kp": float(kp), "i": None, "d": None}
    if ki:
        out["i"] = (1.0, float(dt), float(ki))
    if kd:
        a = math.exp(-dt / tf)
        out["d"] = (a, -tf * math.expm1(-dt / tf), -kd / tf ** 2, kd / tf)
    return out


def evaluate(plant: ServoPlant, dt: float, loop_delay: float, kp: float, ki: float,
             kd: float = 0.0, tf: float = 0.01) -> Design:
    """The discrete loop of these gains and its margins (no check; see :meth:`Design.check`).

    ``loop_delay`` (s) is the delay *besides* the plant's dead time: the camera's latency plus the
    computing time from image to command.
    """
    import control

    Pz = plant.discrete(dt, loop_delay)
    s = control.tf("s")
    Cz = control.c2d(kp + 0 * s, dt, "zoh") if not (ki or kd) else control.c2d(pid_continuous(kp, ki, kd, tf), dt, "zoh")
    Lz = Cz * Pz
    with warnings.catch_warnings():  # the 'frd' fallback and its divisions at z = 1 are expected here
        warnings.simplefilter("ignore")
        gm, pm, _sm, wcg, wcp, _wms = control.stability_margins(Lz)
    gm_db = 20 * math.log10(gm) if gm and math.isfinite(gm) and gm > 0 else math.inf
    cl = control.feedback(Lz, 1)
    poles = np.asarray(control.poles(cl))
    return Design(joint=plant.name, kp=float(kp), ki=float(ki), kd=float(kd), tf=float(tf), dt=float(dt),
                  loop_delay=float(plant.dead_time + loop_delay), servo=plant, extra_delay=float(loop_delay),
                  _tf={"controller": Cz, "plant": Pz, "loop": Lz},
                  gm_db=float(gm_db), pm_deg=float(pm) if pm is not None and math.isfinite(pm) else math.inf,
                  wcg=float(wcg) if wcg is not None else math.nan, wcp=float(wcp) if wcp is not None else math.nan,
                  closed_loop_poles=poles)


def _ok(d: Design, pm: float, gm_db: float) -> bool:
    return d.stable and d.pm_deg >= pm and d.gm_db >= gm_db


def _loop_poly(plant_z: control.TransferFunction, kp: float, ki: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator of C(z)·P(z) for the PI ``kp + ki·dt/(z − 1)`` (ZOH of Ki/s)."""
    import control

    num_p, den_p = (np.atleast_1d(np.squeeze(x)) for x in control.tfdata(plant_z))
    num_c, den_c = np.array([kp, ki * dt - kp]), np.array([1.0, -1.0])
    return np.polymul(num_c, num_p), np.polymul(den_c, den_p)


def _quick_ok(plant_z, kp: float, ki: float, dt: float, pm: float, gm_db: float, n: int = 1500) -> bool:
    """The search's screen: margins of the discrete PI loop on a dense frequency grid (numpy),
    and closed-loop poles from the characteristic polynomial. The chosen design is then
    evaluated with ``control.stability_margins`` (``evaluate``)."""
    num, den = _loop_poly(plant_z, kp, ki, dt)
    char = np.polyadd(den, num)
    if np.max(np.abs(np.roots(char))) >= 1.0:
        return False
    w = np.geomspace(1e-3, math.pi / dt, n)
    z = np.exp(1j * w * dt)
    L = np.polyval(num, z) / np.polyval(den, z)
    mag, ph = np.abs(L), np.unwrap(np.angle(L))
    # phase margin at every gain crossover, gain margin at every −180° (mod 360°) crossing
    for i in np.flatnonzero((mag[:-1] - 1) * (mag[1:] - 1) <= 0):
        if math.degrees(ph[i]) + 180.0 - 360.0 * math.floor((math.degrees(ph[i]) + 180.0) / 360.0) < pm:
            return False
    pr = (np.degrees(ph) + 180.0) / 360.0
    for i in np.flatnonzero(np.floor(pr[:-1]) != np.floor(pr[1:])):
        if 20 * math.log10(max(mag[i], 1e-300)) > -gm_db:
            return False
    return True


def design_pid(plant: ServoPlant, dt: float = 1 / 30, loop_delay: float = 0.05, *,
               kp: float | None = None, ki: float | None = None, kd: float = 0.0, tf: float = 0.01,
               pm_target: float = PM_TARGET_DEG, gm_target_db: float = GM_TARGET_DB,
               pm_min: float = PM_MIN_DEG, gm_min_db: float = GM_MIN_DB) -> Design:
    """Design (or check) the outer-loop PI(D) for one joint, at loop period ``dt`` (s) with
    ``loop_delay`` (s) of sensing and computing latency in front of the servo's own dead time.

    Given both ``kp`` and ``ki``: evaluate those gains. Otherwise search: for proportional gains
    on a grid (or the given ``kp``), the largest ``ki`` (bisection) whose discrete loop keeps
    PM ≥ ``pm_target`` and GM ≥ ``gm_target_db``; the pair with the largest ``ki`` wins (the
    integral gain sets how fast a model error — offset, gain, backlash — is removed).
    Either way the result is checked against ``pm_min`` / ``gm_min_db`` and refused with
    :class:`DesignError` below them.
    """
    if kp is not None and ki is not None:
        return evaluate(plant, dt, loop_delay, kp, ki, kd, tf).check(pm_min, gm_min_db)
    best = _search(plant, dt, loop_delay, kp, kd, tf, pm_target, gm_target_db)
    return copy.copy(best).check(pm_min, gm_min_db)


@functools.lru_cache(maxsize=64)
def _search(plant: ServoPlant, dt: float, loop_delay: float, kp: float | None, kd: float, tf: float,
            pm_target: float, gm_target_db: float) -> Design:
    # Cached: a search is ~150 margin evaluations (a second or two); the same plant at the same
    # rate gets the same gains.
    best: Design | None = None
    best_pair: tuple[float, float] | None = None
    Pz = plant.discrete(dt, loop_delay)

    def ok(kp_, ki_):
        if kd:  # the screen knows PI only; a PID is evaluated in full
            return _ok(evaluate(plant, dt, loop_delay, kp_, ki_, kd, tf), pm_target, gm_target_db)
        return _quick_ok(Pz, kp_, ki_, dt, pm_target, gm_target_db)

    for kp_try in ([kp] if kp is not None else [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]):
        lo, hi = 0.0, 4.0 / dt  # beyond ki·dt ≈ 4 no sampled integrator loop is stable
        if not ok(kp_try, 1e-3):
            continue
        for _ in range(16):
            mid = 0.5 * (lo + hi)
            if ok(kp_try, mid):
                lo = mid
            else:
                hi = mid
        if lo > 0 and (best_pair is None or lo > best_pair[1]):
            best_pair = (kp_try, lo)
    if best_pair is not None:
        best = evaluate(plant, dt, loop_delay, best_pair[0], best_pair[1], kd, tf)
        # the screen's grid may be a hair optimistic: step back until the exact margins hold
        while not _ok(best, pm_target, gm_target_db) and best.ki > 1e-3:
            best = evaluate(plant, dt, loop_delay, best_pair[0], 0.98 * best.ki, kd, tf)
    if best is None:
        raise DesignError(f"joint {plant.name!r}: no PI gains reach PM ≥ {pm_target}° and GM ≥ {gm_target_db} dB "
                          f"at dt = {dt * 1e3:.1f} ms with {(plant.dead_time + loop_delay) * 1e3:.0f} ms loop delay")
    return best
