"""Benchmark sequences with known truth (issue 3).

- ``generate_room``: a ray-cast textured room with a known camera path (loops or not), movers
  and a Kinect-like sensor model; exact ground truth for the camera, the movers and the map.
- ``insert_people``: real person cut-outs walking through a real TUM sequence with ground truth.
- ``damage_sequence``: a copy of a sequence with a stretch of blank frames (tracking loss).

All write TUM-layout folders that dynslam.io.TumSequence reads, with masks/ (255 = dynamic),
camera.yaml and the ground truth. Heavy libraries (open3d) are imported when rendering.
"""

from dynslam.synth.damage import damage_sequence  # noqa: F401
from dynslam.synth.people import insert_people  # noqa: F401
from dynslam.synth.room import generate_room, make_room_scene, render_room_frame  # noqa: F401
from dynslam.synth.sensor import SensorModel  # noqa: F401
