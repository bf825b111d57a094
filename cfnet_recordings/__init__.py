"""The robot's side of a stereo camera, one rule for the live ROS 2 node and for recordings.

Neutral ground: it imports nothing of this project (no ``service``, no ``model``, no torch), so
the node (``service.ros2``), the client's ``--bag`` (``service.client``) and the model's
label-free adaptation (``model``, which may never import ``service``) all read cameras the same
way. numpy, Pillow and rosbags only.

* :mod:`~cfnet_recordings.camera`: the rectified :class:`StereoCamera` of two CameraInfo messages
  (f, T, ``cx_l - cx_r``), P only, a positive baseline, else :class:`CameraInfoError`;
* :mod:`~cfnet_recordings.pairing`: left/right pairing by header stamp with each side's
  camera_info of that stamp, over ``(stamp_ns, payload)`` with the caller's clock
  (:class:`StereoSynchronizer`), unpaired images counted;
* :mod:`~cfnet_recordings.images`: ``sensor_msgs`` images as uint8 pixels (:class:`CameraImage`);
* :mod:`~cfnet_recordings.topics`: image_transport's topic naming (camera_info beside the image);
* :mod:`~cfnet_recordings.bag`: rosbag2 recordings as typed :class:`StereoPair` values
  (:func:`read_stereo_pairs`), errors as :class:`RecordingError`.
"""

from cfnet_recordings.bag import (
    BAG_SYNC,
    ImageSizeMismatchError,
    MissingCameraInfoError,
    PairCounts,
    RecordingError,
    StereoBag,
    StereoPair,
    read_stereo_pairs,
)
from cfnet_recordings.camera import CameraInfoError, StereoCamera, stereo_camera
from cfnet_recordings.images import BadImageError, CameraImage, UnusableEncodingError
from cfnet_recordings.pairing import MatchedPair, StereoSynchronizer, SyncConfig, pair_camera
from cfnet_recordings.topics import camera_info_topic, transport_topic

__all__ = [
    "BAG_SYNC",
    "BadImageError",
    "CameraImage",
    "CameraInfoError",
    "ImageSizeMismatchError",
    "MatchedPair",
    "MissingCameraInfoError",
    "PairCounts",
    "RecordingError",
    "StereoBag",
    "StereoCamera",
    "StereoPair",
    "StereoSynchronizer",
    "SyncConfig",
    "UnusableEncodingError",
    "camera_info_topic",
    "pair_camera",
    "read_stereo_pairs",
    "stereo_camera",
    "transport_topic",
]
