"""ament_python build script for gear_twin."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'gear_twin'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml') + glob('config/*.json')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='gear_twin developers',
    maintainer_email='gear_twin@example.com',
    description='Real-time digital twin of a spur-gear stage (ROS 2 Jazzy).',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'gear_twin_node = gear_twin.cli.node:main',
            'gear_twin_precompute = gear_twin.cli.precompute:main',
            'gear_twin_replay = gear_twin.cli.replay:main',
            'gear_twin_view = gear_twin.cli.view:main',
            'gear_twin_rate = gear_twin.cli.rate:main',
            'gear_twin_ltca = gear_twin.cli.ltca:main',
            'gear_twin_drive = gear_twin.cli.drive:main',
            'gear_twin_echo = gear_twin.cli.echo:main',
            'gear_twin_demo = gear_twin.cli.demo:main',
            'gear_twin_bag = gear_twin.cli.bagtool:main',
            'gear_twin_fleet = gear_twin.cli.fleet:main',
            'gear_twin_calibrate = gear_twin.cli.calibrate:main',
        ],
    },
)
