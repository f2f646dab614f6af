"""The compiled hot path's record ring (hotpath_rt.c, drained by compiled.CompiledPath every
10 ms): 8,192 records (8 s at 1 kHz) are kept in order while the drain is held up; past
that, each new record is dropped and counted, never overwriting a kept one, and the node
says how many were lost (a WARN on /diagnostics, ``dropped_records``) once per change."""

import ctypes
from types import SimpleNamespace

import numpy as np
import pytest

rt = pytest.importorskip('ibnlf_ros.nodes.rt')
compiled = pytest.importorskip('ibnlf_ros.nodes.compiled')

RING = 8192


@pytest.fixture
def ring():
    try:
        lib = rt.library()
    except rt.HotPathUnavailable as exc:     # no rcl headers: the python path only
        pytest.skip(str(exc))
    h = lib.ibnlf_rt_offline()
    yield lib, h
    lib.ibnlf_rt_offline_free(h)


def drain(lib, h, most=4096):
    buf = (rt.RtRecord * most)()
    n = int(lib.ibnlf_rt_drain(h, ctypes.addressof(buf), most))
    return np.ctypeslib.as_array(buf)[:n]['stamp_ns'].tolist()


def test_a_held_up_drain_keeps_the_oldest_records_and_counts_the_rest(ring):
    lib, h = ring
    stored = [lib.ibnlf_rt_push_record(h, k) for k in range(RING + 5)]
    assert stored == [1] * RING + [0] * 5
    assert lib.ibnlf_rt_counter(h, 0) == 5                 # dropped, counted
    got = drain(lib, h) + drain(lib, h) + drain(lib, h)
    assert got == list(range(RING))                        # in order, none overwritten
    assert drain(lib, h) == []
    # room again: the next records go through, and the count stays
    assert [lib.ibnlf_rt_push_record(h, k) for k in (10**6, 10**6 + 1)] == [1, 1]
    assert drain(lib, h) == [10**6, 10**6 + 1]
    assert lib.ibnlf_rt_counter(h, 0) == 5


def test_the_ring_wraps_around_without_loss_when_drained_in_time(ring):
    lib, h = ring
    seen = []
    for k in range(3 * RING + 17):                  # past the index wrap, several times
        assert lib.ibnlf_rt_push_record(h, k) == 1
        if k % 1000 == 999:
            seen += drain(lib, h)
    seen += drain(lib, h)
    assert seen == list(range(3 * RING + 17))
    assert lib.ibnlf_rt_counter(h, 0) == 0


def test_the_node_warns_once_per_change_with_the_number_lost():
    reports = []
    cp = compiled.CompiledPath.__new__(compiled.CompiledPath)
    cp.node = SimpleNamespace(_report=reports.append)
    cp.hp = SimpleNamespace(dropped=0, drain=lambda: None)
    cp.last_dropped = 0
    assert cp.drain() == 0 and reports == []
    cp.hp.dropped = 5
    cp.drain()
    cp.drain()
    cp.hp.dropped = 7
    cp.drain()
    assert [r.message for r in reports] == [
        '5 sample records of the compiled hot path dropped (ring full; 5 in all): their '
        'state topics and reports are missing',
        '2 sample records of the compiled hot path dropped (ring full; 7 in all): their '
        'state topics and reports are missing']
    assert all(r.level == compiled.WARN for r in reports)


def _push_in_thread(lib, h, stamp):
    """Push one record from another thread (ctypes lets go of the GIL for the call); the
    result lands in the returned list when the push returns."""
    import threading
    got = []
    th = threading.Thread(target=lambda: got.append(lib.ibnlf_rt_push_record(h, stamp)),
                          daemon=True)
    th.start()
    return th, got


def test_lossless_outputs_a_full_ring_waits_for_the_drain_and_loses_nothing(ring):
    """lossless_outputs (a simulation, KEEP_ALL state topics): a full ring holds the sample
    until the drain made room, so the record is kept, not dropped (a clean-clone CI run lost
    1,081 of 12,001 state records to a slow drain before this)."""
    lib, h = ring
    lib.ibnlf_rt_offline_set(h, 1, 1)
    assert [lib.ibnlf_rt_push_record(h, k) for k in range(RING)] == [1] * RING
    th, got = _push_in_thread(lib, h, RING)
    th.join(0.3)
    assert th.is_alive() and got == []                # waiting for room, not dropped
    assert lib.ibnlf_rt_counter(h, 10) == 1          # ring_waits
    seen = drain(lib, h)                               # the drain makes room
    th.join(10.0)
    assert got == [1]
    seen += drain(lib, h) + drain(lib, h) + drain(lib, h)
    assert seen == list(range(RING + 1))
    assert lib.ibnlf_rt_counter(h, 0) == 0           # nothing dropped


def test_lossless_outputs_the_wait_ends_when_the_thread_stops(ring):
    """A stop while the ring is full ends the wait: that one record is dropped and counted,
    and the stop is not held up by a drain that will never come."""
    lib, h = ring
    lib.ibnlf_rt_offline_set(h, 1, 1)
    for k in range(RING):
        lib.ibnlf_rt_push_record(h, k)
    th, got = _push_in_thread(lib, h, RING)
    th.join(0.3)
    assert th.is_alive()
    lib.ibnlf_rt_offline_set(h, 1, 0)                  # the thread's end
    th.join(10.0)
    assert got == [0]
    assert lib.ibnlf_rt_counter(h, 0) == 1


def test_without_lossless_outputs_a_full_ring_never_waits(ring):
    """A real arm (lossless_outputs false): the loop never waits for Python; the record is
    dropped at once and counted."""
    lib, h = ring
    lib.ibnlf_rt_offline_set(h, 0, 1)
    for k in range(RING):
        lib.ibnlf_rt_push_record(h, k)
    assert lib.ibnlf_rt_push_record(h, RING) == 0
    assert lib.ibnlf_rt_counter(h, 0) == 1 and lib.ibnlf_rt_counter(h, 10) == 0
