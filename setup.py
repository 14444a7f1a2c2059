"""ament_python package wta_pruner: the pruning core, the node, MCAP tools and the CLI."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'wta_pruner'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(include=[package_name, package_name + '.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.xml')),
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='wta_pruner developers',
    maintainer_email='dev@wta-pruner.invalid',
    description='Prunes 64-mode trajectory forecasts to the few modes a planner can afford.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'wta_pruner_node = wta_pruner.ros.entry:pruner_node',
            'wta_pruner_lifecycle_node = wta_pruner.ros.entry:lifecycle_node',
            'forecaster_node = wta_pruner.workbench.forecaster_node:main',
            'wta_pruner = wta_pruner.cli.main:main',
        ],
    },
)
