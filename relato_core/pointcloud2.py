"""sensor_msgs/PointCloud2 <-> numpy, duck-typed over rclpy and rosbags messages.

ROS-free everywhere (no ROS or bag module is imported, not even inside a function): reading
takes any object with the attributes of PointCloud2 (``header``, ``height``, ``width``,
``fields``, ``is_bigendian``, ``point_step``, ``row_step``, ``data``, ``is_dense``): rclpy
messages, the dataclasses of ``rosbags.typesys``, tests' own. Writing builds the message from
the classes the caller passes (``types``, keyed by the ROS type names of
:data:`MESSAGE_TYPES`): the node side gives rclpy's (``relato_ros.pointcloud``), the bag side a
rosbags typestore's ``types``.

Reading builds one numpy structured dtype (the x/y/z/intensity fields at their offsets, item
size ``point_step``, the message's byte order) and views ``data`` through it with the message's
row and point strides: no per-point Python loop, no copy of the raw buffer where ``data`` already
exposes one (``bytes``, ``bytearray``, ``array.array``, numpy arrays).

Per-point times (asked for with ``cloud_to_numpy(msg, with_times=True)``): the drivers' own
fields, :data:`TIME_FIELDS` (their conventions are :mod:`relato_core.point_times`'), converted
to float64 seconds relative to the header stamp.
"""

from __future__ import annotations

import array
import dataclasses
import itertools
import operator
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from relato_core.errors import DataError
from relato_core.point_times import CONVENTIONS, TIME_FIELDS, TimeConvention, to_seconds

__all__ = [
    'DATATYPES',
    'INTENSITY_NAMES',
    'MAX_FIELDS',
    'MAX_POINT_STEP',
    'MESSAGE_TYPES',
    'CONVENTIONS',
    'TIME_FIELDS',
    'Cloud',
    'CloudFormatError',
    'TimeConvention',
    'TimeField',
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
# The classes :func:`numpy_to_cloud` builds, by their ROS type names (the keys of a rosbags
# typestore's ``types``).
MESSAGE_TYPES = (
    'sensor_msgs/msg/PointCloud2',
    'sensor_msgs/msg/PointField',
    'std_msgs/msg/Header',
    'builtin_interfaces/msg/Time',
)


TimeField = TimeConvention
"""The former name of :class:`~relato_core.point_times.TimeConvention` (same class)."""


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
        times: ``(N,)`` float64 seconds of each point relative to ``stamp_ns`` (negative: before
            it), as the message's time field says (not checked for finiteness or order); None
            unless read with ``with_times=True`` from a message that has one of
            :data:`TIME_FIELDS`.
        time_field: the name of the field ``times`` came from (a key of :data:`TIME_FIELDS`),
            or None.
    """

    xyz: np.ndarray
    intensity: np.ndarray | None
    frame_id: str
    stamp_ns: int
    num_raw: int
    num_dropped: int
    times: np.ndarray | None = None
    time_field: str | None = None

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds of a ``builtin_interfaces/Time`` (anything with ``sec`` and ``nanosec``)."""
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def ns_to_stamp(ns: int, time_type: type) -> Any:
    """A ``builtin_interfaces/Time`` for ``ns`` nanoseconds (``nanosec`` always in [0, 1e9)).

    Args:
        ns: nanoseconds since the epoch (may be negative).
        time_type: the Time class to build (rclpy's or a rosbags dataclass).
    """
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


def _read_fields(
    msg: Any, point_step: int, with_times: bool = False
) -> dict[str, tuple[int, int]]:
    """Validates every declared field; returns ``name -> (offset, datatype)`` of those read.

    Those read: x, y, z, the intensity names and, ``with_times``, the time names.
    """
    try:
        fields = list(itertools.islice(msg.fields, MAX_FIELDS + 1))
    except AttributeError as err:
        raise CloudFormatError('PointCloud2 has no fields') from err
    except TypeError as err:
        raise CloudFormatError('PointCloud2.fields is not a sequence') from err
    if len(fields) > MAX_FIELDS:
        raise CloudFormatError(f'PointCloud2 declares more than {MAX_FIELDS} fields')
    found: dict[str, tuple[int, int]] = {}
    wanted = {'x', 'y', 'z', *INTENSITY_NAMES, *(TIME_FIELDS if with_times else ())}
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
        if with_times and name in TIME_FIELDS and count >= 1:
            convention = TIME_FIELDS[name]
            if datatype not in convention.datatypes or count != 1:
                expected = ' or '.join(_datatype_name(d) for d in convention.datatypes)
                raise CloudFormatError(
                    f'time field {name!r} is {_datatype_name(datatype)} x {count}; '
                    f'{convention.driver} writes {name!r} as one {expected}'
                )
        if name in wanted and count >= 1:
            if name in found:
                raise CloudFormatError(f'field {name!r} is declared twice')
            found[name] = (offset, datatype)
    missing = [axis for axis in ('x', 'y', 'z') if axis not in found]
    if missing:
        names = [getattr(f, 'name', '?') for f in fields]
        raise CloudFormatError(f'PointCloud2 lacks field(s) {missing} (has {names})')
    return found


def _datatype_name(datatype: int) -> str:
    return {**_NAMES, _FLOAT32: 'FLOAT32', _FLOAT64: 'FLOAT64'}.get(datatype, str(datatype))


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


def _layout(msg: Any, max_points: int) -> tuple[int, int, int, int]:
    """``(height, width, point_step, row_step)`` of ``msg``, checked against each other."""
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
    return height, width, point_step, row_step


def _points(
    msg: Any, fields: dict[str, tuple[int, int]], names: list[str], layout: tuple[int, ...]
) -> np.ndarray:
    """``(width * height,)`` structured view of ``msg.data`` with the fields ``names`` (a
    copy of nothing: the rows and points at their strides)."""
    height, width, point_step, row_step = layout
    num_raw = width * height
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
    dtype = np.dtype(
        {
            'names': names,
            'formats': [order + DATATYPES[fields[n][1]][0] for n in names],
            'offsets': [fields[n][0] for n in names],
            'itemsize': point_step,
        }
    )
    if not num_raw:
        return np.zeros(0, dtype=dtype)
    return np.ndarray(
        shape=(height, width), dtype=dtype, buffer=buffer, strides=(row_step, point_step)
    ).reshape(-1)


def cloud_to_numpy(
    msg: Any,
    *,
    drop_invalid: bool = True,
    max_points: int = 5_000_000,
    with_times: bool = False,
) -> Cloud:
    """Reads a PointCloud2 message (rclpy, rosbags or any object with its fields).

    Accepts x/y/z as FLOAT32 or FLOAT64, an intensity named ``intensity``, ``i`` or
    ``reflectance`` of any numeric datatype (or none), ignores other fields (``ring``, ``t``,
    padding) unless asked for the times, any consistent ``point_step``, organized clouds with
    row padding, big-endian data.

    Args:
        msg: the message.
        drop_invalid: drop points with a non-finite or all-zero xyz (counted in ``num_dropped``).
        max_points: clouds declaring more points (``width * height``) are rejected.
        with_times: also read the per-point time of the first of :data:`TIME_FIELDS` the
            message has (Ouster ``t``, Velodyne ``time``, Hesai ``timestamp``, Livox
            ``offset_time``) into ``Cloud.times`` (seconds relative to the header stamp) and
            ``Cloud.time_field``; without one both stay None.

    Returns:
        The cloud; ``N = 0`` (not an error) when every point was dropped.

    Raises:
        CloudFormatError: the layout is inconsistent or unreadable (the message says which part),
            or, ``with_times``, the time field has another datatype than its driver writes.
    """
    frame_id, stamp_ns = _header(msg)
    height, width, point_step, row_step = _layout(msg, max_points)
    num_raw = width * height
    fields = _read_fields(msg, point_step, with_times)
    intensity_name = next((n for n in INTENSITY_NAMES if n in fields), None)
    time_name = next((n for n in TIME_FIELDS if n in fields), None) if with_times else None
    names = ['x', 'y', 'z'] + [n for n in (intensity_name, time_name) if n]
    points = _points(msg, fields, names, (height, width, point_step, row_step))
    xyz = np.empty((num_raw, 3), dtype=np.float64)
    intensity = times = None
    # Signalling NaNs raise 'invalid' in casts; float64 beyond float32 raises 'over' (-> inf).
    with np.errstate(over='ignore', invalid='ignore'):
        xyz[:, 0] = points['x']
        xyz[:, 1] = points['y']
        xyz[:, 2] = points['z']
        if intensity_name:
            intensity = points[intensity_name].astype(np.float32)
    if time_name:
        times = to_seconds(points[time_name], time_name, stamp_ns)
    num_dropped = 0
    if drop_invalid and num_raw:
        with np.errstate(invalid='ignore'):
            x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]  # by column: ~10x all/any(axis=1)
            keep = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
            keep &= (x != 0.0) | (y != 0.0) | (z != 0.0)
        if not keep.all():
            num_dropped = int(num_raw - np.count_nonzero(keep))
            xyz = xyz[keep]
            intensity = intensity[keep] if intensity is not None else None
            times = times[keep] if times is not None else None
    return Cloud(xyz, intensity, frame_id, stamp_ns, num_raw, num_dropped, times, time_name)


