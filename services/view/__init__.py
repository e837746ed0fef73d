"""``vgf view DRONE``: the camera, keypoints, height map and paths of one drone, logged live to Rerun
(or to an ``.rrd`` file)."""
