"""Flight logs: ``vgf replay`` publishes a ROS 2 bag's camera and pose topics into the services, and
``vgf record`` writes a drone's maps, paths and keypoints to an MCAP file that Foxglove opens.

* :mod:`services.logtools.frames`: the frame conventions (REP 103 / 105, NED) and pose interpolation;
* :mod:`services.logtools.bag`: reading a bag (topics, poses, CameraInfo, ``/tf_static``, images);
* :mod:`services.logtools.replay`: bag images to Frames and Poses, published with flow control;
* :mod:`services.logtools.record`: the drone's streams to MCAP (ROS 2 messages, CDR).

See ``docs/LOGS.md``.
"""

from services.logtools.record import main_record
from services.logtools.replay import main_replay

__all__ = ["main_record", "main_replay"]
