"""
Conversions between numpy arrays and the package's messages (no rclpy).

Time stamps, geometry_msgs Vector3 / Vector3Stamped / Twist / TwistStamped and std_msgs
Float64MultiArray with a labelled layout (a strict parser: :func:`from_multiarray`).
"""

import array
from typing import Any, NamedTuple, Optional, Sequence, Tuple

from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import Twist, TwistStamped, Vector3, Vector3Stamped
import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout


def stamp_to_seconds(stamp: TimeMsg) -> float:
    """Return a builtin_interfaces/Time as seconds (float; ns resolution below ~100 days)."""
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp(seconds: float) -> TimeMsg:
    """Return seconds >= 0 as a builtin_interfaces/Time, rounded to the nanosecond."""
    nanoseconds = int(round(seconds * 1e9))
    if nanoseconds < 0:
        raise ValueError('a ROS time stamp must be >= 0 s, got {!r}'.format(seconds))
    return TimeMsg(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def _vector3_values(values: Any, what: str) -> np.ndarray:
    data = np.asarray(values, dtype=np.float64)
    if data.shape != (3,):
        raise ValueError('{}: expected 3 values, got shape {}'.format(what, data.shape))
    return data


def to_vector3(values: Any) -> Vector3:
    """Return a geometry_msgs/Vector3 from 3 values (shape (3,))."""
    x, y, z = _vector3_values(values, 'Vector3')
    return Vector3(x=float(x), y=float(y), z=float(z))


def from_vector3(msg: Vector3) -> np.ndarray:
    """Return a geometry_msgs/Vector3 as a float64 array of shape (3,)."""
    return np.array([msg.x, msg.y, msg.z], dtype=np.float64)


def to_vector3_stamped(values: Any, stamp: TimeMsg, frame_id: str = '') -> Vector3Stamped:
    """Return a geometry_msgs/Vector3Stamped from 3 values, a stamp and a frame id."""
    msg = Vector3Stamped(vector=to_vector3(values))
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    return msg


def from_vector3_stamped(msg: Vector3Stamped) -> Tuple[float, np.ndarray]:
    """Return (stamp in seconds, values of shape (3,)) of a geometry_msgs/Vector3Stamped."""
    return stamp_to_seconds(msg.header.stamp), from_vector3(msg.vector)


def to_twist(linear: Any, angular: Any) -> Twist:
    """Return a geometry_msgs/Twist from linear [m/s] and angular [rad/s] vectors (3,) each."""
    return Twist(linear=to_vector3(linear), angular=to_vector3(angular))


def to_twist_stamped(linear: Any, angular: Any, stamp: TimeMsg,
                     frame_id: str = '') -> TwistStamped:
    """Return a geometry_msgs/TwistStamped (what Jazzy's ros2_control takes on cmd_vel)."""
    msg = TwistStamped(twist=to_twist(linear, angular))
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    return msg


def from_twist(msg: Any) -> Tuple[np.ndarray, np.ndarray]:
    """Return (linear (3,), angular (3,)) of a geometry_msgs/Twist or TwistStamped."""
    twist = msg.twist if isinstance(msg, TwistStamped) else msg
    return from_vector3(twist.linear), from_vector3(twist.angular)


class MultiArray(NamedTuple):
    """A parsed Float64MultiArray: the data_offset padding and the array shaped by the dims."""

    padding: np.ndarray     # shape (data_offset,)
    array: np.ndarray       # shape (dim[0].size, dim[1].size, ...)


def to_multiarray(values: Any, labels: Sequence[str],
                  padding: Sequence[float] = ()) -> Float64MultiArray:
    """
    Return a std_msgs/Float64MultiArray holding ``values`` row-major with a labelled layout.

    Dimension i gets ``label=labels[i]``, ``size=values.shape[i]`` and the ROS convention
    ``stride = size[i] * size[i+1] * ...`` (so ``dim[0].stride`` is the element count).
    ``padding`` fills the first ``data_offset`` elements (e.g. a sample index and time).

    :param values: array with one axis per label (a scalar needs no label and is rejected).
    :param labels: one label per axis.
    :param padding: values placed before the array; ``layout.data_offset = len(padding)``.
    """
    data = np.asarray(values, dtype=np.float64)
    if data.ndim != len(labels) or data.ndim == 0:
        raise ValueError('Float64MultiArray: {} labels for an array of shape {}'.format(
            len(labels), data.shape))
    strides = np.cumprod(data.shape[::-1])[::-1]
    layout = MultiArrayLayout(
        dim=[MultiArrayDimension(label=str(label), size=int(size), stride=int(stride))
             for label, size, stride in zip(labels, data.shape, strides)],
        data_offset=len(padding))
    return Float64MultiArray(layout=layout, data=_multiarray_data(data, padding))


def _multiarray_data(data: np.ndarray, padding: Sequence[float]) -> array.array:
    """Return a Float64MultiArray's data: ``padding``, then ``data`` row-major."""
    body = array.array('d', padding)
    body.frombytes(np.ascontiguousarray(data).tobytes())
    return body


class MultiArrayBuffer:
    """
    One Float64MultiArray of a publisher, refilled per message (:func:`to_multiarray`'s layout).

    Building the layout (a MultiArrayLayout and its dimensions, every field checked by the
    generated setters) cost more than the rest of a message; a publisher's arrays keep their
    shape, so the layout is built again only when the shape or padding changes.  The message
    is this buffer's own (publish serializes at once): reuse it only for one publisher.

    :param labels: one label per axis, as for :func:`to_multiarray`.
    """

    def __init__(self, labels: Sequence[str]):
        self.labels = tuple(labels)
        self.msg: Optional[Float64MultiArray] = None
        self._key: Optional[Tuple[Tuple[int, ...], int]] = None

    def fill(self, values: Any, padding: Sequence[float] = ()) -> Float64MultiArray:
        """Return the message holding ``values`` after ``padding`` (the buffer's message)."""
        data = np.asarray(values, dtype=np.float64)
        key = (data.shape, len(padding))
        if key != self._key:
            self.msg = to_multiarray(data, self.labels, padding)
            self._key = key
            return self.msg
        self.msg.data = _multiarray_data(data, padding)
        return self.msg


def from_multiarray(msg: Float64MultiArray, labels: Sequence[str],
                    sizes: Optional[Sequence[Optional[int]]] = None,
                    padding: int = 0) -> MultiArray:
    """
    Parse a std_msgs/Float64MultiArray, strictly: any layout mismatch raises ValueError.

    Checks the labels, the sizes (where given; None accepts any), the row-major strides of
    :func:`to_multiarray`, ``data_offset == padding`` and the data length.

    :param msg: the message.
    :param labels: expected dimension labels, in order.
    :param sizes: expected size per dimension, None entries for free sizes.
    :param padding: expected data_offset.
    :returns: :class:`MultiArray` with copies (the message may be reused by rclpy).
    """
    layout = msg.layout
    got = [d.label for d in layout.dim]
    if got != list(labels):
        raise ValueError('Float64MultiArray: dims labelled {} but expected {}'.format(
            got, list(labels)))
    shape = tuple(d.size for d in layout.dim)
    if sizes is not None:
        if len(sizes) != len(shape):
            raise ValueError('Float64MultiArray: {} sizes given for {} dims'.format(
                len(sizes), len(shape)))
        for dim, size in zip(layout.dim, sizes):
            if size is not None and dim.size != size:
                raise ValueError('Float64MultiArray: dim {!r} has size {}, expected {}'.format(
                    dim.label, dim.size, size))
    expected_strides = [int(s) for s in np.cumprod(shape[::-1])[::-1]] if shape else []
    strides = [d.stride for d in layout.dim]
    if strides != expected_strides:
        raise ValueError('Float64MultiArray: strides {} are not the row-major {} of sizes '
                         '{}'.format(strides, expected_strides, list(shape)))
    if layout.data_offset != padding:
        raise ValueError('Float64MultiArray: data_offset is {}, expected {}'.format(
            layout.data_offset, padding))
    count = int(np.prod(shape)) if shape else 0
    data = np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.empty(0)
    if data.size != padding + count:
        raise ValueError('Float64MultiArray: {} data elements, the layout needs {}'.format(
            data.size, padding + count))
    return MultiArray(padding=data[:padding].copy(), array=data[padding:].reshape(shape).copy())
