"""The controller's safety policy (docs/safety.md) as a pure object: no ROS, no clock.

The node converts messages and delegates every decision here; what comes back is a number
(the adaptation interval, the effort of the fault action) and events, each a level and a
message for /diagnostics and the log. Time comes in as arguments: ``stamp_ns`` is a
JointState's header stamp (the time base of the samples, sim or wall), ``now_ns`` a steady
clock reading (``time.monotonic_ns()``), so the stale-state check works whatever clock the
samples carry and whether or not ``/clock`` runs.

Decisions:
- stamps: dt = stamp difference; dt <= 0 gives no adaptation step (never divide by dt);
  a jump of more than ``resync_after`` seconds, forward or backward, re-synchronises on the
  new stamp (no adaptation step across it) and is reported, so one bad stamp never disables
  adaptation for good; gaps between ``max_adaptation_dt`` and ``resync_after`` are capped by
  the law and reported;
- stale state: no state for ``state_timeout`` of steady time is a fault, reported once per
  outage; the next state recovers;
- the fault action: zero effort, or the last valid command, with adaptation frozen;
- after each step: bound reached (ERROR), saturation (WARN), near a bound (WARN), near a
  singular configuration of the arm (WARN, reported when it begins and counted per sample);
- acceptance of a reference (its exact peak against kc) and of a parameter set (kc against
  the current state and every reference that is or will be in force).
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass, field

import numpy as np

from .controller import DAMPING, SINGULAR_SIGMA

__all__ = ['OK', 'WARN', 'ERROR', 'Event', 'SupervisorSettings', 'Supervisor', 'FAULT_ACTIONS',
           'LogThrottle']

OK, WARN, ERROR = 0, 1, 2            # the levels of diagnostic_msgs/DiagnosticStatus
FAULT_ACTIONS = ('zero_effort', 'hold_last')


@dataclass(frozen=True)
class Event:
    level: int
    message: str
    urgent: bool = False             # publish diagnostics now, not at the next period


# what changes from one message of a kind to the next: values (a decimal point or an exponent),
# stamps and counts (4 digits or more), nan and inf; not a name's digits (joint1), an axis
# ([3]) or a small count, which tell two messages apart
_NUMBER = re.compile(r'(?<![\w.])[-+]?(?:\d+\.\d*(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?'
                     r'|\d+[eE][-+]?\d+|\d{4,}|nan|inf)(?![\w.])', re.IGNORECASE)


class LogThrottle:
    """At most one log line per ``period`` seconds for each kind of message.

    rclpy's ``throttle_duration_sec`` keys on the call site, and the node logs every WARN
    from one: a refusal that followed another, different WARN within 1 s never reached the
    log. Here the kind is the text with its values replaced (``_NUMBER``: decimals, stamps,
    nan, inf), so a fault that repeats at 1 kHz with a new stamp in each message is still one
    line per period, while a different message (another axis, another joint) is logged at
    once. The next line of a kind says how many were held back. Whatever the kinds, at most
    ``lines`` lines a period go out in all (rclpy's throttle had one a call site), the rest
    held back and counted the same way. ``now`` is a steady clock reading in seconds (no
    clock here). At most ``kinds`` kinds are remembered; past that, those outside their
    period are forgotten first.
    """

    def __init__(self, period: float = 1.0, kinds: int = 256, lines: int = 20) -> None:
        self.period, self.kinds, self.lines = float(period), int(kinds), int(lines)
        self._last: dict[str, list] = {}            # kind -> [time logged, held back since]
        self._sent: list[float] = []                # when the lines of the last period went
        self._lock = threading.Lock()               # the node reports from several threads

    def admit(self, message: str, now: float) -> str | None:
        """The line to log now (``message``, with the count held back since the last line
        of its kind), or None to hold it back."""
        kind = _NUMBER.sub('#', message)
        with self._lock:
            return self._admit(kind, message, now)

    def _admit(self, kind: str, message: str, now: float) -> str | None:
        entry = self._last.get(kind)
        if entry is not None and now - entry[0] < self.period:
            entry[1] += 1
            return None
        self._sent = [t for t in self._sent if now - t < self.period]
        if len(self._sent) >= self.lines:           # the cap of all kinds together
            if entry is None:
                entry = self._remember(kind, float('-inf'), now)   # never logged yet
            entry[1] += 1
            return None
        self._sent.append(now)
        held = entry[1] if entry is not None else 0
        entry = self._remember(kind, now, now) if entry is None else entry
        entry[0], entry[1] = now, 0
        if held:
            return f'{message} ({held} more like it held back since the last such line)'
        return message

    def _remember(self, kind: str, logged: float, now: float) -> list:
        if len(self._last) >= self.kinds:
            self._last = {k: e for k, e in self._last.items() if now - e[0] < self.period}
            while len(self._last) >= self.kinds:
                self._last.pop(next(iter(self._last)))
        entry = self._last[kind] = [logged, 0]
        return entry


@dataclass(frozen=True)
class SupervisorSettings:
    state_timeout: float = 0.5       # [s] of steady time without a state: fault
    max_adaptation_dt: float = 0.01  # [s] longer gaps are capped by the law
    fault_action: str = 'zero_effort'
    near_bound: float = 0.05         # WARN below this barrier margin 1 - |x_i|/kc_i
    resync_factor: float = 100.0     # a stamp jump > resync_factor * max_adaptation_dt

    def __post_init__(self) -> None:
        if self.fault_action not in FAULT_ACTIONS:
            raise ValueError(f'fault_action must be one of {FAULT_ACTIONS}, got '
                             f'{self.fault_action!r}')
        for name in ('state_timeout', 'max_adaptation_dt', 'resync_factor'):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0.0):
                raise ValueError(f'{name} must be finite and > 0, got {v!r}')

    @property
    def resync_after(self) -> float:
        """[s] a stamp jump longer than this re-synchronises (1 s with the defaults)."""
        return self.resync_factor * self.max_adaptation_dt


def _counts() -> dict:
    return dict(faults=0, violations=0, saturated=0, stale=0, refused_references=0,
                nonincreasing_stamps=0, capped_gaps=0, resyncs=0, near_singular=0)


@dataclass
class Supervisor:
    settings: SupervisorSettings = field(default_factory=SupervisorSettings)
    counts: dict = field(default_factory=_counts)
    last_fault: str = ''
    t_prev: int | None = None        # stamp of the last state [ns]
    last_state_at: int | None = None  # steady time of the last state [ns]
    stale_active: bool = False
    singular_active: bool = False

    def restart(self) -> None:
        """Forget the stamps (activation): the next state starts a new time line."""
        self.t_prev = None
        self.last_state_at = None
        self.stale_active = False

    # -- each state ---------------------------------------------------------------------
    def on_state(self, stamp_ns: int, now_ns: int) -> tuple[float, list[Event]]:
        """The adaptation interval dt [s] for this state (0: no step) and what to report."""
        events = []
        self.last_state_at = now_ns
        if self.stale_active:
            self.stale_active = False
            events.append(Event(OK, 'state received again: recovered from stale state'))
        if self.t_prev is None:
            self.t_prev = stamp_ns
            return 0.0, events
        dt = (stamp_ns - self.t_prev) * 1e-9
        limit = self.settings.resync_after
        if dt > limit or dt < -limit:
            self.counts['resyncs'] += 1
            way = 'forward' if dt > 0 else 'back'
            events.append(Event(WARN, f'JointState stamps jumped {way} by {abs(dt):.6g} s '
                                f'(more than {limit:g} s): re-synchronised on the new stamp, '
                                'no adaptation step across the jump', urgent=True))
            self.t_prev = stamp_ns
            return 0.0, events
        if dt <= 0.0:
            self.counts['nonincreasing_stamps'] += 1
            events.append(Event(WARN, f'JointState stamps not increasing (dt = {dt:.9f} s): '
                                'no adaptation step'))
            return 0.0, events
        self.t_prev = stamp_ns
        return dt, events

    # -- no state ------------------------------------------------------------------------
    def stale(self, now_ns: int) -> str | None:
        """The fault reason when the state went stale since the last call, else None."""
        if self.last_state_at is None or self.stale_active:
            return None
        age = (now_ns - self.last_state_at) * 1e-9
        if age <= self.settings.state_timeout:
            return None
        self.stale_active = True
        self.counts['stale'] += 1
        return (f'stale state: no JointState for {age:.3f} s (state_timeout '
                f'{self.settings.state_timeout:g} s, steady clock)')

    # -- the fault action ------------------------------------------------------------------
    def fault(self, reason: str, last_command: np.ndarray) -> tuple[np.ndarray, Event]:
        """The effort to publish instead of a command, and the ERROR to report."""
        self.counts['faults'] += 1
        self.last_fault = reason
        action = self.settings.fault_action
        tau = np.array(last_command, dtype=float) if action == 'hold_last' else \
            np.zeros(np.shape(last_command))
        return tau, Event(ERROR, f'{reason}; fault action {action}', urgent=True)

    # -- after a step ----------------------------------------------------------------------
    def after_step(self, d, kc, effort_limit, dt: float) -> list[Event]:
        """Events of one step's diagnostics ``d`` (StepDiagnostics of one robot)."""
        events = []
        if d.dt_capped:
            self.counts['capped_gaps'] += 1
            events.append(Event(WARN, f'gap of {dt:.4f} s between states: adaptation step '
                                f'capped to {self.settings.max_adaptation_dt:g} s'))
        shortfall = getattr(d, 'shortfall', None)
        short = None if shortfall is None else np.asarray(shortfall)[0]
        if d.violation[0]:
            self.counts['violations'] += 1
            msg = (f'bound reached: x = {d.x[0].tolist()}, kc = {np.asarray(kc).tolist()}; '
                   'pushing back at the effort limit')
            if short is not None and np.any(short > 0.0):
                msg += f'; effort shortfall {short.tolist()} beyond effort_limit'
            events.append(Event(ERROR, msg, urgent=True))
        elif d.saturated[0]:
            self.counts['saturated'] += 1
            msg = (f'saturating: effort {d.tau_unsaturated[0].tolist()} clipped to '
                   f'+-{np.asarray(effort_limit).tolist()}; adaptation paused')
            if short is not None and np.any(short > 0.0):
                msg += f'; the barrier term alone exceeds effort_limit by {short.tolist()}'
            events.append(Event(WARN, msg))
        elif np.min(d.barrier_margin[0]) < self.settings.near_bound:
            events.append(Event(WARN, f'near a bound: barrier margin '
                                f'{d.barrier_margin[0].tolist()}'))
        near = getattr(d, 'near_singular', None)
        if near is not None and near[0]:
            self.counts['near_singular'] += 1
            if not self.singular_active:
                events.append(Event(WARN, f'near a singular configuration: smallest singular '
                                    f'value of J {float(d.singular_value[0]):.4g} m/rad < '
                                    f'{SINGULAR_SIGMA:g}; the null-space projector uses a '
                                    f'damped pseudo-inverse (lambda up to {DAMPING:g})',
                                    urgent=True))
            self.singular_active = True
        elif near is not None and self.singular_active:
            self.singular_active = False
            events.append(Event(OK, 'away from the singular configuration again'))
        return events

    # -- acceptance ------------------------------------------------------------------------
    def check_reference(self, peak, kc) -> str | None:
        """Why a reference with per-axis max |x_d| ``peak`` cannot be used under ``kc``."""
        peak, kc = np.asarray(peak, dtype=float), np.asarray(kc, dtype=float)
        if np.all(peak < kc):
            return None
        self.counts['refused_references'] += 1
        axes = [int(i) + 1 for i in np.flatnonzero(peak >= kc)]
        return (f'reference leaves the constraint set on axis {axes}: max |x_d| = '
                f'{peak.tolist()}, expected < kc = {kc.tolist()}')

    @staticmethod
    def check_target(goal, center, kc, margin: float) -> str | None:
        """Why a goal point cannot be a target: not finite, outside the box |x_i - c_i| <
        kc_i, or closer than ``margin`` to a face."""
        goal = np.asarray(goal, dtype=float)
        c, kc = np.asarray(center, dtype=float), np.asarray(kc, dtype=float)
        if not np.all(np.isfinite(goal)):
            return f'the point must be finite, got {goal.tolist()}'
        room = kc - np.abs(goal - c)                 # distance to the nearest face
        bad = np.flatnonzero(room <= margin)
        if not bad.size:
            return None
        i = int(bad[0])
        where = 'outside the box' if room[i] <= 0.0 else \
            f'{room[i]:.4g} m from a face, closer than target_margin {margin:g} m'
        return (f'target {goal.tolist()} is {where} on axis {i + 1} (box |x_i - c_i| < kc_i, '
                f'c = {c.tolist()}, kc = {kc.tolist()})')

    def refuse_reference(self) -> None:
        self.counts['refused_references'] += 1

    @staticmethod
    def check_parameters(kc, x_now, reference_peak) -> list[str]:
        """Reasons why ``kc`` contradicts the state or a reference in force (or to come)."""
        kc = np.asarray(kc, dtype=float)
        reasons = []
        if x_now is not None and np.any(np.abs(x_now) >= kc):
            reasons.append(f'kc: {kc.tolist()} is violated by the current state x = '
                           f'{np.asarray(x_now).tolist()}; expected |x_i| < kc_i')
        if reference_peak is not None and np.any(np.asarray(reference_peak) >= kc):
            reasons.append(f'kc: {kc.tolist()} is violated by the active reference (or one '
                           f'accepted for the next sample), whose max |x_d| is '
                           f'{np.asarray(reference_peak).tolist()}; expected max |x_d,i| < kc_i')
        return reasons
