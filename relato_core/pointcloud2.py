"""sensor_msgs/PointCloud2 <-> numpy, duck-typed over rclpy and rosbags messages.

ROS-free at import time: the node passes rclpy messages, the bag tools pass the dataclasses of
``rosbags.typesys``, tests pass either. Only the attributes of PointCloud2 are read (``header``,
``height``, ``width``, ``fields``, ``is_bigendian``, ``point_step``, ``row_step``, ``data``,
``is_dense``), so any object carrying them works.

Reading builds one numpy structured dtype (the x/y/z/intensity fields at their offsets, item
size ``point_step``, the message's byte order) and views ``data`` through it with the message's
row and point strides: no per-point Python loop, no copy of the raw buffer where ``data`` already
exposes one (``bytes``, ``bytearray``, ``array.array``, numpy arrays).
"""

from __future__ import annotations

import array
import dataclasses
import itertools
import operator
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from relato_core.errors import DataError

__all__ = [
    'DATATYPES',
    'INTENSITY_NAMES',
    'MAX_FIELDS',
    'MAX_POINT_STEP',
    'Cloud',
    'CloudFormatError',
    'cloud_to_numpy',
    'ns_to_stamp',
    'numpy_to_cloud',
    'stamp_to_ns',
]

# sensor_msgs/PointField datatype codes -> (numpy kind + size, byte size).
DATATYPES: dict[int, tuple[str, int]] = {
    1: ('i1', 1),  # INT8
    2: ('u1', 1),  # UINT8
    3: ('i2', 2),  # INT16
    4: ('u2', 2),  # UINT16
    5: ('i4', 4),  # INT32
    6: ('u4', 4),  # UINT32
    7: ('f4', 4),  # FLOAT32
    8: ('f8', 8),  # FLOAT64
}
_FLOAT32, _FLOAT64 = 7, 8
_NAMES = {1: 'INT8', 2: 'UINT8', 3: 'INT16', 4: 'UINT16', 5: 'INT32', 6: 'UINT32'}
# Names drivers give the return strength, in order of preference.
INTENSITY_NAMES = ('intensity', 'i', 'reflectance')
MAX_POINT_STEP = 1 << 20  # bytes; anything larger is a corrupt header, not a point layout
MAX_FIELDS = 1024  # likewise for the number of declared fields
_NS = 1_000_000_000


class CloudFormatError(DataError):
    """A PointCloud2 whose layout cannot be read, or numpy input that cannot be written."""


@dataclass
class Cloud:
    """A point cloud read from a PointCloud2 message.

    Attributes:
        xyz: ``(N, 3)`` float64 points, in the message's frame (finite, non-zero when read with
            ``drop_invalid=True``).
        intensity: ``(N,)`` float32, or None when the message has no intensity field.
        frame_id: ``header.frame_id``.
        stamp_ns: ``header.stamp`` in nanoseconds.
        num_raw: points in the message (``width * height``).
        num_dropped: points dropped as non-finite or all-zero (``num_raw - N``).
    """

    xyz: np.ndarray
    intensity: np.ndarray | None
    frame_id: str
    stamp_ns: int
    num_raw: int
    num_dropped: int

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time`` (anything with ``sec`` and ``nanosec``)."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def ns_to_stamp(ns: int, time_type: type | None = None) -> Any:
    """A ``builtin_interfaces/Time`` for ``ns`` nanoseconds (``nanosec`` always in [0, 1e9)).

    Args:
        ns: nanoseconds since the epoch (may be negative).
        time_type: the Time class to build (rclpy's or a rosbags dataclass); rclpy's
            ``builtin_interfaces.msg.Time`` (imported lazily) when None.
    """
    if time_type is None:
        from builtin_interfaces.msg import Time as time_type  # noqa: N813 (lazy ROS import)
    sec, nanosec = divmod(int(ns), _NS)
    return time_type(sec=sec, nanosec=nanosec)


