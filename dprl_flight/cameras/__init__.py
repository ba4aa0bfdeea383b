"""Real depth cameras as the flight bridge's depth sources: the reprojection into the policy contract's camera
(reproject), Intel RealSense live and recorded (realsense), ROS 2 recordings (rosbag)."""
