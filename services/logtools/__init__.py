"""Flight logs: ``vgf replay`` publishes a ROS 2 bag's camera and pose topics into the services, and
``vgf record`` writes a drone's maps, paths and keypoints to an MCAP file that Foxglove opens."""
