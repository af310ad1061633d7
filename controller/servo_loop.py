"""The servo loop: camera → sensor → filter → law → servo, once per camera frame.

Each frame::

    frame = camera.read()                      # paces the loop (30 Hz); CameraError → stop
    m = sensor.measure(frame)                  # q̂, σ per joint at the *image* time
    filter.update(m); filter.predict(now)      # late readings applied at their time; estimate now
    u = law.step(now, target, q_est, now)      # feed-forward + PI on model mismatch
    u = limits(u)                              # joint range and command rate, whatever the law says
    servo.command(u); filter.command(now, u)   # ServoError → torque off, stop

and a **watchdog** that stops the servos when

- the estimate goes stale: no reading accepted for ``stale_after`` s (the filter's
  ``staleness``) — the servos hold where they are (a position servo holds its goal; the goal is
  set to the encoder's reading where there is one, so a move in progress stops);
- the camera raises ``CameraError`` — the same hold;
- the law computes a command that is not a number (NaN passes any clip) — the same hold;
- a servo raises ``ServoError`` — torque off on every servo (a silent servo cannot be trusted
  to hold, and the others must not pull against it); an encoder value is used only from the
  transaction that just succeeded, never an older one;
- the frame's compute (sensor + filter + control + telemetry) overruns the frame period
  ``OVERRUN_STREAK`` (15) frames in a row on the wall clock — the hold; every overrun is counted
  (``overruns`` in the summary, an event in the recording);

each with an event in the recording and ``stopped`` in the summary. The adapter lost
(``rig.errors.PortLostError``: nothing can reach a servo on it) ends the run with that error, after
an event in the recording. **Missing readings**: a frame the camera delivers again (the same
image time or index: a frozen camera), a reading that is not a number, and no frame at all are
all missing readings: the filter predicts, and on the wall clock the loop never waits for a frame
past the watchdog's bound (the camera is asked for a frame with that much time left, whatever its
own read timeout), so a stalled camera holds the servos within ``stale_after``. Counted in
``faults()``: ``frozen_frames``, ``nan_readings``, ``frame_timeouts``, ``missed_frames`` (frame
indices skipped: a missed frame deadline) and ``overruns``. A target outside the limits
is refused before anything moves (``controller.limits.TargetError``, exit 2).

**Events** (targets, clipped commands, overruns, the watchdog's stops, ...): ``events``, a
``controller.event_log.EventLog``, keeps the newest ``EVENT_CAP`` (1000) in memory and counts
every one by kind and level (``events.counts()``: the summaries' ``event_counts``); the recording
keeps every event.

**Convergence**: every joint's estimate within ``tolerance`` (0.05 rad) of its target for
``hold_frames`` consecutive frames. The summary's figures (``final``, ``error``, ``settle_s``,
``overshoot``) come from the simulator's truth where there is one (``source: "truth"``) and from
the estimate otherwise.

**Simulated time**: with a simulated clock the loop charges a sensing-to-command latency to the
clock between the image and the command (``compute_latency``: by default the design's compute
budget, 15 ms, so results do not depend on what else the machine runs; ``"measured"`` charges the
sensor's measured time), so the simulated servo sees the latency a real rig would. The compute
time really measured is reported in ``timing()`` and checked against that budget by the bench.

**Timing**: per section (camera wait, sensor, filter, control, servo I/O, telemetry), p50 / p99
in ms; *compute* is sensor + filter + control + telemetry.
"""

from __future__ import annotations

import inspect
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

import numpy as np

from controller.blind import BlindZones
from controller.cycle_timer import MonotonicClock, SectionTimer, charge, compute_latency_for
from controller.event_log import EventLog
from controller.law import ControlLaw
from controller.limits import JointLimits, as_limits, check_targets
from controller.loop_parts import loop_parts
from rig.camera import takes_timeout

__all__ = ["FrameLog", "LoopResult", "LoopStopped", "ServoLoop", "build_loop", "calibrated_loop_options",
           "loop_threads"]

log = logging.getLogger(__name__)

OVERRUN_STREAK = 15  # frames in a row (0.5 s at 30 fps) whose compute overran the frame period: hold


class LoopStopped(RuntimeError):
    """The watchdog stopped the loop (``reason``: "stale", "camera", "servo", "command", "overrun")."""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(text)
        self.reason = reason


@dataclass
class FrameLog:
    """One frame of the loop (rad, s), kept for the summary's figures."""

    index: int
    t: float
    estimate: dict
    command: dict
    truth: dict | None


