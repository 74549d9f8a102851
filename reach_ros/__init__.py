"""The ROS 2 layer: the predictor node, the IOC worker node and their shared ROS code.

Nodes are thin shells: parameters -> frozen config (:mod:`reach_ros.parameters`,
:mod:`reach_ros.node_config`), the QoS table (:mod:`reach_ros.qos`), callbacks that run
adapter -> core -> adapter -> publish, and one ``main()`` (:mod:`reach_ros.node_main`).
``PredictorNode`` and ``IocWorkerNode`` are imported on first use, so that importing this
package stays cheap.
"""

__all__ = ['IocWorkerNode', 'PredictorNode']


def __getattr__(name: str) -> type:
    """Import a node class on first use."""
    if name == 'PredictorNode':
        from reach_ros.predictor_node import PredictorNode
        return PredictorNode
    if name == 'IocWorkerNode':
        from reach_ros.ioc_worker_node import IocWorkerNode
        return IocWorkerNode
    msg = f'module {__name__!r} has no attribute {name!r}'
    raise AttributeError(msg)
