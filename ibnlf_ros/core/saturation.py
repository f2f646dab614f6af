"""Barrier-first effort allocation under per-joint actuator limits (pure, batched).

The iBLF law of the paper assumes unlimited effort. Under limits L_j the command splits in two:

- the safety part tau_s = J^T f_s, with f_s = -phi (18) plus a braking term (``brake_force``)
  that starts pushing back early enough for bounded effort to stop the arm inside the box;
- the tracking part tau_t = J^T f_t, f_t = tau_x + phi, everything else of (20), without its
  components against a brake that acts (``yield_to_safety``).

``allocate`` gives tau_s its full value whenever it fits inside the limits and scales tau_t by
the largest sigma in [0, 1] that keeps every joint inside its limit, so the task force realised
is f_s + sigma f_t: the safety force exactly, the tracking force in its own direction, shortened.
When tau_s alone exceeds the limit of a joint, that joint gives the safety part all it has
(per-joint clip, so a joint that can still push is never starved by a more loaded one) and
takes no tracking; ``shortfall`` = |tau_s,j| - L_j says how much more the barrier needed.

Task-space functions take arrays (N, 3) (N robots); joint-space ones (N, n) with the limits
(n,) and Jacobians (N, 3, n), for any joint count n. The keep-out cylinder and the spin
brake are the RRP arm's (the controller uses them for that model only).
"""

from __future__ import annotations

import math

import numpy as np

from .errors import ParameterError

__all__ = ['any_active_one', 'brake_parameters', 'keep_out_parameters', 'brake_force',
           'keep_out_force', 'yield_to_safety', 'allocate', 'push_back', 'braking_speed',
           'spin_brake', 'spin_speed', 'BRAKE_MARGIN', 'BRAKE_TIME', 'ZONE', 'WALL_LEVER',
           'KEEP_OUT', 'KEEP_OUT_ZONE', 'SPIN_SPEED', 'SPIN_GAIN']

BRAKE_MARGIN = 0.2    # share of the smallest effort limit the brake plans to decelerate with
BRAKE_TIME = 0.025    # [s] time constant of the brake on the excess approach speed
ZONE = 0.05           # the last ZONE kc_i of each half-width: a stiff wall inside the box
WALL_LEVER = 0.2      # [m] the shortest lever the wall plans with (see brake_parameters)
KEEP_OUT = 1.2        # RRP arm: keep sqrt(x2^2 + x3^2) >= KEEP_OUT l1, off its singularities
KEEP_OUT_ZONE = 0.05  # [m] width of the wall outside the keep-out cylinder
SPIN_SPEED = 0.8      # the revolute joints are braked above SPIN_SPEED sqrt(min_j L_j) rad/s
SPIN_GAIN = 30.0      # [N m s/rad] brake on the excess speed


def brake_parameters(effort_limit: np.ndarray, safety_mass: float, kc: np.ndarray):
    """(decel [m/s^2], gain [N s/m], zone [m] (3,), stiffness [N/m] (3,)) of the brake.

    decel = BRAKE_MARGIN min_j L_j / m: what the margin of the feasibility condition
    (|d_j| + max |G_j| <= (1 - BRAKE_MARGIN) L_j) can always decelerate a mass up to m
    (``safety_mass``) with; gain = m / BRAKE_TIME. In the last ``zone`` = ZONE kc of the box a
    wall rises linearly to (1 - BRAKE_MARGIN) min_j L_j / WALL_LEVER at |x_i| = kc_i: the task
    force that balances a joint load within the condition through a lever as short as
    WALL_LEVER (f = J^-T tau needs up to |tau| / sigma_min(J); for the RRP arm outside its
    keep-out cylinder and wall, sigma_min(J) >= 0.227 m, sampled over the box). So a feasible
    load is held in the zone with a margin instead of at the last micrometre, where the iBLF
    term alone would balance it; where a joint cannot give that much, the allocation clips
    it at its limit. (A wall of (1 - BRAKE_MARGIN) min L, as for a 1 m lever, let 12 of 1000
    runs of the safety study cross by up to 0.6 %.)
    """
    if not (isinstance(safety_mass, (int, float)) and math.isfinite(safety_mass)
            and safety_mass > 0.0):
        raise ParameterError(f'safety_mass must be a finite number > 0 [kg], got '
                             f'{safety_mass!r}')
    lmin = float(np.min(effort_limit))
    zone = ZONE * np.asarray(kc, dtype=float)
    return (BRAKE_MARGIN * lmin / safety_mass, safety_mass / BRAKE_TIME, zone,
            (1.0 - BRAKE_MARGIN) * lmin / WALL_LEVER / zone)


def keep_out_parameters(effort_limit: np.ndarray, safety_mass: float, l1: float):
    """(r_min [m], decel, gain, stiffness [N/m]) of ``keep_out_force``, as the brake's."""
    decel, gain, _, _ = brake_parameters(effort_limit, safety_mass, np.ones(3))
    return (KEEP_OUT * l1, decel, gain,
            (1.0 - BRAKE_MARGIN) * float(np.min(effort_limit)) / KEEP_OUT_ZONE)