@dataclass
class LoopResult:
    """The outcome of one ``run`` (one target)."""

    reached: bool
    frames: int
    targets: dict
    start: dict
    t_start: float
    t_end: float
    history: list[FrameLog] = field(repr=False, default_factory=list)
    stopped: str | None = None
    stop_text: str | None = None
    reached_at: float | None = None
    tolerance: float = 0.05

    def joint_figures(self, name: str) -> dict:
        """target, final, error (final − target), settle_s, overshoot (rad, s) of one joint."""
        r = self.targets[name]
        src = "truth" if self.history and self.history[-1].truth is not None else "estimate"
        xs = np.array([(h.truth if src == "truth" else h.estimate)[name] for h in self.history]) if self.history \
            else np.array([self.start[name]])
        ts = np.array([h.t for h in self.history]) if self.history else np.array([self.t_start])
        q0 = self.start[name]
        final = float(xs[-1])

        def settle_time(x: np.ndarray) -> float:
            """s from the start to the last entry into the band; NaN when it ends outside."""
            inside = np.abs(x - r) <= self.tolerance
            if not inside[-1]:
                return math.nan
            bad = np.flatnonzero(~inside)
            return float(ts[bad[-1] + 1] - self.t_start) if len(bad) else 0.0

        settle = settle_time(xs)
        est = np.array([h.estimate[name] for h in self.history]) if self.history else np.array([q0])
        settle_est = settle_time(est)
        direction = np.sign(r - q0) if abs(r - q0) > 1e-9 else 0.0
        overshoot = float(max(0.0, np.max((xs - r) * direction))) if direction else float(np.max(np.abs(xs - r)))
        return {"target": r, "start": float(q0), "final": final, "error": final - r, "settle_s": settle,
                "overshoot": overshoot, "settle_s_estimate": settle_est, "final_estimate": float(self.history[-1].estimate[name]) if self.history
                else math.nan, "source": src}

    def summary(self) -> dict:
        out = {"reached": self.reached, "frames": self.frames,
               "joints": {n: self.joint_figures(n) for n in self.targets},
               "time_s": self.t_end - self.t_start}
        if self.stopped:
            out["stopped"] = self.stopped
            out["stop_reason"] = self.stop_text
        return out