def _int_attr(obj: Any, name: str) -> int:
    try:
        value = getattr(obj, name)
    except AttributeError as err:
        raise CloudFormatError(f'PointCloud2 has no {name!r}') from err
    try:
        return operator.index(value)
    except TypeError as err:
        raise CloudFormatError(f'PointCloud2.{name} must be an integer, got {value!r}') from err


def _byte_buffer(data: Any) -> np.ndarray:
    """``data`` as a flat uint8 numpy array (a view wherever the input exposes a buffer)."""
    if isinstance(data, np.ndarray):
        if data.dtype == np.uint8:
            return data.reshape(-1)
        if data.dtype.kind in 'iub':
            if data.size and (data.min() < 0 or data.max() > 255):
                raise CloudFormatError('PointCloud2.data holds values outside 0..255')
            return data.reshape(-1).astype(np.uint8)
        raise CloudFormatError(f'PointCloud2.data has dtype {data.dtype}, expected uint8')
    if isinstance(data, (bytes, bytearray, memoryview, array.array)):
        view = memoryview(data)
        if view.format not in ('B', 'b', 'c') or view.itemsize != 1:
            raise CloudFormatError(f'PointCloud2.data has item format {view.format!r}, not bytes')
        try:
            return np.frombuffer(view, dtype=np.uint8)
        except (ValueError, TypeError, BufferError) as err:
            raise CloudFormatError('PointCloud2.data is not a contiguous byte buffer') from err
    if isinstance(data, (list, tuple)):
        try:
            values = np.asarray(data)
        except (ValueError, TypeError) as err:
            raise CloudFormatError('PointCloud2.data is not a sequence of byte values') from err
        if values.size == 0:
            return np.zeros(0, np.uint8)
        if values.ndim != 1 or values.dtype.kind not in 'iub':
            raise CloudFormatError('PointCloud2.data is not a sequence of byte values')
        return _byte_buffer(values)
    raise CloudFormatError(f'PointCloud2.data of type {type(data).__name__} is not a byte buffer')


def _read_fields(msg: Any, point_step: int) -> dict[str, tuple[int, int]]:
    """Validates every declared field; returns ``name -> (offset, datatype)`` of the first ones."""
    try:
        fields = list(itertools.islice(msg.fields, MAX_FIELDS + 1))
    except AttributeError as err:
        raise CloudFormatError('PointCloud2 has no fields') from err
    except TypeError as err:
        raise CloudFormatError('PointCloud2.fields is not a sequence') from err
    if len(fields) > MAX_FIELDS:
        raise CloudFormatError(f'PointCloud2 declares more than {MAX_FIELDS} fields')
    found: dict[str, tuple[int, int]] = {}
    wanted = {'x', 'y', 'z', *INTENSITY_NAMES}
    for index, field in enumerate(fields):
        name = getattr(field, 'name', None)
        if not isinstance(name, str):
            raise CloudFormatError(f'field #{index} has no string name: {name!r}')
        offset = _int_attr(field, 'offset')
        datatype = _int_attr(field, 'datatype')
        count = _int_attr(field, 'count')
        if datatype not in DATATYPES:
            raise CloudFormatError(
                f'field {name!r} has unknown datatype code {datatype} (expected 1..8)'
            )
        if offset < 0 or count < 0:
            raise CloudFormatError(f'field {name!r} has offset {offset} and count {count}')
        size = DATATYPES[datatype][1] * max(count, 1)
        if offset + size > point_step:
            raise CloudFormatError(
                f'field {name!r} (offset {offset}, {size} bytes) exceeds point_step {point_step}'
            )
        if name in ('x', 'y', 'z'):
            if datatype not in (_FLOAT32, _FLOAT64):
                raise CloudFormatError(
                    f'field {name!r} has datatype {_NAMES[datatype]}; x/y/z must be FLOAT32 or '
                    'FLOAT64'
                )
            if count != 1:
                raise CloudFormatError(f'field {name!r} has count {count}; x/y/z need count 1')
        if name in wanted and count >= 1:
            if name in found:
                raise CloudFormatError(f'field {name!r} is declared twice')
            found[name] = (offset, datatype)
    missing = [axis for axis in ('x', 'y', 'z') if axis not in found]
    if missing:
        names = [getattr(f, 'name', '?') for f in fields]
        raise CloudFormatError(f'PointCloud2 lacks field(s) {missing} (has {names})')
    return found


