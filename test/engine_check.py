"""What the compiled engine is held to against the numpy path (test/integration/
test_c_engine.py, on paper, tuned and general): every logged series to ``tol`` relative to
its scale, the same violation and saturation flags sample by sample, and the same per-run
summary."""

import numpy as np

KEYS = ('x', 'z', 'omega', 'tau', 'tau_x', 'weight_norms', 'p_hat', 'barrier_margin', 'q',
        'dq', 'shortfall')


def agree(a, b, tol=1e-9):
    for k in KEYS:
        scale = max(1.0, float(np.max(np.abs(a[k]))))
        assert np.max(np.abs(a[k] - b[k])) <= tol * scale, (k, np.max(np.abs(a[k] - b[k])))
    for k in ('violation', 'saturated'):
        assert np.array_equal(a[k], b[k]), k
    sa, sb = a['summary'], b['summary']
    assert sa.keys() == sb.keys()
    for k, v in sa.items():
        v, w = np.asarray(v, dtype=float), np.asarray(sb[k], dtype=float)
        assert np.allclose(v, w, rtol=tol, atol=tol * max(1.0, float(np.max(np.abs(v))))), k
