"""Offline evaluation, apart from the realtime path (pure: no ROS).

The UE-ADL reader, the baselines, the paper's prediction experiment and the dataset's IOC
cases.
"""