def braking_speed(h: np.ndarray, decel: np.ndarray) -> np.ndarray:
    """Largest approach speed from which ``decel`` stops the arm within distance h >= 0.

    v_max(h) = sqrt(2 a h): the square-root barrier of a double integrator under a bounded
    input (Fisher and Annaswamy, arXiv:2409.19352).
    """
    return np.sqrt(2.0 * decel * np.maximum(h, 0.0))


def brake_force(x: np.ndarray, dx: np.ndarray, kc: np.ndarray, decel, gain, zone=None,
                stiffness=None) -> np.ndarray:
    """Task force that brakes an approach to |x_i| = kc_i faster than v_max(kc_i - |x_i|).

    Per axis, with s = sign(x), h = kc - |x| and v = s dx (the approach speed), the term is
    -s (gain (v - v_max(h))_+ + stiffness (zone - h)_+): zero inside the envelope
    v <= sqrt(2 a h) and away from the wall zone, a damping of the excess speed outside it (a
    relative-degree-one barrier on psi = v_max(h) - v), and a stiff wall in the last
    ``zone`` of the box.
    """
    s = np.sign(x)
    v = s * dx
    h = kc - np.abs(x)
    push = gain * np.maximum(v - braking_speed(h, decel), 0.0)
    if zone is not None:
        push = push + stiffness * np.maximum(zone - h, 0.0)
    return -s * push


def keep_out_force(x: np.ndarray, dx: np.ndarray, r_min: float, decel: float, gain: float,
                   stiffness: float) -> np.ndarray:
    """The same brake and wall, radially, keeping the RRP arm off the cylinder r = r_min.

    r = sqrt(x2^2 + x3^2); the arm cannot reach r <= l1, and on the way there q3 sin q2 =
    sqrt(r^2 - l1^2) -> 0 makes J singular: a task-space law loses its grip, and a joint
    disturbance that pulls the prismatic joint in (or spins the light arm about x1) runs away.
    Per robot, with n = (0, x2, x3) / r, h = r - r_min and v = -n . dx (the approach speed):
    f = n (gain (v - v_max(h))_+ + stiffness (KEEP_OUT_ZONE - h)_+).
    """
    r = np.sqrt(x[:, 1] ** 2 + x[:, 2] ** 2)
    n = np.zeros_like(x)
    safe_r = np.where(r > 0.0, r, 1.0)
    n[:, 1], n[:, 2] = x[:, 1] / safe_r, x[:, 2] / safe_r
    h = r - r_min
    v = -(n[:, 1] * dx[:, 1] + n[:, 2] * dx[:, 2])
    push = (gain * np.maximum(v - braking_speed(h, decel), 0.0)
            + stiffness * np.maximum(KEEP_OUT_ZONE - h, 0.0))
    return n * push[:, None]


def spin_speed(effort_limit: np.ndarray) -> float:
    """SPIN_SPEED sqrt(min_j L_j) [rad/s]: 8 rad/s at limits of 100, 25 at 1000.

    The centrifugal load m q3 dq1^2 that a spin puts on the prismatic joint grows with the
    square of the speed, so the speed allowed grows with the square root of the limit.
    """
    return SPIN_SPEED * math.sqrt(float(np.min(effort_limit)))


def spin_brake(dq: np.ndarray, revolute: np.ndarray, speed: float,
               gain: float = SPIN_GAIN) -> np.ndarray:
    """Joint effort braking a revolute joint that turns faster than ``speed``.

    -sign(dq_j) gain (|dq_j| - speed)_+ on the revolute joints. Next to the singular cylinder
    the arm is light about x1; a joint-1 disturbance that the soft task-space gains of the
    paper resist only through J^T (a lever of r) spins it up before the NN has learned it,
    and the centrifugal load then eats the prismatic joint's margin.
    """
    excess = np.maximum(np.abs(dq) - speed, 0.0)
    return np.where(revolute, -np.sign(dq) * gain * excess, 0.0)


def any_active_one(x, dx, dq, tau, kc, limit, brake, keep_out, spin, x_abs=None) -> bool:
    """For one robot on Python floats: would the limits bind or any brake act at all?

    The quick test in front of the array path (``brake_force``, ``keep_out_force``,
    ``spin_brake``, a limit exceeded); False means the law is the paper's at this sample.
    ``test_saturation`` checks it against the array path on random states. x is the
    position from the box centre; ``x_abs`` the position itself when the two differ (the
    keep-out cylinder is about the RRP arm's axis). ``keep_out`` and ``spin`` None: no RRP
    guards (any other model); then tau and the limits may have any number of joints.
    """
    decel, _, zone, _ = brake
    for xi, vi, ki, zi in zip(x, dx, kc, zone.tolist()):
        h = ki - abs(xi)
        v = vi if xi > 0.0 else (-vi if xi < 0.0 else 0.0)      # the approach speed
        if h < zi or v > math.sqrt(2.0 * decel * max(h, 0.0)):
            return True
    if keep_out is not None:
        xa = x if x_abs is None else x_abs
        r_min, decel_r, _, _ = keep_out
        r = math.hypot(xa[1], xa[2])
        h = r - r_min
        if h < KEEP_OUT_ZONE:
            return True
        v = -(xa[1] * dx[1] + xa[2] * dx[2]) / r
        if v > 0.0 and v > math.sqrt(2.0 * decel_r * h):
            return True
    if spin is not None and (abs(dq[0]) > spin or abs(dq[1]) > spin):
        return True
    return any(abs(t) > lim for t, lim in zip(tau, limit))


