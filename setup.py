"""ament_python package `relato_ros`: installs relato_core (runtime), relato_ros and relato_lab."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'relato_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(
        include=['relato_core', 'relato_core.*', 'relato_ros', 'relato_ros.*', 'relato_lab', 'relato_lab.*']
    ),
    package_data={'relato_core': ['weights/*.pt', 'weights/*.yaml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml') + glob('config/*.xml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='relato developers',
    maintainer_email='dev@relato.invalid',
    description='Large-transformation LiDAR registration (ReLaTo) as a ROS 2 odometry node.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'registration_node = relato_ros.entry:main',
            'relato = relato_lab.cli:main',
        ],
    },
)
