"""Install the human_reach_prediction ROS 2 package (pip into a venv, or colcon)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE_NAME = 'human_reach_prediction'

setup(
    name=PACKAGE_NAME,
    version='0.1.0',
    packages=find_packages(include=[
        'reach_common', 'reach_common.*',
        'ioc_worker', 'ioc_worker.*',
        'hybrid_predictor', 'hybrid_predictor.*',
        'msg_adapters', 'msg_adapters.*',
        'reach_ros', 'reach_ros.*',
        'reach_eval', 'reach_eval.*',
        'reach_study', 'reach_study.*',
        'reach_tools', 'reach_tools.*',
    ]),
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE_NAME}']),
        (f'share/{PACKAGE_NAME}', ['package.xml']),
        (f'share/{PACKAGE_NAME}/config', glob('config/*.yaml')),
        (f'share/{PACKAGE_NAME}/bags', glob('bags/*.md') + glob('bags/LICENSE*')),
        (f'share/{PACKAGE_NAME}/bags/ue_adl_adl003_adl008',
         glob('bags/ue_adl_adl003_adl008/*')),
    ],
    python_requires='>=3.11',
    # Versions are pinned in constraints.txt (pip install -c constraints.txt).
    install_requires=[
        'ros-jazzy-rclpy[fastrtps]',
        'ros-jazzy-common-interfaces',
        'casadi',
        'numpy',
        'scipy',
        'rerun-sdk',
        'rosbags',
        'dtaidistance',
        'scikit-learn',
        'dask[distributed]',
    ],
    extras_require={
        # The evaluate command: plots and the independent ProMP baseline.
        'eval': [
            'matplotlib',
            'movement-primitives',
            # The study command: ANOVA tables and the progress bar.
            'statsmodels',
            'tqdm',
        ],
        'test': [
            'pytest',
            'hypothesis',
            'flake8',
            'flake8-docstrings',
            'flake8-import-order',
            'flake8-quotes',
            'pin',
            'mcap',
            'mcap-ros2-support',
            'colcon-core',
            'colcon-ros',
            'colcon-python-setup-py',
            'colcon-package-selection',
            'colcon-library-path',
        ],
    },
    zip_safe=True,
    maintainer='human_reach_prediction maintainers',
    maintainer_email='maintainers@human-reach-prediction.invalid',
    description='Online human reaching-motion prediction: inverse optimal control of a '
                '3-DoF arm model plus probabilistic movement primitives, for ROS 2 Jazzy.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'reach_make_bag = reach_tools.make_bag:main',
            'reach_arm_report = reach_tools.arm_report:main',
            'reach_batch_ioc = reach_tools.batch_ioc:main',
            'reach_evaluate = reach_tools.evaluate:main',
            'reach_predictor = reach_ros.predictor_node:main',
            'reach_ioc_worker = reach_ros.ioc_worker_node:main',
            'reach_safety_monitor = reach_ros.safety_monitor_node:main',
            'reach_bringup = reach_tools.bringup:main',
            'reach_replay = reach_tools.replay:main',
            'reach_record = reach_tools.record:main',
            'reach_echo = reach_tools.echo:main',
            'reach_rerun = reach_tools.rerun_view:main',
            'reach_pipeline = reach_tools.pipeline_job:main',
            'reach_study = reach_tools.study:main',
        ],
    },
)
