"""numpy's CPU dispatch, as ``.ci/run`` sets it for the numeric passes.

``.ci/run`` reruns the ``numeric`` tests with ``NPY_DISABLE_CPU_FEATURES`` set to
"X86_V4 AVX512_ICL AVX512_SPR" (no AVX-512 kernels), then with X86_V3 added (no AVX2 either),
so that a result depending on which SIMD kernels numpy picks for exp, sin or tanh fails
before it lands rather than on another CPU. A feature this CPU does not have is a no-op to
disable: on an AVX2 machine the first pass runs the same kernels as the main run.
"""

import os

import numpy as np


def _features() -> dict:
    from numpy._core._multiarray_umath import __cpu_features__
    return __cpu_features__


def test_the_disabled_features_are_off():
    """Whatever NPY_DISABLE_CPU_FEATURES names is really off: the CI passes test what they say."""
    asked = os.environ.get('NPY_DISABLE_CPU_FEATURES', '').replace(',', ' ').split()
    feats = _features()
    on = [f for f in asked if feats.get(f)]
    assert not on, f'NPY_DISABLE_CPU_FEATURES={asked} but numpy still uses {on}'


def test_the_kernels_numpy_runs_agree_with_the_reference_to_a_few_ulp():
    """exp, sin and tanh of the SIMD kernels against math (correctly rounded in practice):
    within 4 ulp on any dispatch, which is why the suite compares at 1e-12, not bits."""
    import math
    x = np.linspace(-20.0, 20.0, 4001)
    for f, g in ((np.exp, math.exp), (np.sin, math.sin), (np.tanh, math.tanh)):
        got = f(x)
        ref = np.array([g(v) for v in x])
        ulp = np.spacing(np.abs(ref))
        assert np.max(np.abs(got - ref) / ulp) <= 4.0, f.__name__
