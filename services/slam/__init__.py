"""SLAM service: sparse 3D keypoints for VGF-Net from the camera stream (OpenCV ORB).

* :mod:`services.slam.geometry`: triangulation, covariance, parallax, rigidity checks, Umeyama/ATE.
* :mod:`services.slam.core`: :class:`~services.slam.core.SlamCore` (tracks, local map, keypoint selection,
  ``mapping`` and ``vo`` modes) and :class:`~services.slam.core.KeypointSet`.
* :mod:`services.slam.config`: ``TrackerConfig`` (core) and ``SlamNodeConfig`` (node).
* :mod:`services.slam.node`: ``SlamNode``, frames in, ``Keypoints`` out, on any runtime bus.
"""
