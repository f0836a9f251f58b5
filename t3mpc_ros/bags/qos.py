"""QoS of the recorded topics: rclpy's profiles as rosbags' offered QoS in the bag's metadata."""

from typing import Sequence

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                QosReliability, QosTime)

# QoS of the eager subscriptions (what the topics are published with, docs/graph.md); the
# depth is the recorder's queue_depth.  /clock: the plant publishes it RELIABLE (depth 10).
OFFERED_DEPTH = 10


def _enum(kind, policy) -> object:
    """Map an rclpy QoS policy enum to the rosbags enum of the same name (UNKNOWN if none)."""
    return kind.__members__.get(getattr(policy, 'name', ''), kind.UNKNOWN)


def _qos_time(duration) -> QosTime:
    nanoseconds = int(duration.nanoseconds)
    return QosTime(nanoseconds // 1_000_000_000, nanoseconds % 1_000_000_000)


def to_rosbags_qos(profile: QoSProfile) -> Qos:
    """
    Return an rclpy QoS profile as a rosbags :class:`~rosbags.interfaces.Qos`.

    Durations keep their nanoseconds (rmw's "infinite", 2^63 - 1 ns, becomes
    sec 9223372036, nsec 854775807, as rosbag2 writes it).
    """
    return Qos(history=_enum(QosHistory, profile.history), depth=int(profile.depth),
               reliability=_enum(QosReliability, profile.reliability),
               durability=_enum(QosDurability, profile.durability),
               deadline=_qos_time(profile.deadline), lifespan=_qos_time(profile.lifespan),
               liveliness=_enum(QosLiveliness, profile.liveliness),
               liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration),
               avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions))


def documented_qos(depth: int) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def adapted_qos(offered: Sequence[QoSProfile], depth: int) -> QoSProfile:
    """
    Return the subscription QoS that matches every offered profile (as ``ros2 bag`` does).

    RELIABLE only if every publisher is RELIABLE, TRANSIENT_LOCAL only if every one is;
    otherwise BEST_EFFORT / VOLATILE, which every publisher serves.
    """
    reliable = bool(offered) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = bool(offered) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