class ServoLoop:
    """Camera, sensor, filter, law and servos tied together at the camera rate.

    Args:
        camera: a ``rig.Camera`` (its ``read`` paces the loop).
        sensor: an ``i2j.sensor.JointSensor`` (anything with ``measure(frame) -> Measurement``).
        filter: an ``estimation.JointFilter``.
        servos: ``{joint name: rig.Servo}``.
        limits: ``{joint: JointLimits}`` or ``{joint: (lo, hi[, rate])}`` (rad, rad/s).
        law: a ``controller.law.ControlLaw`` (its ``dt`` is the loop's frame period).
        recorder: a ``rig.telemetry.Recorder`` or None.
        clock: ``now()``/``sleep(dt)`` (a ``rig.sim.SimClock``); default the monotonic clock.
        truth: optional callable returning the true joint values (simulation only).
        tolerance: convergence band, rad. hold_frames: frames within it to call a target reached.
        stale_after: watchdog bound on the estimate's staleness, s.
        log_images: log camera images to the recorder (every ``image_every``-th frame).
        compute_latency: latency charged to a simulated clock per frame, s, or "measured".
        adapt_map: fit the static map online (``controller.static_map``).
        map_prior_sigma: optional ``{joint: (σ offset rad, σ gain)}``, the online map's prior σ
            around the plant's map (default: ``StaticMapEstimator``'s, for a nominal plant).
            ``build_loop`` gives a calibration's own standard errors: a trusted calibration
            measured the map with designed excitation, and refitting it from the poses a run
            visits would only import the network's error at those poses.
        filter_joint_space: tell the filter joint-space goals (its servo model: offset 0, gain 1).
        anchor_margin: rad, or None to turn it off. Where the sensor is blind (its
            ``blind_zones``: tendon slack, ``i2j train --slack``) the joint is placed by dead
            reckoning through the static map, and the map's error there is the joint's error. So a
            target inside a blind zone is approached via the zone's edge ``anchor_margin`` beyond
            it on the side the joint comes from, where the camera reads it sharply. The loop goes
            there on the feed-forward alone (feedback would overshoot and come back, leaving the
            backlash on the wrong side), waits until the joint is still (``JointLaw.static_time``)
            and for ``anchor_frames`` more frames, shifts the map's offset so that it passes
            through those readings (``anchor``; the integrator is cleared), and continues in the
            same direction, the backlash still taken up, on the feed-forward alone again. What is
            left is the map's gain error over the last leg. The shift
            holds while the joint stays in that zone; the next target outside it goes back to the
            online fit. Measured in docs/controller.md ("Targets the camera cannot see").
        anchor_frames: frames read at the waypoint for the anchor.
        anchor_joints: the joints that use waypoints and anchors (None: every joint).
        overrun_streak: overruns in a row that hold the servos on the wall clock (None: count
            them only; a test of another fault on a loaded machine).
    """

    def __init__(self, camera, sensor, filter, servos: Mapping, limits: Mapping, law: ControlLaw,
                 recorder=None, clock=None, *, truth: Callable[[], dict] | None = None,
                 tolerance: float = 0.05, hold_frames: int = 10, stale_after: float = 0.3,
                 log_images: bool = True, image_every: int = 1, compute_latency: float | str = 0.015,
                 adapt_map: bool = True, map_prior_sigma: Mapping | None = None,
                 filter_joint_space: bool = True, anchor_margin: float | None = 0.75,
                 anchor_frames: int = 1, anchor_joints: Iterable[str] | None = None,
                 overrun_streak: int | None = OVERRUN_STREAK) -> None:
        self.camera, self.sensor, self.filter = camera, sensor, filter
        self.servos = dict(servos)
        self.limits: dict[str, JointLimits] = as_limits(limits)
        self.law = law
        self.recorder = recorder
        self.clock = clock if clock is not None else MonotonicClock()
        self.truth = truth
        self.tolerance, self.hold_frames, self.stale_after = float(tolerance), int(hold_frames), float(stale_after)
        self.log_images, self.image_every = log_images, max(1, int(image_every))
        # Simulated time: the sensing-to-command latency charged to the clock, s; a number (the
        # design's compute budget by default: deterministic, whatever else runs on the machine) or
        # "measured" (the compute time this frame really took). Real time: nothing to charge.
        self.compute_latency = compute_latency_for(self.clock, compute_latency)
        names = set(self.servos)
        for what, keys in (("limits", set(self.limits)), ("law", set(law.names))):
            if keys != names:
                raise ValueError(f"ServoLoop: the {what} name joints {sorted(keys)}, the servos {sorted(names)}")
        self.joints = list(self.servos)
        self.realtime = bool(getattr(self.clock, "realtime", True))
        self.period = float(law.dt)  # the frame period, s: the law's sample time (loop_parts sets both)
        self.counts = {"frozen_frames": 0, "nan_readings": 0, "frame_timeouts": 0, "missed_frames": 0, "overruns": 0}
        self.overrun_streak = overrun_streak
        self._streak = 0           # overruns in a row
        self.max_streak = 0        # the longest run of overruns in a row so far
        self._last_frame = None    # (t, index) of the last frame read
        self._read_timeout = takes_timeout(camera) and self.realtime
        self.timer = SectionTimer()
        self.frames = 0  # frames processed since the loop was built (the recording's frame count)
        self.events = EventLog()  # the newest EVENT_CAP in memory, every one counted (controller.event_log)
        self.stopped: str | None = None
        self.command: dict[str, float] = {}
        self._t_cmd: float | None = None
        self._started = False
        self._targets: dict[str, float] = {}  # the last target of each joint (a joint left out keeps it)
        self._log_kw = _recorder_keywords(recorder)
        # the sensor's blind zones: waypoints, readings for the anchors, the anchored joints
        self.blind = BlindZones(getattr(sensor, "blind_zones", None), self.servos, anchor_margin, anchor_frames,
                                anchor_joints)
        # Online static map (controller.static_map): fitted from resting frames, moved into the
        # law's feed-forward. The filter is then told the joint value each command should give
        # (its own servo model has offset 0, gain 1), so it shares the law's latest map.
        self.adapt_map, self.filter_joint_space = adapt_map, filter_joint_space
        self.maps = {}
        if adapt_map:
            from controller.static_map import StaticMapEstimator

            prior = dict(map_prior_sigma or {})
            self.maps = {n: StaticMapEstimator(law.joints[n].plant.offset, law.joints[n].plant.gain,
                                               **({"prior_sigma": tuple(prior[n])} if n in prior else {}))
                         for n in self.joints}

    @property
    def anchor_margin(self) -> float | None:
        return self.blind.margin

    @property
    def anchor_joints(self) -> set[str] | None:
        return self.blind.anchor_joints

    @property
    def anchor_frames(self) -> int:
        return self.blind.frames

    @property
    def blind_zones(self) -> dict[str, list[tuple[float, float]]]:
        return self.blind.zones

    # ------------------------------------------------------------------ events and safety
    def event(self, text: str, level: str = "info", t: float | None = None, echo: bool = True,
              kind: str = "note") -> None:
        """One event of ``kind`` (``controller.event_log``): kept (the newest ``EVENT_CAP``),
        counted, recorded (every one), and (errors, unless ``echo`` is False) on stderr."""
        t = self.clock.now() if t is None else t
        self.events.add(t, level, text, kind)
        # stderr sees errors (the watchdog); warnings (a clipped command, a timeout) and the rest
        # go to the recording and the summary, not to the terminal at every frame
        getattr(log, "warning" if level in ("error", "critical") and echo else "info")(text)
        if self.recorder is not None:
            try:
                self.recorder.event(text, level)
            except Exception as e:  # telemetry must never take the safety path down with it
                log.warning("recording the event failed: %s", e)

    def _hold(self) -> None:
        """Stop where the joints are: goal := encoder position (or the last command). A joint
        that cannot be held means torque off on every servo, as for a servo fault in the loop
        (the others must not pull against a joint that has gone limp)."""
        for n, s in self.servos.items():
            try:
                q = s.read()
                if q is not None and math.isfinite(q):
                    q = self.limits[n].clip(q)
                    s.command(q)
                    self.command[n] = q
            except Exception as e:
                self.event(f"joint {n}: could not hold ({e}); torque off on every servo", "error", kind="hold")
                self._torque_off()
                return

    def _torque_off(self) -> None:
        for n, s in self.servos.items():
            try:
                s.torque(False)
            except Exception as e:
                log.warning("torque off of joint %s failed: %s", n, e)

    def stop(self, reason: str, text: str) -> None:
        """The watchdog's action: hold (stale estimate, lost camera) or torque off (servo fault)."""
        self.stopped = reason
        if reason == "servo":
            self._torque_off()
            self.event(f"watchdog: {text}; torque off on every servo", "error", kind="watchdog")
        else:
            self._hold()
            self.event(f"watchdog: {text}; servos hold their position", "error", kind="watchdog")

    # ------------------------------------------------------------------ one frame
    def _read_frame(self):
        """The next frame; on the wall clock never waited for past the watchdog's bound (a stall
        there is a stale estimate, not a wait as long as the camera's own timeout)."""
        from rig.errors import CameraError, FrameTimeout

        t0 = time.perf_counter()
        while True:
            try:
                if self._read_timeout and self._started:
                    left = self.stale_after - self.filter.staleness(self.clock.now())
                    frame = self.camera.read(timeout=max(0.001, left))
                else:
                    frame = self.camera.read()
                break
            except FrameTimeout as e:
                self.counts["frame_timeouts"] += 1
                now = self.clock.now()
                if self.filter.time is None or now > self.filter.time:
                    self.filter.predict(now)  # no reading: the filter predicts
                stale = self.filter.staleness(now)
                if stale > self.stale_after:
                    raise LoopStopped("stale", f"no camera frame ({e}); estimate stale for {stale:.3f} s "
                                               f"(bound {self.stale_after} s)") from e
            except CameraError as e:
                raise LoopStopped("camera", f"camera lost: {e}") from e
        self.timer.add("camera", time.perf_counter() - t0)
        return frame

    def _repeated(self, frame) -> bool:
        """A frame delivered again (its image time or index not newer: a frozen camera); also
        counts the frame indices skipped since the last one (missed frame deadlines)."""
        last, self._last_frame = self._last_frame, (frame.t, frame.index)
        if last is None:
            return False
        if frame.t <= last[0] or frame.index == last[1]:
            self.counts["frozen_frames"] += 1
            self._last_frame = last
            return True
        if frame.index > last[1] + 1:
            self.counts["missed_frames"] += frame.index - last[1] - 1
        return False

    def _measure(self, frame):
        """The sensor's reading of ``frame``; a repeated frame and a value that is not a number
        are missing readings (no joint in the measurement)."""
        from i2j.sensor.joint_sensor import Measurement

        if self._repeated(frame):
            return Measurement(frame.t, {}, {}, frame.index, 0.0)
        m = self.sensor.measure(frame)
        bad = [n for n, v in m.q.items() if not math.isfinite(v) or math.isnan(m.sigma.get(n, math.inf))]
        if bad:
            self.counts["nan_readings"] += len(bad)
            m = Measurement(m.t, {n: v for n, v in m.q.items() if n not in bad},
                            {n: v for n, v in m.sigma.items() if n not in bad}, m.frame_index, m.latency)
        return m

    def _estimate(self, frame):
        t0 = time.perf_counter()
        m = self._measure(frame)
        t1 = time.perf_counter()
        charge(self.clock, self.compute_latency, t1 - t0)
        now = self.clock.now()
        accepted = self.filter.update(m)
        if self.filter.time is None or now > self.filter.time:
            self.filter.predict(now)
        q, qd, _P = self.filter.state
        t2 = time.perf_counter()
        return m, accepted, q, qd, t1 - t0, t2 - t1

    def _send(self, cmd: dict[str, float], now: float) -> None:
        from rig.errors import PortLostError, ServoError

        t0 = time.perf_counter()
        for n, u in cmd.items():
            try:
                self.servos[n].command(u)
            except PortLostError:
                raise
            except ServoError as e:
                raise LoopStopped("servo", f"joint {n}: servo failed: {e}") from e
        self.command.update(cmd)
        self._t_cmd = now
        if self.filter_joint_space:
            self.filter.command(now, {n: self.law.joints[n].plant.joint_of_command(u) for n, u in cmd.items()})
        else:
            self.filter.command(now, cmd)
        self.timer.add("servo", time.perf_counter() - t0)

    def _read_servos(self) -> dict[str, float] | None:
        from rig.errors import PortLostError, ServoError

        out = {}
        for n, s in self.servos.items():
            try:
                v = s.read()
            except PortLostError:
                raise
            except ServoError as e:
                raise LoopStopped("servo", f"joint {n}: servo failed: {e}") from e
            if v is not None:
                out[n] = float(v)
        return out or None

    def _limit(self, cmd: dict[str, float], now: float) -> dict[str, float]:
        out = {}
        for n, u in cmd.items():
            lim = self.limits[n]
            # A NaN passes min/max untouched (every comparison is False): it would reach the
            # servo through the limits. A law that computes one is broken; hold, do not send it.
            if not math.isfinite(u):
                raise LoopStopped("command", f"joint {n}: the control law computed a command of {u} rad")
            v = lim.clip(u)
            if self._t_cmd is not None and n in self.command and math.isfinite(lim.rate):
                step = lim.rate * max(now - self._t_cmd, 1e-3)
                v = min(max(v, self.command[n] - step), self.command[n] + step)
            if lim.clip(u) != u:
                self.event(f"joint {n}: command {u:.3f} rad clipped to the limit [{lim.lo:g}, {lim.hi:g}]", "warn", now,
                           kind="clip")
            out[n] = v
        return out

    def _adapt(self, m, now: float) -> None:
        for n, est in self.maps.items():
            law = self.law.joints[n]
            # still, as the waypoint's anchor waits for (JointLaw.static_time), not the law's longer
            # settle_time: a run ends 10 frames after its estimate enters the band, and with the
            # settle time the map got about one sample a target (none in the first 14 of one bench
            # seed), fitted the offset 0.1 rad off, and the filter took the map's error for a bias
            if law.rest_age(now) < law.static_time or n not in self.command:
                continue
            z, s = m.q.get(n), m.sigma.get(n)
            # Only readings the law itself would trust: a wide σ means the image cannot tell the
            # joint here (slack), and its error is a bias at that pose, not noise that averages out
            # (measured: b's offset learnt 0.2 rad wrong from σ ≈ 0.4 readings).
            if z is None or s is None or not math.isfinite(s) or s > law.sigma_max:
                continue
            est.add(self.command[n], float(z), float(s))
            law.set_map(*est.estimate)

    def start(self, max_frames: int = 30) -> dict[str, float]:
        """Initialise: read frames until the filter has accepted a reading of every joint, then
        start the law from that estimate and the servos' present goals. Raises ``LoopStopped``
        when no reading is accepted within ``max_frames``.

        The sensor's first call (network warm-up: allocation, tracing) is made on the first frame
        and not charged to a simulated clock: a rig is not started cold in the middle of a move."""
        self.sensor.measure(self._read_frame())
        for _ in range(max_frames):
            frame = self._read_frame()
            m, accepted, q, _qd, _ts, _tf = self._estimate(frame)
            now = self.clock.now()
            if math.isfinite(self.filter.staleness(now)):
                enc = self._read_servos() or {}
                self.law.reset(now, q, {n: enc[n] for n in enc})
                self.command = {n: enc.get(n, self.law.joints[n].u_prev) for n in self.joints}
                self._t_cmd = now
                self._started = True
                return q
        raise LoopStopped("stale", f"no sensor reading accepted in {max_frames} frames at start")

    def step(self, targets: Mapping[str, float], hold_feedback: set | frozenset = frozenset()) -> FrameLog:
        """One frame of the loop toward ``targets`` (checked by ``run``); the joints in
        ``hold_feedback`` are driven by the feed-forward alone this frame (no feedback)."""
        frame = self._read_frame()
        m, accepted, q, qd, dt_sensor, dt_filter = self._estimate(frame)
        now = self.clock.now()
        stale = self.filter.staleness(now)
        if stale > self.stale_after:
            raise LoopStopped("stale", f"estimate stale for {stale:.3f} s (bound {self.stale_after} s)")
        self.blind.remember(m)
        t0 = time.perf_counter()
        sigma = self.filter.sigma
        if hold_feedback:
            sigma = {n: (math.inf if n in hold_feedback else v) for n, v in sigma.items()}
        cmd = self._limit(self.law.step(now, targets, q, now, sigma), now)
        if self.adapt_map:
            self._adapt(m, now)
        t1 = time.perf_counter()
        self._send(cmd, now)
        enc = self._read_servos()
        truth = self.truth() if self.truth is not None else None
        t2 = time.perf_counter()
        if self.recorder is not None:
            self._record(frame, m, q, qd, targets, cmd, enc, truth, accepted)
        t3 = time.perf_counter()
        compute = self.timer.add_frame(dt_sensor, dt_filter, t1 - t0, t3 - t2)
        self.frames += 1
        self._check_overrun(compute, now)
        return FrameLog(self.frames - 1, now, dict(q), dict(cmd), dict(truth) if truth else None)

    def _check_overrun(self, compute: float, now: float) -> None:
        """Count a frame whose compute (s) overran the frame period; hold after ``OVERRUN_STREAK``
        in a row on the wall clock (in simulated time the clock waits for the computer)."""
        if compute <= self.period:
            self._streak = 0
            return
        self.counts["overruns"] += 1
        self._streak += 1
        self.max_streak = max(self.max_streak, self._streak)
        self.event(f"compute overrun {self.counts['overruns']}: {1e3 * compute:.1f} ms > frame period "
                   f"{1e3 * self.period:.1f} ms ({self._streak} in a row)", "warn", now, kind="overrun")
        if self.realtime and self.overrun_streak is not None and self._streak >= self.overrun_streak:
            raise LoopStopped("overrun", f"compute overran the frame period {self._streak} frames in a row "
                                         f"(bound {self.overrun_streak})")

    def faults(self) -> dict:
        """The missing readings and overruns counted so far (see the module docstring)."""
        return dict(self.counts)

    def _record(self, frame, m, q, qd, targets, cmd, enc, truth, accepted) -> None:
        kw = {"image": frame.image if (self.log_images and self.frames % self.image_every == 0) else None,
              "sensor": dict(m.q), "estimate": dict(q), "target": dict(targets), "command": dict(cmd),
              "servo": enc, "truth": truth}
        extra = {"sensor_sigma": dict(m.sigma), "estimate_q_dot": dict(qd), "estimate_sigma": self.filter.sigma}
        kw.update({k: v for k, v in extra.items() if k in self._log_kw})
        try:
            self.recorder.log_frame(self.frames, frame.t, **kw)
        except Exception as e:
            self.event(f"telemetry failed ({e}); recording off", "error", kind="telemetry")
            self.recorder = None
        if not accepted and self.recorder is not None:
            dec = getattr(self.filter, "last_decision", {})
            rejected = [n for n, d in dec.items() if d == "rejected"] if isinstance(dec, dict) else []
            if rejected:
                try:
                    self.recorder.event(f"frame {frame.index}: reading of {', '.join(rejected)} rejected by the gate",
                                        "debug")
                except Exception as e:  # as for log_frame: a telemetry fault must not stop the loop
                    self.event(f"telemetry failed ({e}); recording off", "error", kind="telemetry")
                    self.recorder = None

    # ------------------------------------------------------------------ blind zones
    def waypoint(self, name: str, q_now: float, target: float) -> float | None:
        """Where joint ``name`` stops on its way from ``q_now`` to ``target`` (rad), or None
        (``controller.blind.BlindZones.waypoint`` within the joint's limits)."""
        return self.blind.waypoint(name, q_now, target, self.limits[name])

    def anchor(self, name: str) -> float | None:
        """Anchor joint ``name``'s static map on its latest trusted readings at the present
        command (``controller.blind.BlindZones.anchor``); the shift (rad) or None."""
        return self.blind.anchor(name, self.law.joints[name], self.command.get(name))

    # ------------------------------------------------------------------ a run
    def run(self, targets: Mapping[str, float], timeout: float = 10.0) -> LoopResult:
        """Drive every joint to ``targets`` (rad; a joint left out keeps its previous target, or
        before any, holds at its estimate). Ends when reached (convergence criterion), at ``timeout``
        (simulated or wall seconds), or when the watchdog stops the loop."""
        targets = check_targets(targets, self.limits)
        if self.stopped:
            raise LoopStopped(self.stopped, f"the loop was stopped ({self.stopped}); build a new one")
        result = None
        try:
            if not self._started:
                self.start()
            q0, result = self._begin(targets)
            self.blind.unanchor(q0, result.targets, self.law.joints, self.maps)
            via = {n: e for n in self.joints if (e := self.waypoint(n, q0[n], result.targets[n])) is not None}
            if via:
                self._via_waypoints(result, via, timeout)
            self._to_target(result, timeout)
        except LoopStopped as e:
            self.stop(e.reason, str(e))
            if result is None:
                q0 = {n: math.nan for n in self.joints}
                result = LoopResult(False, 0, dict(targets), q0, self.clock.now(), self.clock.now(),
                                    tolerance=self.tolerance)
            result.stopped, result.stop_text = e.reason, str(e)
        except BaseException as e:
            from rig.errors import PortLostError

            if isinstance(e, PortLostError):  # nothing can reach the servos on that port: say so once
                self.stopped = "port"
                self.event(f"servo port lost: {e}", "error", echo=False, kind="port")
            else:
                self._hold()  # a bug or a stop signal must not leave a move running
            raise
        result.frames = len(result.history)
        result.t_end = self.clock.now()
        return result

    def _begin(self, targets: Mapping[str, float]) -> tuple[dict[str, float], LoopResult]:
        """The estimate now and an empty result toward ``targets`` completed with the joints'
        previous targets (or, before any, their estimates)."""
        q0, _qd, _P = self.filter.state
        truth0 = self.truth() if self.truth is not None else None
        start = dict(truth0 or q0)
        full = {n: targets.get(n, self._targets.get(n, q0[n])) for n in self.joints}
        self._targets = dict(full)
        t_start = self.clock.now()
        self.event(f"target {', '.join(f'{n}={v:.3f}' for n, v in full.items())} rad", "info", t_start, kind="target")
        return q0, LoopResult(False, 0, full, start, t_start, t_start, [], tolerance=self.tolerance)

    def _via_waypoints(self, result: LoopResult, via: dict[str, float], timeout: float) -> None:
        """To the blind-zone waypoints ``via`` (rad per joint) on the feed-forward alone, then
        anchor each joint's map there once it is still (see the class docstring)."""
        full, t_start = result.targets, result.t_start
        self.event(f"target {', '.join(f'{n}={full[n]:.3f}' for n in via)} rad in the sensor's blind zone: "
                   f"via {', '.join(f'{n}={e:.3f}' for n, e in via.items())} rad, where the camera sees it",
                   "info", t_start, kind="waypoint")
        legs = dict(full, **via)
        rested = 0
        while True:
            # open loop to the waypoint: feedback would overshoot and come back, and the
            # reversal would leave the backlash on the other side for the last leg
            fl = self.step(legs, hold_feedback=set(via))
            result.history.append(fl)
            still = all(self.law.joints[n].rest_age(fl.t) >= self.law.joints[n].static_time for n in via)
            rested = rested + 1 if still else 0
            if rested >= self.anchor_frames or fl.t - t_start >= timeout:
                break
        for n in via if rested >= self.anchor_frames else ():  # timed out moving: no anchor
            d = self.anchor(n)
            if d is not None:
                self.event(f"joint {n}: static map anchored at {via[n]:.3f} rad (offset {d:+.4f} rad)", "info", fl.t,
                           kind="anchor")

    def _to_target(self, result: LoopResult, timeout: float) -> None:
        """Frames toward the result's targets until converged or ``timeout`` s from its start."""
        full, t_start = result.targets, result.t_start
        # dead reckoning from an anchor into its zone: feed-forward alone, as on the way to the
        # waypoint — feedback on the sharp readings before the zone acts on the servo's lag (the
        # estimate trails the reference model during the slew), and the integrator would carry
        # that into the zone (measured: b 0.06 rad past a target in the lower zone)
        held = {n for n in self.blind.anchored if self.blind.zone_of(n, full[n]) is not None}
        inside = 0
        while True:
            fl = self.step(full, hold_feedback=held)
            result.history.append(fl)
            ok = all(abs(fl.estimate[n] - full[n]) <= self.tolerance for n in self.joints)
            inside = inside + 1 if ok else 0
            if inside >= self.hold_frames:
                result.reached, result.reached_at = True, fl.t
                break
            if fl.t - t_start >= timeout:
                self.event(f"target not reached in {timeout:g} s", "warn", fl.t, kind="timeout")
                break

    def timing(self) -> dict:
        return self.timer.summary()