def _header(msg: Any) -> tuple[str, int]:
    try:
        header = msg.header
        frame_id = header.frame_id
        stamp_ns = stamp_to_ns(header.stamp)
    except (AttributeError, TypeError, ValueError, OverflowError) as err:
        raise CloudFormatError(f'PointCloud2 header is malformed: {err}') from err
    if not isinstance(frame_id, str):
        raise CloudFormatError(f'header.frame_id must be a string, got {frame_id!r}')
    return frame_id, stamp_ns


def cloud_to_numpy(msg: Any, *, drop_invalid: bool = True, max_points: int = 5_000_000) -> Cloud:
    """Reads a PointCloud2 message (rclpy, rosbags or any object with its fields).

    Accepts x/y/z as FLOAT32 or FLOAT64, an intensity named ``intensity``, ``i`` or
    ``reflectance`` of any numeric datatype (or none), ignores other fields (``ring``, ``t``,
    padding), any consistent ``point_step``, organized clouds with row padding, big-endian data.

    Args:
        msg: the message.
        drop_invalid: drop points with a non-finite or all-zero xyz (counted in ``num_dropped``).
        max_points: clouds declaring more points (``width * height``) are rejected.

    Returns:
        The cloud; ``N = 0`` (not an error) when every point was dropped.

    Raises:
        CloudFormatError: the layout is inconsistent or unreadable (the message says which part).
    """
    frame_id, stamp_ns = _header(msg)
    height = _int_attr(msg, 'height')
    width = _int_attr(msg, 'width')
    point_step = _int_attr(msg, 'point_step')
    row_step = _int_attr(msg, 'row_step')
    if height < 0 or width < 0:
        raise CloudFormatError(f'negative cloud size: width {width}, height {height}')
    if point_step <= 0 or point_step > MAX_POINT_STEP:
        raise CloudFormatError(f'point_step {point_step} is not in 1..{MAX_POINT_STEP} bytes')
    num_raw = width * height
    if num_raw > max_points:
        raise CloudFormatError(
            f'cloud declares {num_raw} points ({width} x {height}), more than max_points '
            f'{max_points}'
        )
    if row_step < width * point_step:
        raise CloudFormatError(
            f'row_step {row_step} < width * point_step = {width} * {point_step}'
        )
    fields = _read_fields(msg, point_step)
    try:
        raw = msg.data
    except AttributeError as err:
        raise CloudFormatError('PointCloud2 has no data') from err
    buffer = _byte_buffer(raw)
    if num_raw and buffer.size < row_step * height:
        raise CloudFormatError(
            f'data holds {buffer.size} bytes, less than row_step * height = '
            f'{row_step} * {height} = {row_step * height}'
        )
    order = '>' if bool(getattr(msg, 'is_bigendian', False)) else '<'
    intensity_name = next((n for n in INTENSITY_NAMES if n in fields), None)
    names = ['x', 'y', 'z'] + ([intensity_name] if intensity_name else [])
    dtype = np.dtype(
        {
            'names': names,
            'formats': [order + DATATYPES[fields[n][1]][0] for n in names],
            'offsets': [fields[n][0] for n in names],
            'itemsize': point_step,
        }
    )
    if num_raw:
        points = np.ndarray(
            shape=(height, width), dtype=dtype, buffer=buffer, strides=(row_step, point_step)
        ).reshape(-1)
    else:
        points = np.zeros(0, dtype=dtype)
    xyz = np.empty((num_raw, 3), dtype=np.float64)
    intensity = None
    # Signalling NaNs raise 'invalid' in casts; float64 beyond float32 raises 'over' (-> inf).
    with np.errstate(over='ignore', invalid='ignore'):
        xyz[:, 0] = points['x']
        xyz[:, 1] = points['y']
        xyz[:, 2] = points['z']
        if intensity_name:
            intensity = points[intensity_name].astype(np.float32)
    num_dropped = 0
    if drop_invalid and num_raw:
        with np.errstate(invalid='ignore'):
            keep = np.isfinite(xyz).all(axis=1) & (xyz != 0.0).any(axis=1)
        if not keep.all():
            num_dropped = int(num_raw - np.count_nonzero(keep))
            xyz = xyz[keep]
            intensity = intensity[keep] if intensity is not None else None
    return Cloud(xyz, intensity, frame_id, stamp_ns, num_raw, num_dropped)


