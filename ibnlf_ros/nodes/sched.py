"""``realtime_priority``: SCHED_FIFO for a node's compiled 1 kHz path (no ROS here).

ros2_control runs its update loop on SCHED_FIFO where the system allows it. Here the loop is
a C thread (the controller's ``hotpath_rt.c``, the plant's ``plant_rt.c``), and what it waits
for arrives through the middleware's own threads (Fast DDS's receive and event threads), so
``promote_threads`` puts every thread of the process on SCHED_FIFO except the interpreter's
own (``threading.enumerate()``): those stay SCHED_OTHER, so that Python's work (parameters,
references, diagnostics, the state topics) yields to the loop and a busy interpreter cannot
hold a core at real-time priority. Measured in docs/performance.md (the realtime benchmark's
``_fifo`` rows). Linux only; it needs root, CAP_SYS_NICE or an ``rtprio`` limit of at least
the priority (``ulimit -r``, /etc/security/limits.conf), and is refused with a reason
otherwise: the node logs it as a WARN and runs on at normal priority.
"""

from __future__ import annotations

import errno
import os
import threading

__all__ = ['promote_threads', 'thread_policies']


def thread_policies(pid: int | str = 'self') -> dict[int, int]:
    """{thread id: scheduling policy} of every thread of process ``pid`` now."""
    out = {}
    for name in os.listdir(f'/proc/{pid}/task'):
        try:
            out[int(name)] = os.sched_getscheduler(int(name))
        except (ProcessLookupError, PermissionError):
            continue                      # the thread ended meanwhile
    return out


def promote_threads(priority: int, keep=()) -> tuple[int, str | None]:
    """Put every thread of this process but the interpreter's (and ``keep``) on SCHED_FIFO
    ``priority`` (1-99). Returns (threads promoted, None), or (0, why not) when the system
    refuses; priority 0 does nothing and returns (0, None)."""
    priority = int(priority)
    if priority == 0:
        return 0, None
    if not 1 <= priority <= 99:
        raise ValueError(f'realtime_priority must be 0 (off) or a SCHED_FIFO priority in '
                         f'[1, 99], got {priority}')
    if not hasattr(os, 'sched_setscheduler'):
        return 0, 'SCHED_FIFO is not available on this system (Linux only)'
    python = {t.native_id for t in threading.enumerate()} | {int(k) for k in keep}
    done = 0
    for tid in sorted(thread_policies()):
        if tid in python:
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except ProcessLookupError:
            continue                      # the thread ended meanwhile
        except OSError as exc:
            if exc.errno == errno.EPERM:
                return 0, (f'SCHED_FIFO {priority} refused (EPERM): it needs root, '
                           f'CAP_SYS_NICE or an rtprio limit of at least {priority} (ulimit '
                           f'-r here: {_rtprio()}); running at normal priority')
            return 0, f'SCHED_FIFO {priority} refused ({exc}); running at normal priority'
        done += 1
    return done, None


def _rtprio() -> str:
    try:
        import resource
        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
        return 'unlimited' if soft == resource.RLIM_INFINITY else str(soft)
    except (ImportError, AttributeError, OSError):
        return 'unknown'


def apply_realtime_priority(priority: int, compiled: bool, logger) -> int:
    """The nodes' ``realtime_priority`` at start-up, after the C thread started: promote and
    log what was done (INFO) or why not (WARN). On the python path nothing is changed (its
    loop is the interpreter's, which stays SCHED_OTHER). Returns the threads promoted."""
    priority = int(priority)
    if priority == 0:
        return 0
    if not compiled:
        logger.info(f'realtime_priority {priority}: not applied on the python path (it raises '
                    f'the compiled thread and the middleware\'s; the python loop is the '
                    f'interpreter\'s)')
        return 0
    n, why = promote_threads(priority)
    if why is not None:
        logger.warning(f'realtime_priority {priority}: {why}')
        return 0
    logger.info(f'realtime_priority {priority}: SCHED_FIFO {priority} for {n} threads (the '
                f'compiled thread and the middleware\'s); the interpreter\'s stay SCHED_OTHER')
    return n
