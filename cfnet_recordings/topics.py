"""Topic names of a camera, by image_transport's conventions (the node and the bag reader share them).

* The camera_info of an image topic is ``camera_info`` in the image topic's namespace
  (``image_transport::getCameraInfoTopic``): ``/cam/left/image_rect_color`` ->
  ``/cam/left/camera_info``. The node applies it to the image topic *after* remapping, so that
  remapping the image moves its camera_info with it, as ``image_transport::CameraSubscriber`` does.
* A transport's topic is the image topic plus ``/<transport>``: ``/cam/left/image_rect/compressed``.
"""

from __future__ import annotations


def camera_info_topic(image_topic: str) -> str:
    """The camera_info topic beside ``image_topic`` (absolute stays absolute, relative relative).

    >>> camera_info_topic("/cam/left/image_rect_color")
    '/cam/left/camera_info'
    >>> camera_info_topic("left/image_rect")
    'left/camera_info'
    """
    name = image_topic.rstrip("/")
    if not name:
        raise ValueError("an image topic needs a name")
    namespace, _, _ = name.rpartition("/")
    if namespace:
        return f"{namespace}/camera_info"
    return "/camera_info" if name.startswith("/") else "camera_info"


def transport_topic(image_topic: str, transport: str) -> str:
    """The topic of ``image_topic`` over an image_transport ``transport`` (``raw``: itself)."""
    return image_topic if transport == "raw" else f"{image_topic.rstrip('/')}/{transport}"