def _message_classes(msg_type: type | None) -> tuple[type, type, type, type, bool]:
    """(PointCloud2, PointField, Header, Time, is_rosbags) matching ``msg_type``."""
    if msg_type is None:
        from sensor_msgs.msg import PointCloud2 as msg_type  # noqa: N813 (lazy ROS import)
    if dataclasses.is_dataclass(msg_type):
        # rosbags: the sibling classes live in the same generated module as msg_type.
        module = sys.modules.get(msg_type.__module__)
        names = ('sensor_msgs__msg__PointField', 'std_msgs__msg__Header')
        names += ('builtin_interfaces__msg__Time',)
        classes = [getattr(module, name, None) for name in names]
        if any(c is None for c in classes):
            from rosbags.typesys import Stores, get_typestore

            types = get_typestore(Stores.ROS2_JAZZY).types
            classes = [
                types['sensor_msgs/msg/PointField'],
                types['std_msgs/msg/Header'],
                types['builtin_interfaces/msg/Time'],
            ]
        return msg_type, classes[0], classes[1], classes[2], True
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import PointField
    from std_msgs.msg import Header

    return msg_type, PointField, Header, Time, False


def numpy_to_cloud(
    xyz: np.ndarray,
    intensity: np.ndarray | None = None,
    *,
    frame_id: str,
    stamp_ns: int,
    msg_type: type | None = None,
) -> Any:
    """Writes points as a PointCloud2: x, y, z (and intensity) FLOAT32, point_step 16, height 1.

    Without intensity the last 4 bytes of each point are padding (PCL's PointXYZ layout), so a
    round trip gives ``intensity=None`` back.

    Args:
        xyz: ``(N, 3)`` points.
        intensity: ``(N,)`` or None.
        frame_id: ``header.frame_id``.
        stamp_ns: ``header.stamp`` in nanoseconds.
        msg_type: the PointCloud2 class to build: rclpy's ``sensor_msgs.msg.PointCloud2``
            (imported lazily when None) or a rosbags ``sensor_msgs__msg__PointCloud2``.

    Returns:
        The message; ``is_dense`` is True when every value is finite.

    Raises:
        CloudFormatError: ``xyz`` is not ``(N, 3)`` or ``intensity`` not ``(N,)``.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise CloudFormatError(f'xyz must be (N, 3), got shape {xyz.shape}')
    num = xyz.shape[0]
    if intensity is not None:
        intensity = np.asarray(intensity)
        if intensity.shape != (num,):
            raise CloudFormatError(f'intensity must be ({num},), got shape {intensity.shape}')
    packed = np.zeros((num, 4), dtype='<f4')
    with np.errstate(over='ignore', invalid='ignore'):  # beyond float32 -> inf, not dense
        packed[:, :3] = xyz
        if intensity is not None:
            packed[:, 3] = intensity
    cloud_type, field_type, header_type, time_type, is_rosbags = _message_classes(msg_type)
    names = ('x', 'y', 'z', 'intensity') if intensity is not None else ('x', 'y', 'z')
    fields = [
        field_type(name=name, offset=4 * k, datatype=_FLOAT32, count=1)
        for k, name in enumerate(names)
    ]
    data = packed.reshape(-1).view(np.uint8)
    header = header_type(stamp=ns_to_stamp(stamp_ns, time_type), frame_id=frame_id)
    return cloud_type(
        header=header,
        height=1,
        width=num,
        fields=fields,
        is_bigendian=False,
        point_step=16,
        row_step=16 * num,
        data=data if is_rosbags else data.tobytes(),
        is_dense=bool(np.isfinite(packed).all()),
    )