def _recorder_keywords(recorder) -> set[str]:
    if recorder is None:
        return set()
    try:
        sig = inspect.signature(recorder.log_frame)
    except (TypeError, ValueError):
        return set()
    if any(p.kind == p.VAR_KEYWORD for p in sig.parameters.values()):
        return {"sensor_sigma", "estimate_q_dot", "estimate_sigma"}
    return set(sig.parameters)


# ------------------------------------------------------------------------------------------
# Putting a loop together for an open rig (its parts: controller.loop_parts).


def build_loop(rig, sensor, *, calib: dict | str | None = None, recorder=None, filter_kw: dict | None = None,
               law_kw: dict | None = None, camera=None, **loop_kw) -> ServoLoop:
    """A :class:`ServoLoop` for an open ``rig.assembly.Rig`` and a joint sensor.

    Its plants, limits, law and filter come from ``controller.loop_parts.loop_parts``: the nominal
    plant of each joint, or, with a calibration (a ``CALIB.toml`` path or its loaded dict,
    ``controller.calibration``), the compensated servos (``compensated_servos``) and their fitted
    lag, dead time and speed; the law designed at the camera's frame period with the camera
    latency plus the compute budget as the loop delay; ``estimation.JointFilter`` with its
    defaults (the loop's tuning), the plants' dynamics and the sensor's blind σ; ``filter_kw``
    overrides the filter's settings, ``law_kw`` the law's.

    With a calibration, the loop learns online (from the nominal prior, with anchors) only the
    static maps whose cross-check failed, and starts the others from the calibration's own σ
    (:func:`calibrated_loop_options`). It uses the calibration's trusted joints only: a joint the
    calibration refused keeps its nominal plant, and the loop says so in its events.

    ``camera`` replaces the rig's camera (e.g. a perturbing wrapper); the rest of ``loop_kw`` goes
    to :class:`ServoLoop`.
    """
    from controller.sensor_faults import faulty_sensor

    joints = [j.name for j in rig.cfg.joints]
    sensor = faulty_sensor(sensor, rig)  # an injected fault plan's slow or NaN readings
    # the sensor's joints are checked against the rig's once, in loop_parts (TargetError)
    online: set[str] = set()  # joints whose static map the loop learns from the camera alone
    if calib is not None:
        from controller.calibration import load_calibration

        if not isinstance(calib, dict):
            calib = load_calibration(calib)
        loop_kw, online = calibrated_loop_options(calib, joints, loop_kw)
    parts = loop_parts(rig, sensor, calib=calib, camera=camera, filter_kw=filter_kw, law_kw=law_kw)
    loop = ServoLoop(parts.camera, parts.sensor, parts.filter, parts.servos, parts.limits, parts.law, recorder,
                     rig.clock, truth=rig.truth if rig.truth() is not None else None, **loop_kw)
    for note in parts.notes:  # once, at the loop's start: the model's readings this rig ignores
        loop.event(note)
    for n, c in sorted((calib or {}).get("untrusted", {}).items()):
        if n in joints:
            loop.event(f"joint {n}: the calibration did not trust it ({'; '.join(c.get('reasons', [])) or 'no reason given'}); "
                       "the loop drives it with its nominal plant", "warn")
    for n in sorted(online):
        loop.event(f"joint {n}: the calibration's static map failed its cross-check; the loop learns it "
                   "online from the camera (the calibrated dynamics, dead band and backlash are used)")
    return loop


