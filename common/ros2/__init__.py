"""ROS 2 without a ROS install: the message types and their CDR encoding and RIHS01 type hashes
(:mod:`common.ros2.types`), the rmw_zenoh key, attachment and liveliness-token conventions
(:mod:`common.ros2.rmw`), and the conversions between the project's wire messages and ROS 2 messages
(:mod:`common.ros2.msgs`). Pure: no Zenoh; the bridge node is ``services/ros2``, the bag / MCAP tools
``services/logtools``. See ``docs/ROS2.md``."""
