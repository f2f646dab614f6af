"""Where the compiled paths' libraries come from (ibnlf_ros/nodes/rt_build.py): the one
built with the package is used whenever it was built from these sources for this ROS
prefix, whatever the compiler here, or none (an install copied to a robot's PC without gcc,
a shell with CC=clang); a cache build is the fallback, and without a compiler that is a
BuildError naming what was looked for."""

import pytest

rt = pytest.importorskip('ibnlf_ros.nodes.rt')
from ibnlf_ros.nodes import rt_build  # noqa: E402
from ibnlf_ros.offline.engine import clib  # noqa: E402


@pytest.fixture(scope='module')
def packaged(tmp_path_factory):
    try:
        rt_build.ros_prefix()
        rt_build._find_compiler()
    except rt_build.BuildError as exc:
        pytest.skip(str(exc))
    dest = tmp_path_factory.mktemp('pkg')
    return rt_build.build_packaged(dest, clib.SOURCE, rt.SOURCE)


@pytest.mark.parametrize('env', [{'IBNLF_CC': '/nonexistent/cc'}, {'CC': 'clang-none'},
                                 {'PATH': '/nonexistent'}])
def test_the_packaged_library_is_used_without_a_compiler(packaged, tmp_path, monkeypatch,
                                                         env):
    monkeypatch.delenv('CC', raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    got = rt_build.library_path(clib.SOURCE, rt.SOURCE, packaged, tmp_path / 'cache',
                                'ibnlf-hotpath')
    assert got == packaged
    assert not (tmp_path / 'cache').exists()          # nothing was built


def test_a_stale_packaged_library_is_rebuilt_and_without_a_compiler_refused(
        packaged, tmp_path, monkeypatch):
    key = packaged.with_suffix('.key')
    good = key.read_text()
    try:
        key.write_text('0' * 64 + '\n')               # built from other sources
        monkeypatch.setenv('IBNLF_CC', '/nonexistent/cc')
        with pytest.raises(rt_build.BuildError, match=r"'/nonexistent/cc' was not found"):
            rt_build.library_path(clib.SOURCE, rt.SOURCE, packaged, tmp_path / 'cache',
                                  'ibnlf-hotpath')
        monkeypatch.delenv('IBNLF_CC')
        got = rt_build.library_path(clib.SOURCE, rt.SOURCE, packaged, tmp_path / 'cache',
                                    'ibnlf-hotpath')
        assert got.parent == tmp_path / 'cache' and got.is_file()
    finally:
        key.write_text(good)
