"""Data-driven, realtime side: ProMPs, phase estimation, segmentation, target inference.

Pure code: nothing here imports rclpy or any ROS message package (``node.py`` excepted).
"""
