"""setuptools entry point for the ``liapq_ros`` ament_python package."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'liapq_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages',
            ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['numpy', 'PyYAML', 'matplotlib'],
    zip_safe=True,
    maintainer='liapq maintainers',
    maintainer_email='liapq@example.com',
    description='ROS 2 multi-robot lock-step learning graph '
                '(world, learner and coordinator nodes).',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'world = liapq_ros.nodes:world',
            'learner = liapq_ros.nodes:learner',
            'coordinator = liapq_ros.nodes:coordinator',
            'liapq = liapq_ros.cli:main',
        ],
    },
)
