"""ament_python package ninode_ros: Python packages ninode_ros and plant_sim in one distribution.

Node executables: `colcon build` (setup.py install) puts the console scripts in <prefix>/lib/ninode_ros because of
setup.cfg; a pip install puts them in <prefix>/bin and the wrappers in scripts/ (data files) make
<prefix>/lib/ninode_ros/<node> resolvable for `ros2 run` as well.
"""
import sys
from glob import glob

from setuptools import find_packages, setup

package_name = 'ninode_ros'
NODES = ['plant', 'controller', 'recorder']
# colcon runs `setup.py install|develop`, which honours setup.cfg and puts the scripts themselves in lib/ninode_ros;
# only a wheel build (pip) needs the wrappers.
COLCON_STYLE = bool({'install', 'develop'} & set(sys.argv))
LIB_WRAPPERS = [] if COLCON_STYLE else [('lib/' + package_name, ['scripts/' + node for node in NODES])]

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(include=['ninode_ros', 'ninode_ros.*', 'plant_sim', 'plant_sim.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/params', glob('params/*.yaml') + glob('params/*.xml')),   # MJCF models too
        ('share/' + package_name + '/launch', glob('launch/*.launch.py')),
        ('share/' + package_name + '/config', glob('config/*.xml')),
    ] + LIB_WRAPPERS,
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='ninode_ros developers',
    maintainer_email='dev@ninode-ros.invalid',
    description='Certified NINODE controllers on ROS 2 with a MuJoCo plant and MCAP sessions',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'plant = plant_sim.plant_node:main',
            'controller = ninode_ros.ros.controller_node:main',
            'recorder = ninode_ros.ros.recorder_node:main',
            'ninode = ninode_ros.cli:main',
        ],
    },
)
