"""ROS 2 bridge core: ivm's scores, events and heat maps as ROS 2 messages (no Zenoh; `service.py` is the service)."""

from .bridge import Bridge, RosMessage, ros_name

__all__ = ["Bridge", "RosMessage", "ros_name"]
