"""hot_path: which path a controller runs, and the reasons it gives when compiled cannot run
(no rcl headers, no compiler, a configuration the C engine does not cover)."""

import importlib.util

import pytest

from ibnlf_ros.nodes import rt_build
from ibnlf_ros.nodes.compiled import choose

BASE = {'hot_path': 'compiled', 'robot': 'rrp', 'law': 'iblf', 'box_center': [0.0, 0.0, 0.0],
        'nn.basis': 'rbf'}


@pytest.mark.parametrize('change,reason', [
    ({'robot': 'urdf'}, "runs the RRP arm only (robot rrp), got robot 'urdf'"),
    ({'law': 'blf'}, "runs law iblf only, got law 'blf'"),
    ({'box_center': [0.1, 0.0, 0.0]}, 'box_center [0.1, 0.0, 0.0]'),
    # of the regressor bases the C step has general's, regressor_shared, only
    ({'nn.basis': 'regressor'}, 'no nn.basis regressor (of the regressor bases, '
                                'regressor_shared only)'),
    ({'nn.basis': 'regressor_axes'}, 'no nn.basis regressor_axes'),
])
def test_compiled_where_it_cannot_run_is_an_error_and_auto_falls_back(change, reason):
    kind, why = choose({**BASE, **change})
    assert kind == 'error' and reason in why
    kind, why = choose({**BASE, **change, 'hot_path': 'auto'})
    assert kind == 'python' and reason in why


def test_python_is_python():
    assert choose({**BASE, 'hot_path': 'python'})[0] == 'python'


def test_no_rcl_headers_names_what_was_looked_for(monkeypatch, tmp_path):
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    monkeypatch.setattr(importlib.util, 'find_spec', lambda name: None)
    with pytest.raises(rt_build.BuildError) as e:
        rt_build.ros_prefix()
    text = str(e.value)
    assert 'include/rcl/rcl/rcl.h' in text and 'lib/librcl.so' in text and str(tmp_path) in text
    assert 'hot_path python' in text


def test_no_compiler_names_it(monkeypatch):
    monkeypatch.setenv('IBNLF_CC', 'no-such-cc-here')
    with pytest.raises(rt_build.BuildError, match="'no-such-cc-here' was not found on PATH"):
        rt_build._find_compiler()