def _message_classes(types: Mapping[str, type]) -> tuple[type, type, type, type]:
    """(PointCloud2, PointField, Header, Time) of ``types``."""
    try:
        return tuple(types[name] for name in MESSAGE_TYPES)  # type: ignore[return-value]
    except (KeyError, TypeError) as err:
        raise TypeError(
            f'types must map each of {MESSAGE_TYPES} to its message class: {err!r}'
        ) from err


def numpy_to_cloud(
    xyz: np.ndarray,
    intensity: np.ndarray | None = None,
    *,
    frame_id: str,
    stamp_ns: int,
    types: Mapping[str, type],
) -> Any:
    """Writes points as a PointCloud2: x, y, z (and intensity) FLOAT32, point_step 16, height 1.

    Without intensity the last 4 bytes of each point are padding (PCL's PointXYZ layout), so a
    round trip gives ``intensity=None`` back.

    Args:
        xyz: ``(N, 3)`` points.
        intensity: ``(N,)`` or None.
        frame_id: ``header.frame_id``.
        stamp_ns: ``header.stamp`` in nanoseconds.
        types: the message classes to build, by ROS type name (:data:`MESSAGE_TYPES`): rclpy's
            (``relato_ros.pointcloud.ros_types()``) or a rosbags typestore's ``types``. A
            dataclass PointCloud2 (rosbags) gets ``data`` as a uint8 array, others as bytes.

    Returns:
        The message; ``is_dense`` is True when every value is finite.

    Raises:
        CloudFormatError: ``xyz`` is not ``(N, 3)`` or ``intensity`` not ``(N,)``.
        TypeError: ``types`` lacks one of :data:`MESSAGE_TYPES`.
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
    cloud_type, field_type, header_type, time_type = _message_classes(types)
    is_rosbags = dataclasses.is_dataclass(cloud_type)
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
