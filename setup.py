"""ament_python package definition of tva_ros (also installable with plain pip)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'tva_ros'
# ROS 2 Jazzy from pip wheels (a colcon build on a ROS install has them already)
ROS = ['ros-jazzy-rclpy', 'ros-jazzy-common-interfaces', 'ros-jazzy-rmw-fastrtps-cpp']
RUNTIME = ['setuptools', 'numpy', 'scipy', 'PyYAML', 'ruamel.yaml', 'fatpack', 'tqdm', 'matplotlib', 'mcap', 'rosbags',
           'foxglove-sdk', 'websockets>=13'] + ROS
# test-only: hypothesis, independent references (rainflow, mcap-ros2-support, pinned openTorsion)
# optional: the browser-driven dashboard benchmark and tests (tva_ros.bench.dashboard; uses the system Chromium)
BROWSER = ['playwright>=1.45,<2']
# optional: many runs on a Dask distributed cluster (tva analyze --scheduler)
FLEET = ['dask[distributed]']
TEST = ['pytest', 'hypothesis', 'rainflow', 'mcap-ros2-support', 'opentorsion==0.3.2']

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={PACKAGE: ['data/mendes2008/*', 'data/config/*', 'data/web/*', 'data/web/vendor/*']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*')),
        ('share/' + PACKAGE + '/launch', glob('launch/*')),
        # `ros2 run tva_ros <node>` executables: under lib/tva_ros (colcon's and ament's place), so a
        # pip install puts no generic names (source, solver, ...) on the user's PATH
        ('lib/' + PACKAGE, sorted(glob('executables/*'))),
    ],
    # what `tva` and the nodes import at run time (requirements.txt: the same, plus the test tools)
    install_requires=RUNTIME,
    extras_require={'test': TEST, 'browser': BROWSER, 'fleet': FLEET},
    zip_safe=False,
    maintainer='tva_ros developers',
    maintainer_email='tva_ros@example.org',
    description='Online crankshaft torsional vibration monitoring for engine dynamometers.',
    license='MIT',
    entry_points={
        'console_scripts': [
            'tva = tva_ros.apps.cli:main',
            'tva-source = tva_ros.ros.nodes.source:main',
            'tva-solver = tva_ros.ros.nodes.solver:main',
            'tva-monitor = tva_ros.ros.nodes.monitor:main',
            'tva-recorder = tva_ros.ros.nodes.recorder:main',
        ],
    },
)
