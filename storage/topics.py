"""Names of the tour file format, written once: topics, schemas, metadata and attachments.

See ``docs/tour-format.md``.
"""

from __future__ import annotations

__all__ = [
    "ALL_TOPICS",
    "CALIBRATION_TOPIC",
    "CAMERA_FRAME",
    "COLOR_TOPIC",
    "DEPTH_TOPIC",
    "GT_INSTANCES_TOPIC",
    "INSTANCES_ATTACHMENT",
    "INSTANCE_MAP_ATTACHMENT",
    "MAP_METADATA",
    "OBSERVED_MAP_ATTACHMENT",
    "POSE_TOPIC",
    "QUESTIONS_ATTACHMENT",
    "ROS_CAMERA_INFO",
    "ROS_COMPRESSED_IMAGE",
    "ROS_IMAGE",
    "ROS_ODOMETRY",
    "ROS_POSE_STAMPED",
    "ROS_TF",
    "SCHEMA_CALIBRATION",
    "SCHEMA_COMPRESSED_IMAGE",
    "SCHEMA_FRAME_TRANSFORM",
    "SCHEMA_FRAME_TRANSFORMS",
    "SCHEMA_POSE_IN_FRAME",
    "SCHEMA_RAW_IMAGE",
    "SEMANTIC_MAP_ATTACHMENT",
    "TF_STATIC_TOPIC",
    "TF_TOPIC",
    "TOUR_METADATA",
    "WORLD_FRAME",
]

COLOR_TOPIC = "/camera/color"
DEPTH_TOPIC = "/camera/depth"
CALIBRATION_TOPIC = "/camera/calibration"
POSE_TOPIC = "/camera/pose"
GT_INSTANCES_TOPIC = "/gt/instances"
ALL_TOPICS = (COLOR_TOPIC, DEPTH_TOPIC, CALIBRATION_TOPIC, POSE_TOPIC, GT_INSTANCES_TOPIC)

SCHEMA_COMPRESSED_IMAGE = "foxglove.CompressedImage"
SCHEMA_RAW_IMAGE = "foxglove.RawImage"
SCHEMA_CALIBRATION = "foxglove.CameraCalibration"
SCHEMA_FRAME_TRANSFORM = "foxglove.FrameTransform"
SCHEMA_FRAME_TRANSFORMS = "foxglove.FrameTransforms"
SCHEMA_POSE_IN_FRAME = "foxglove.PoseInFrame"

# ROS 2 (profile ros2, schema encoding ros2msg, message encoding cdr)
ROS_IMAGE = "sensor_msgs/msg/Image"
ROS_COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
ROS_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ROS_TF = "tf2_msgs/msg/TFMessage"
ROS_POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ROS_ODOMETRY = "nav_msgs/msg/Odometry"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"

WORLD_FRAME = "world"
CAMERA_FRAME = "camera"  # the camera optical frame (OpenCV: x right, y down, z forward)

MAP_METADATA = "emqa.map"
TOUR_METADATA = "emqa.tour"
SEMANTIC_MAP_ATTACHMENT = "gt/semantic_map.png"
INSTANCE_MAP_ATTACHMENT = "gt/instance_map.png"
INSTANCES_ATTACHMENT = "gt/instances.json"
QUESTIONS_ATTACHMENT = "gt/questions.json"
OBSERVED_MAP_ATTACHMENT = "gt/observed_map.png"  # uint8 0/1, cells the tour observed
