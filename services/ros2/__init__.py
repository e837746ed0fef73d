"""The ROS 2 bridge: the project's maps, paths and keypoints out, and frames, poses and goals in, as
ROS 2 messages over Zenoh with the rmw_zenoh conventions (``vgf ros2``), without a ROS install."""