def yield_to_safety(f_t: np.ndarray, box: np.ndarray, keep=None) -> np.ndarray:
    """The tracking force without its components against a barrier that is acting.

    ``box`` (N, 3) is the box's brake force (``brake_force``: nonzero on an axis where the
    brake or the wall acts, with the sign it pushes), ``keep`` (N, 3) the keep-out force
    (``keep_out_force``: along the outward normal n where it acts) or None. On a braked axis
    a tracking component pushing the other way is dropped; against the keep-out wall the
    inward radial component min(n . f_t, 0) n is removed, after the box axes. Each alone is
    the exact Euclidean projection onto what the acting barriers admit. When the wall and a
    box brake on x2 or x3 act at once, the wall's projection comes last and may hand back a
    component against that box brake: the wall wins. In the safety study that happens in 40 %
    of the runs, always with the box brake braking a fast approach far from its face (h from
    0.44 to 1.3 m, median 1.1 m, over 1674 such samples) while the wall is centimetres
    away; giving the plane to the box instead (clamping again), or dropping tracking in that
    plane, each let one run in 1000 cross by 1e-5 to 2e-4 kc (seed 1, run 759), this form
    none. So, but for that case, the task force realised, f_s + sigma f_t, never has less
    along a barrier's push than the barrier asked for: the projection form of a safety
    filter (a CBF-QP with one active constraint has this closed form; Ames et al., IEEE TAC
    2017). Without it the tracking law, whose NN has not yet learned a load, can cancel the
    brake on the joint that serves it: the safety study saw the prismatic joint pulled
    through the keep-out cylinder (seed 1, runs 279, 582, 924).
    Where no barrier acts, f_t is returned unchanged.
    """
    f = np.where((box != 0.0) & (box * f_t < 0.0), 0.0, f_t)
    if keep is not None:
        kn = np.sqrt(np.einsum('ni,ni->n', keep, keep))
        acting = kn > 0.0
        if acting.any():
            n = keep / np.where(acting, kn, 1.0)[:, None]
            c = np.einsum('ni,ni->n', n, f)
            f = f - np.where(acting & (c < 0.0), c, 0.0)[:, None] * n
    return f


def allocate(tau_s: np.ndarray, tau_t: np.ndarray, limit: np.ndarray):
    """Barrier first: (tau, sigma (N,), shortfall (N, 3)) with |tau_j| <= limit_j.

    tau = clip(tau_s) + sigma tau_t, sigma the largest value in [0, 1] that keeps every joint
    inside its limit. A joint on which tau_s alone exceeds the limit (shortfall_j =
    |tau_s,j| - limit_j > 0) gives the safety part its full limit and takes no tracking;
    sigma is then set by the other joints, so that they keep compensating what they can.
    """
    shortfall = np.maximum(np.abs(tau_s) - limit, 0.0)
    short = shortfall > 0.0
    ts = np.minimum(np.maximum(tau_s, -limit), limit)
    # room left to each joint in the direction tracking wants to push it
    room = np.where(tau_t >= 0.0, limit - ts, limit + ts)
    a = np.abs(tau_t)
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        ratio = np.where((a > room) & ~short, room / np.where(a > 0.0, a, 1.0), 1.0)
    sigma = np.clip(np.min(ratio, axis=-1), 0.0, 1.0)
    tau = np.where(short, ts, ts + sigma[:, None] * tau_t)
    return np.minimum(np.maximum(tau, -limit), limit), sigma, shortfall


def push_back(J: np.ndarray, x: np.ndarray, kc: np.ndarray, limit: np.ndarray,
              deadband: float = 0.05) -> np.ndarray:
    """Joint effort back into the box from outside it, at the limit joint by joint.

    The task direction is p = clip(x, -kc, kc) - x, towards the nearest point of the box
    (-sign(x_i) on one violated axis; about -x far outside, which a prismatic joint serves
    and a rotation would only spin). Each joint whose share of J^T p is above ``deadband``
    of the largest share gives its full limit with that sign, the others a proportional
    part: the prismatic joint is never starved by the most loaded joint.
    """
    p = np.minimum(np.maximum(x, -kc), kc) - x
    tp = (p[:, None, :] @ J)[:, 0, :]
    big = np.max(np.abs(tp), axis=-1, keepdims=True)
    u = tp / np.where(big > 0.0, deadband * big, 1.0)
    return np.clip(u, -1.0, 1.0) * limit
