"""ament_python package definition of tva_ros (also installable with plain pip)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'tva_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={PACKAGE: ['data/mendes2008/*', 'data/config/*']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*')),
        ('share/' + PACKAGE + '/launch', glob('launch/*')),
    ],
    install_requires=['setuptools', 'numpy', 'scipy', 'PyYAML'],
    zip_safe=False,
    maintainer='tva_ros developers',
    maintainer_email='tva_ros@example.org',
    description='Online crankshaft torsional vibration monitoring for engine dynamometers.',
    license='MIT',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'tva = tva_ros.cli:main',
            'source = tva_ros.nodes.source:main',
            'solver = tva_ros.nodes.solver:main',
            'monitor = tva_ros.nodes.monitor:main',
            'recorder = tva_ros.nodes.recorder:main',
        ],
    },
)