def calibrated_loop_options(calib: dict, joints: list[str], loop_kw: dict) -> tuple[dict, set[str]]:
    """``ServoLoop`` options for a loop behind calibration ``calib`` (``loop_kw`` wins), and the
    joints whose static map failed the calibration's cross-check (learnt online)."""
    # joints whose static map failed the calibration's cross-check: their offset and gain are
    # only a starting point, learnt online from the nominal prior's σ, with the anchor
    online = {n for n, c in calib["joint"].items() if n in joints and c.get("static_map_trusted") is False}
    if "anchor_margin" not in loop_kw and "anchor_joints" not in loop_kw:
        # a trusted calibration measured the map with designed excitation and its compensator
        # takes up the backlash: an anchor would only swap that map for the network's error
        # at the waypoint (measured: docs/controller.md, "Targets the camera cannot see")
        loop_kw = dict(loop_kw, anchor_joints=online) if online else dict(loop_kw, anchor_margin=None)
    if "map_prior_sigma" not in loop_kw:
        # the compensated servo's map is the calibration's: the online fit starts from it with
        # the calibration's own σ (floored at 1 mrad), not the nominal prior's (docs/controller.md)
        loop_kw = dict(loop_kw, map_prior_sigma={
            n: (max(float(c["sigma"]["offset"]), 1e-3), max(float(c["sigma"]["gain"]), 1e-3))
            for n, c in calib["joint"].items() if n in joints and n not in online
            and isinstance(c.get("sigma"), dict) and {"offset", "gain"} <= set(c["sigma"])})
    return loop_kw, online


def loop_threads(n: int = 1, sensor=None) -> None:
    """Run the network on ``n`` intra-op threads (default 1) for a loop on a small CPU: the
    ``sensor``'s engine where one is given (``JointSensor.set_threads``), and torch's wherever
    torch is loaded already (this imports no torch: the ONNX engine serves without it).

    Why: a 2-thread intra-op region stalls whenever the other core is busy (Rerun's encoder and
    flush threads, the renderer, anything else on the machine). Measured on the 2-core machine
    with the torch engine, ``bench loop`` at 8 targets, recording on: sensor p50/p99 10.0/389 ms
    with 2 threads, 1.6/10.2 ms with 1; loop compute p99 404 → 16 ms.
    """
    import sys

    if sensor is not None and hasattr(sensor, "set_threads"):
        sensor.set_threads(int(n))
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(n))

