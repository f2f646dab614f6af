"""ament_python package ibnlf_ros: the iBLF-NN controller, the simulated plant, tools."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'ibnlf_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'benchmarks', 'benchmarks.*']),
    package_data={'sim_plant': ['cengine.c']},      # the C engine builds it on first use
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/config/scenarios', glob('config/scenarios/*.yaml')),
        ('share/' + package_name + '/config/robots', glob('config/robots/*.urdf')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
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
            'analyze = ibnlf_ros.analysis.analyze:main',
            'replay = ibnlf_ros.analysis.replay:main',
            'simulate = sim_plant.simulate:main',
            'montecarlo = sim_plant.montecarlo:main',
            'safety = sim_plant.safety:main',
            'study = sim_plant.study:main',
            'demo = ibnlf_ros.demo:main',
        ],
    },
)
