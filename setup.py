"""ament_python package definition of tva_ros (also installable with plain pip)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'tva_ros'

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
    install_requires=['setuptools', 'numpy', 'scipy', 'PyYAML', 'fatpack'],
    # tva dashboard: the web page (websockets) and the Foxglove bridge (foxglove-sdk)
    extras_require={'dashboard': ['websockets>=13', 'foxglove-sdk']},
    zip_safe=False,
    maintainer='tva_ros developers',
    maintainer_email='tva_ros@example.org',
    description='Online crankshaft torsional vibration monitoring for engine dynamometers.',
    license='MIT',
    tests_require=['pytest'],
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
