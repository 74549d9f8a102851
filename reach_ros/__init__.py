"""The ROS 2 layer: the predictor node, the IOC worker node and their shared ROS code.

Nodes are thin shells: parameters -> frozen config (:mod:`reach_ros.parameters`), the QoS
table (:mod:`reach_ros.qos`), callbacks that run adapter -> core -> adapter -> publish.
"""
