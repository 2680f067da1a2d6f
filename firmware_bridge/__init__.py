"""The serial pose link: protocol codec, streamer, C99 decoder.

    from firmware_bridge import PoseStreamer, Pose, Status, message_from_result, pose_from_rt
    s = PoseStreamer("/dev/ttyACM0", baudrate=115200, rate_hz=30, heartbeat_hz=1.0,
                     queue_size=64, camera_to_base=None)   # or a 4x4 / .json / .npy
    s.start()
    s.submit(pose_from_rt(obj_id, R, t, Status.OK, confidence, frame_seq, capture_ts_us, latency_us))
    s.submit(message_from_result(result, frame_seq, capture_ts_us, latency_us))  # POSE or STATUS, its instance
    s.stats(); s.close()

Wire format: PROTOCOL.md (version 3: POSE says its frame, TargetFrame CAMERA or BASE, and
POSE / STATUS which instance of the object in the camera frame they are).
Controller side: c/rcvlink.h, c/pose_decoder.
"""
from .protocol import (Decoder, Heartbeat, LinkState, ErrorFlag, MsgType, ObjectStatus, Ping, Pong, Pose,
                       SelectObjects, SetRate, Status, TargetFrame, decode, encode)
from .streamer import PoseStreamer, monotonic_us
from .transform import CameraToBase, TransformError, message_from_result, pose_from_rt

__all__ = ["Decoder", "Heartbeat", "LinkState", "ErrorFlag", "MsgType", "ObjectStatus", "Ping", "Pong", "Pose",
           "SelectObjects", "SetRate", "Status", "TargetFrame", "decode", "encode", "PoseStreamer", "monotonic_us",
           "CameraToBase", "TransformError", "message_from_result", "pose_from_rt"]
