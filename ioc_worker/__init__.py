"""Model-based, slow side: arm model, costs, OCP, DTW loss, IOC, GPR person models.

Pure code: nothing here imports rclpy or any ROS message package (``node.py`` excepted).
"""
