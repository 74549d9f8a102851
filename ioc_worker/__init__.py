"""Model-based, slow side (pure): arm model, costs, OCP, DTW loss, IOC, GPR person models.

The paper's understanding loop (Sec. 3 and 4.3.3): a converged reach
(:class:`ConvergedMovement`) is explained by inverse optimal control
(:class:`InverseOptimalControl`: the bi-level search of eq. 7-8 over the reaching OCP of
eq. 1-6, :class:`ReachingOcp`), and the weights it finds train a per-person GPR
(:class:`PersonModel` on :class:`WeightGpr`, eq. 9), kept by the worker core
(:class:`IocWorkerCore`). Nothing here imports rclpy or a ROS message package.
"""

from ioc_worker.arm_model import (
    arm_params_from_anthropometry, ArmParams, forward_kinematics, observe_joint_angles,
)
from ioc_worker.converged import ConvergedMovement
from ioc_worker.dtw import averaged_dtw, dtw_distance
from ioc_worker.gpr import PersonGpr, WeightGpr
from ioc_worker.ioc import InverseOptimalControl, IocConfig, IocResult, observed_reach
from ioc_worker.model_store import load_person_models, save_person_model
from ioc_worker.ocp import OcpConfig, OcpSolution, ReachingOcp
from ioc_worker.person_model import PersonModel
from ioc_worker.worker import IocWorkerConfig, IocWorkerCore

__all__ = [
    'arm_params_from_anthropometry', 'ArmParams', 'averaged_dtw', 'ConvergedMovement',
    'dtw_distance', 'forward_kinematics', 'InverseOptimalControl', 'IocConfig', 'IocResult',
    'IocWorkerConfig', 'IocWorkerCore', 'load_person_models', 'observe_joint_angles',
    'observed_reach', 'OcpConfig', 'OcpSolution', 'PersonGpr', 'PersonModel', 'ReachingOcp',
    'save_person_model', 'WeightGpr',
]
