"""ament_python package ibnlf_ros: the iBLF-NN controller, the simulated plant, tools."""

import importlib.util
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py
from setuptools.command.develop import develop

package_name = 'ibnlf_ros'
ENGINE = Path(__file__).resolve().parent / 'ibnlf_ros' / 'offline' / 'engine'
NODES = Path(__file__).resolve().parent / 'ibnlf_ros' / 'nodes'
PLANT = Path(__file__).resolve().parent / 'sim_plant'


def _build_engine(dest: Path, warn) -> None:
    """The C engine's library, built with the package (ibnlf_ros/offline/engine/clib.py).
    No compiler: a warning, and the package still builds (the ROS nodes need no C engine;
    the engine names the compiler it looked for when asked to run)."""
    spec = importlib.util.spec_from_file_location('_ibnlf_clib', ENGINE / 'clib.py')
    clib = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(clib)
    try:
        built = clib.build_packaged(dest)
    except (clib.CompilerNotFoundError, clib.CompileError) as exc:
        warn(f'the C engine (simulate --engine c) was not built: {exc}')
    else:
        print(f'built the C engine: {built}')
    # the controller's compiled hot path (hot_path compiled): the same engine.c on rcl
    spec = importlib.util.spec_from_file_location('_ibnlf_rt', NODES / 'rt_build.py')
    rtb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rtb)
    try:
        built = rtb.build_packaged(Path(dest).parents[1] / 'nodes', ENGINE / 'engine.c',
                                   NODES / 'hotpath_rt.c')
    except rtb.BuildError as exc:
        warn(f'the compiled hot path (hot_path compiled) was not built: {exc}')
    else:
        print(f'built the compiled hot path: {built}')
    # the simulated plant's (plant hot_path compiled): the same engine.c's arm on rcl
    try:
        built = rtb.build_packaged(Path(dest).parents[2] / 'sim_plant', ENGINE / 'engine.c',
                                   PLANT / 'plant_rt.c', rtb.PLANT_PACKAGED_NAME,
                                   rtb.PLANT_LIBS)
    except rtb.BuildError as exc:
        warn(f'the compiled plant (plant hot_path compiled) was not built: {exc}')
    else:
        print(f'built the compiled plant: {built}')


class BuildPy(build_py):
    def run(self):
        super().run()
        _build_engine(Path(self.build_lib) / 'ibnlf_ros' / 'offline' / 'engine', self.warn)


class Develop(develop):                   # colcon build --symlink-install: in the tree
    def run(self):
        super().run()
        _build_engine(ENGINE, self.warn)


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'benchmarks', 'benchmarks.*']),
    package_data={'ibnlf_ros.offline.engine': ['engine.c'],    # BuildPy compiles it
                  'ibnlf_ros.nodes': ['hotpath_rt.c'],
                  'sim_plant': ['plant_rt.c'],
                  'ibnlf_ros.live': ['SceneUpdate.json']},
    cmdclass={'build_py': BuildPy, 'develop': Develop},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/config/scenarios', glob('config/scenarios/*.yaml')),
        ('share/' + package_name + '/config/robots', glob('config/robots/*.urdf')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
        ('share/' + package_name + '/config/foxglove', glob('config/foxglove/*.json')),
    ],
    install_requires=['setuptools'],
    zip_safe=False,                     # a shared library inside
    maintainer='ibnlf_ros maintainers',
    maintainer_email='maintainers@ibnlf-ros.invalid',
    description='Adaptive NN task-space control with an integral barrier Lyapunov functional',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'controller = ibnlf_ros.entry:controller',
            'plant = ibnlf_ros.entry:plant',
            'reference = ibnlf_ros.entry:reference',
            'record = ibnlf_ros.entry:record',
            'play = ibnlf_ros.entry:play',
            'live = ibnlf_ros.entry:live',
            'analyze = ibnlf_ros.analysis.analyze:main',
            'replay = ibnlf_ros.analysis.replay:main',
            'simulate = ibnlf_ros.offline.simulate:main',
            'montecarlo = ibnlf_ros.offline.montecarlo:main',
            'safety = ibnlf_ros.offline.safety:main',
            'study = ibnlf_ros.offline.study:main',
            'demo = ibnlf_ros.demo:main',
        ],
    },
)
