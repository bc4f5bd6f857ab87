"""Recordings from elsewhere into this project's layout: ``neurit-import`` (``importers``).

CSV/NPZ/HDF5, the RoNIN and RIDI layouts, ROS 2 bags (``rosbag``) and CH110 captures come
in as ``firmware_io.recording`` recordings, with ground truth aligned in time and frame
(``groundtruth``), an orientation estimated where the IMU reports none (``sim.attitude``,
the estimator the simulator's consumer units run too) and their units and rates checked
(``plausibility``).
"""
