"""Property-based fuzzing of the PointCloud2 conversion layer (the conversion layer).

Three generators:

* well-formed random layouts (rosbags dataclasses): the result must equal a per-point ``struct``
  decoder; each one is then broken in a known way and must be rejected with CloudFormatError;
* chaos (duck-typed objects): any attribute may be of the wrong type, negative, huge or missing;
* real rclpy messages with random (in-range) header values and random bytes.

Property everywhere: ``cloud_to_numpy`` returns a consistent Cloud (finite xyz, counts that add
up) or raises CloudFormatError; never another exception, never a hang (hypothesis ``deadline``).
Each generator also reads with ``with_times=True`` (what the node does while deskew is on): the
drivers' time fields (Ouster ``t``, Velodyne ``time``, Hesai ``timestamp``, Livox
``offset_time``) in their own datatypes or in wrong ones, NaN and huge values among them; the
well-formed layouts' times must equal a per-point ``struct`` decoding of the field.
"""

from __future__ import annotations

import array
import struct
import warnings
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from relato_core.pointcloud2 import TIME_FIELDS
from relato_ros.pointcloud import (
    DATATYPES,
    INTENSITY_NAMES,
    Cloud,
    CloudFormatError,
    cloud_to_numpy,
    ns_to_stamp,
)

TYPES = get_typestore(Stores.ROS2_JAZZY).types
BagCloud = TYPES['sensor_msgs/msg/PointCloud2']
BagField = TYPES['sensor_msgs/msg/PointField']
BagHeader = TYPES['std_msgs/msg/Header']
BagTime = TYPES['builtin_interfaces/msg/Time']

_STRUCT = {1: 'b', 2: 'B', 3: 'h', 4: 'H', 5: 'i', 6: 'I', 7: 'f', 8: 'd'}
FUZZ = settings(
    max_examples=200,
    deadline=3000,  # ms per example (normal: ~1 ms): a hang or a giant allocation fails
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,  # reproducible in CI; run with --hypothesis-seed to explore further
)


def check_cloud(cloud: Cloud, msg: object, drop_invalid: bool = True) -> None:
    """What every successful conversion must satisfy."""
    assert isinstance(cloud, Cloud)
    n = cloud.xyz.shape[0]
    assert cloud.xyz.dtype == np.float64 and cloud.xyz.shape == (n, 3)
    assert cloud.num_raw == int(msg.width) * int(msg.height)
    assert cloud.num_dropped + n == cloud.num_raw and cloud.num_dropped >= 0
    if drop_invalid:
        assert np.isfinite(cloud.xyz).all()
        assert not np.any(np.all(cloud.xyz == 0.0, axis=1))
    else:
        assert cloud.num_dropped == 0
    if cloud.intensity is not None:
        assert cloud.intensity.dtype == np.float32 and cloud.intensity.shape == (n,)
    if cloud.times is not None:
        assert cloud.times.dtype == np.float64 and cloud.times.shape == (n,)
        assert cloud.time_field in TIME_FIELDS
    else:
        assert cloud.time_field is None
    assert isinstance(cloud.frame_id, str) and isinstance(cloud.stamp_ns, int)


def convert(msg: object, **kwargs) -> Cloud | None:
    """``cloud_to_numpy`` that lets only CloudFormatError through (as None)."""
    with warnings.catch_warnings():
        warnings.simplefilter('error')  # a numpy RuntimeWarning would be a bug too
        try:
            cloud = cloud_to_numpy(msg, **kwargs)
        except CloudFormatError as err:
            assert str(err)  # a message, not a bare exception
            return None
    check_cloud(cloud, msg, kwargs.get('drop_invalid', True))
    return cloud


# --- well-formed layouts --------------------------------------------------------------------


@dataclass
class Layout:
    fields: list[tuple[str, int, int, int]]  # name, offset, datatype, count
    point_step: int
    width: int
    height: int
    row_step: int
    bigendian: bool
    data: bytes


special_floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e38, -3.4e38, 1e300, 5e-324, float('nan'), float('inf')]),
    st.floats(-200.0, 200.0, width=32),
)


@st.composite
def layouts(draw: st.DrawFn) -> Layout:
    specs: list[tuple[str, int, int]] = [
        (axis, draw(st.sampled_from([7, 8])), 1) for axis in ('x', 'y', 'z')
    ]
    for name in draw(st.lists(st.sampled_from(INTENSITY_NAMES), max_size=2, unique=True)):
        specs.append((name, draw(st.integers(1, 8)), draw(st.integers(1, 2))))
    others = ['ring', 'pad', '', *TIME_FIELDS]
    for name in draw(st.lists(st.sampled_from(others), max_size=3)):
        if name in TIME_FIELDS and draw(st.booleans()):  # the driver's own datatype
            specs.append((name, draw(st.sampled_from(TIME_FIELDS[name].datatypes)), 1))
        else:
            specs.append((name, draw(st.integers(1, 8)), draw(st.integers(0, 3))))
    specs = draw(st.permutations(specs))
    fields, offset = [], draw(st.integers(0, 3))
    for name, datatype, count in specs:
        fields.append((name, offset, datatype, count))
        offset += DATATYPES[datatype][1] * max(count, 1) + draw(st.integers(0, 3))
    point_step = offset + draw(st.integers(0, 8))
    height = draw(st.integers(0, 4))
    width = draw(st.integers(0, 12))
    row_step = width * point_step + draw(st.sampled_from([0, 0, 1, 3, 16]))
    bigendian = draw(st.booleans())
    buf = bytearray(draw(st.binary(min_size=1, max_size=8)) * (row_step * height + 8))
    buf = buf[: row_step * height + draw(st.integers(0, 5))]
    order = '>' if bigendian else '<'
    for r in range(height):
        for c in range(width):
            base = r * row_step + c * point_step
            for _name, off, datatype, _ in fields:
                if datatype in (7, 8) and draw(st.integers(0, 3)) > 0:
                    value = draw(special_floats)
                    if datatype == 7 and np.isfinite(value) and abs(value) > 3.4e38:
                        value = float('inf')
                    struct.pack_into(order + _STRUCT[datatype], buf, base + off, value)
            if draw(st.integers(0, 9)) == 0:  # an all-zero point now and then
                for name, off, datatype, _ in fields:
                    if name in ('x', 'y', 'z'):
                        struct.pack_into(order + _STRUCT[datatype], buf, base + off, 0.0)
    return Layout(fields, point_step, width, height, row_step, bigendian, bytes(buf))


def to_bag(layout: Layout, container: str = 'numpy', frame: str = 'lidar') -> object:
    payload = layout.data
    data = {
        'numpy': lambda: np.frombuffer(payload, np.uint8),
        'bytes': lambda: payload,
        'bytearray': lambda: bytearray(payload),
        'array': lambda: array.array('B', payload),
        'list': lambda: list(payload),
    }[container]()
    return BagCloud(
        header=BagHeader(stamp=BagTime(sec=12, nanosec=34), frame_id=frame),
        height=layout.height,
        width=layout.width,
        fields=[BagField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in layout.fields],
        is_bigendian=layout.bigendian,
        point_step=layout.point_step,
        row_step=layout.row_step,
        data=data,
        is_dense=False,
    )


def reference_times(layout: Layout) -> tuple[bool, np.ndarray | None]:
    """``with_times=True`` the slow obvious way: (readable, times before dropping). Unreadable:
    a time field with count >= 1 in another datatype than its driver's, or declared twice."""
    declared = [(n, o, d, c) for n, o, d, c in layout.fields if n in TIME_FIELDS and c >= 1]
    names = [n for n, _, _, _ in declared]
    if len(set(names)) < len(names) or any(
        d not in TIME_FIELDS[n].datatypes or c != 1 for n, _, d, c in declared
    ):
        return False, None
    name = next((n for n in TIME_FIELDS if n in names), None)
    if name is None:
        return True, None
    order = '>' if layout.bigendian else '<'
    off, dt = next((o, d) for n, o, d, _ in declared if n == name)
    values = [
        struct.unpack_from(
            order + _STRUCT[dt], layout.data, r * layout.row_step + c * layout.point_step + off
        )[0]
        for r in range(layout.height)
        for c in range(layout.width)
    ]
    convention = TIME_FIELDS[name]
    seconds = np.array(values, dtype=np.float64).reshape(-1)
    if convention.per_second != 1.0:
        seconds /= convention.per_second
    if convention.absolute:  # the header of to_bag: 12 s 34 ns
        seconds = (seconds - 12.0) - 34 * 1e-9
    return True, seconds


def reference(layout: Layout) -> tuple[np.ndarray, np.ndarray | None]:
    """Per-point ``struct`` decoding, the slow obvious way (before dropping)."""
    order = '>' if layout.bigendian else '<'
    by_name = {n: (o, d) for n, o, d, c in layout.fields if c >= 1}
    iname = next((n for n in INTENSITY_NAMES if n in by_name), None)
    xyz, intensity = [], []
    for r in range(layout.height):
        for c in range(layout.width):
            base = r * layout.row_step + c * layout.point_step
            point = []
            for axis in ('x', 'y', 'z'):
                off, dt = by_name[axis]
                point.append(struct.unpack_from(order + _STRUCT[dt], layout.data, base + off)[0])
            xyz.append(point)
            if iname:
                off, dt = by_name[iname]
                intensity.append(
                    struct.unpack_from(order + _STRUCT[dt], layout.data, base + off)[0]
                )
    xyz_arr = np.array(xyz, dtype=np.float64).reshape(-1, 3)
    with np.errstate(over='ignore'):
        inten = np.array(intensity, dtype=np.float64).astype(np.float32) if iname else None
    return xyz_arr, inten


@FUZZ
@given(
    layout=layouts(),
    container=st.sampled_from(['numpy', 'bytes', 'bytearray', 'array', 'list']),
    drop=st.booleans(),
    with_times=st.booleans(),
)
def test_well_formed_layouts_match_reference(layout, container, drop, with_times):
    cloud = convert(to_bag(layout, container), drop_invalid=drop, with_times=with_times)
    readable, times = reference_times(layout) if with_times else (True, None)
    if not readable:
        assert cloud is None, 'a time field of the wrong datatype was read'
        return
    assert cloud is not None, 'a well-formed layout was rejected'
    xyz, intensity = reference(layout)
    if drop:
        keep = np.isfinite(xyz).all(axis=1) & (xyz != 0).any(axis=1)
        xyz = xyz[keep]
        intensity = intensity[keep] if intensity is not None else None
        times = times[keep] if times is not None else None
    np.testing.assert_array_equal(cloud.xyz, xyz)
    if times is None:
        assert cloud.times is None
    else:
        np.testing.assert_array_equal(cloud.times, times)  # NaN where the field holds NaN
    if intensity is None:
        assert cloud.intensity is None
    else:
        np.testing.assert_array_equal(cloud.intensity, intensity)
    assert (cloud.frame_id, cloud.stamp_ns) == ('lidar', 12_000_000_034)


BREAKS = [
    'drop_axis',
    'axis_integer',
    'axis_count',
    'unknown_datatype',
    'field_overflow',
    'negative_offset',
    'point_step_zero',
    'point_step_absurd',
    'row_step_small',
    'truncate',
    'too_many_points',
    'duplicate_axis',
]


@FUZZ
@given(layout=layouts(), how=st.sampled_from(BREAKS), k=st.integers(1, 1000))
def test_broken_layouts_are_rejected(layout, how, k):
    """A well-formed layout broken in one known way: always CloudFormatError."""
    msg = to_bag(layout)
    n = layout.width * layout.height
    fields = list(msg.fields)
    axis = next(f for f in fields if f.name == ['x', 'y', 'z'][k % 3])
    target = fields[k % len(fields)]
    max_points = 5_000_000
    if how == 'drop_axis':
        msg.fields = [f for f in fields if f is not axis]
    elif how == 'axis_integer':
        axis.datatype = 1 + k % 6
    elif how == 'axis_count':
        axis.count = 0 if k % 2 else 2 + k % 5
    elif how == 'unknown_datatype':
        target.datatype = [0, 9, 10, 255, -1][k % 5]
    elif how == 'field_overflow':
        target.offset = layout.point_step - DATATYPES[target.datatype][1] * max(target.count, 1)
        target.offset += 1 + k % 8
    elif how == 'negative_offset':
        target.offset = -(1 + k % 8)
    elif how == 'point_step_zero':
        msg.point_step = [0, -1, -layout.point_step][k % 3]
    elif how == 'point_step_absurd':
        msg.point_step = (1 << 20) + k
    elif how == 'row_step_small':
        assume(layout.width > 0)
        msg.row_step = layout.width * layout.point_step - 1 - k % 4
    elif how == 'truncate':
        assume(n > 0)
        msg.data = msg.data[: layout.row_step * layout.height - 1 - k % 5]
    elif how == 'too_many_points':
        assume(n > 0)
        max_points = n - 1
    elif how == 'duplicate_axis':
        msg.fields = [*fields, BagField(name=axis.name, offset=0, datatype=7, count=1)]
    assert convert(msg, max_points=max_points) is None, f'{how} was accepted'


# --- chaos: anything goes -------------------------------------------------------------------

anything = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True),
    st.text(max_size=4),
    st.binary(max_size=4),
    st.lists(st.integers(-3, 300), max_size=3),
)
small_int = st.one_of(st.integers(-4, 64), st.sampled_from([2**31, 2**32 - 1, 2**63, 1 << 20]))
field_name = st.sampled_from(
    ['x', 'y', 'z', 'intensity', 'i', 'reflectance', 'ring', *TIME_FIELDS, '']
)
_MISSING = object()
CHAOS_KEYS = [
    *'header stamp sec nanosec frame_id height width fields is_bigendian'.split(),
    *'point_step row_step data is_dense'.split(),
    *(f'field{k}.{a}' for k in range(7) for a in ('name', 'offset', 'datatype', 'count')),
]


def namespace(**attrs) -> SimpleNamespace:
    return SimpleNamespace(**{k: v for k, v in attrs.items() if v is not _MISSING})


@st.composite
def chaos_messages(draw: st.DrawFn) -> SimpleNamespace:
    """A plausible message in which each attribute is, now and then, wrong in any way."""

    broken = set(draw(st.lists(st.sampled_from(CHAOS_KEYS), max_size=3, unique=True)))

    def pick(key: str, good: object, bad: st.SearchStrategy = anything) -> object:
        if key not in broken:
            return good
        return _MISSING if draw(st.integers(0, 3)) == 3 else draw(bad)

    def a_field(k: int, name: str, offset: int, datatype: int) -> SimpleNamespace:
        return namespace(
            name=pick(f'field{k}.name', name, st.one_of(field_name, anything)),
            offset=pick(f'field{k}.offset', offset, small_int),
            datatype=pick(f'field{k}.datatype', datatype, st.integers(-1, 10)),
            count=pick(f'field{k}.count', 1, st.integers(-1, 3)),
        )

    size = draw(st.sampled_from([4, 8]))
    fields = [a_field(k, a, k * size, 7 if size == 4 else 8) for k, a in enumerate('xyz')]
    end = 3 * size
    for name in draw(st.lists(field_name, max_size=4)):
        datatype = draw(st.integers(1, 8))
        fields.append(a_field(len(fields), name, end, datatype))
        end += DATATYPES[datatype][1]
    fields = draw(st.permutations(fields))
    width = draw(st.integers(0, 20))
    height = draw(st.integers(0, 4))
    point_step = end + draw(st.integers(0, 8))
    row_step = width * point_step + draw(st.sampled_from([0, 0, 0, 1, 8]))
    size = max(0, row_step * height + draw(st.sampled_from([0, 0, 0, 3, -1, -7])))
    raw = (draw(st.binary(min_size=1, max_size=16)) * (size + 1))[:size]
    container = draw(st.sampled_from(['bytes', 'bytearray', 'numpy', 'array', 'list', 'memview']))
    data = {
        'bytes': raw,
        'bytearray': bytearray(raw),
        'numpy': np.frombuffer(raw, np.uint8),
        'array': array.array('B', raw),
        'list': list(raw),
        'memview': memoryview(raw),
    }[container]
    bad_data = st.sampled_from(
        [
            np.frombuffer(raw[: len(raw) // 4 * 4], np.float32),
            np.frombuffer(raw, np.uint8).reshape(-1, 1),
            np.frombuffer(raw, np.int8).astype(np.int64),
            array.array('H', raw[: len(raw) // 2 * 2]),
            [1.5, 2.0],
            [[1, 2], [3]],
            ['a'],
            [2**70],
            str(raw),
        ]
    )
    stamp = namespace(
        sec=pick('sec', draw(st.integers(-(2**31), 2**31)), st.floats(allow_nan=True) | anything),
        nanosec=pick('nanosec', draw(st.integers(0, 10**9 - 1))),
    )
    header = namespace(
        stamp=pick('stamp', stamp), frame_id=pick('frame_id', draw(st.text(max_size=8)))
    )
    return namespace(
        header=pick('header', header),
        height=pick('height', height, small_int),
        width=pick('width', width, small_int),
        fields=pick('fields', fields, st.one_of(anything, st.just([None]), st.just(fields[:-1]))),
        is_bigendian=pick('is_bigendian', draw(st.booleans())),
        point_step=pick('point_step', point_step, small_int),
        row_step=pick('row_step', row_step, small_int),
        data=pick('data', data, st.one_of(bad_data, anything)),
        is_dense=pick('is_dense', False),
    )


@settings(FUZZ, max_examples=400)
@given(
    msg=chaos_messages(),
    drop=st.booleans(),
    max_points=st.sampled_from([5_000_000, 10]),
    with_times=st.booleans(),
)
def test_chaos_messages_only_raise_cloud_format_error(msg, drop, max_points, with_times):
    convert(msg, drop_invalid=drop, max_points=max_points, with_times=with_times)


@FUZZ
@given(
    width=st.sampled_from([0, 1, 7, 4_999_999, 5_000_001, 2**31, 2**32 - 1]),
    height=st.sampled_from([0, 1, 3, 1000, 2**32 - 1]),
    point_step=st.sampled_from([1, 12, 16, 4096, 1 << 20]),
    size=st.integers(0, 512),
)
def test_oversized_declared_clouds_fail_fast(width, height, point_step, size):
    """Huge declared sizes over a small buffer: an error, no giant allocation (deadline)."""
    msg = BagCloud(
        header=BagHeader(stamp=BagTime(sec=0, nanosec=0), frame_id='f'),
        height=height,
        width=width,
        fields=[BagField(name=a, offset=0, datatype=7, count=1) for a in 'xyz'],
        is_bigendian=False,
        point_step=point_step,
        row_step=width * point_step,
        data=np.zeros(size, np.uint8),
        is_dense=False,
    )
    cloud = convert(msg)
    if cloud is not None:
        assert width * height * point_step <= size


# --- real rclpy messages --------------------------------------------------------------------

u32 = st.one_of(st.integers(0, 64), st.sampled_from([2**31, 2**32 - 1]))
RCLPY_KEYS = [
    *'height width point_step row_step data'.split(),
    *(f'field{k}.{a}' for k in range(6) for a in ('offset', 'datatype', 'count')),
]


@st.composite
def rclpy_messages(draw: st.DrawFn) -> object:
    """Real rclpy messages: plausible layouts with, now and then, an in-range wrong value."""
    from sensor_msgs.msg import PointCloud2, PointField
    from std_msgs.msg import Header

    broken = set(draw(st.lists(st.sampled_from(RCLPY_KEYS), max_size=2, unique=True)))

    def pick(key: str, good: int, bad: st.SearchStrategy = u32) -> int:
        return draw(bad) if key in broken else good

    specs = [(a, draw(st.sampled_from([7, 8]))) for a in 'xyz']
    specs += [(n, draw(st.integers(1, 8))) for n in draw(st.lists(field_name, max_size=3))]
    specs = draw(st.permutations(specs))
    fields, end = [], 0
    for k, (name, datatype) in enumerate(specs):
        fields.append(
            PointField(
                name=name,
                offset=pick(f'field{k}.offset', end),
                datatype=pick(f'field{k}.datatype', datatype, st.integers(0, 255)),
                count=pick(f'field{k}.count', 1, st.integers(0, 3)),
            )
        )
        end += DATATYPES[datatype][1] + draw(st.integers(0, 2))
    width, height = draw(st.integers(0, 16)), draw(st.integers(0, 3))
    point_step = end + draw(st.integers(0, 4))
    row_step = width * point_step + draw(st.sampled_from([0, 0, 5]))
    size = max(0, row_step * height + draw(st.sampled_from([0, 0, 2, -1])))
    raw = (draw(st.binary(min_size=1, max_size=16)) * (size + 1))[:size]
    if 'data' in broken:
        raw = raw[: draw(st.integers(0, len(raw)))]
    return PointCloud2(
        header=Header(stamp=ns_to_stamp(draw(st.integers(0, 2**40))), frame_id=draw(st.text())),
        height=pick('height', height),
        width=pick('width', width),
        fields=fields,
        is_bigendian=draw(st.booleans()),
        point_step=pick('point_step', point_step),
        row_step=pick('row_step', row_step),
        data=raw,
        is_dense=draw(st.booleans()),
    )


@settings(FUZZ, max_examples=200)
@given(msg=rclpy_messages(), with_times=st.booleans())
def test_rclpy_messages_only_raise_cloud_format_error(msg, with_times):
    convert(msg, with_times=with_times)


@pytest.mark.parametrize('value', [np.nan, np.inf, -np.inf, 1e300, -1e300, 3.5e38])
def test_non_finite_and_huge_float64_points(value):
    """float64 values that do not fit float32 are kept (finite) or dropped (non-finite)."""
    xyz = np.array([[1.0, 2.0, 3.0], [value, 0.0, 1.0]])
    layout = Layout(
        [('x', 0, 8, 1), ('y', 8, 8, 1), ('z', 16, 8, 1)], 24, 2, 1, 48, False, xyz.tobytes()
    )
    cloud = convert(to_bag(layout))
    assert cloud.num_dropped == int(not np.isfinite(value))
    assert cloud.xyz[-1, 0] == value or not np.isfinite(value)


def test_signalling_nan_is_dropped_without_warning():
    """Found by the fuzzer: float32 signalling NaNs raised numpy's 'invalid' warning in casts."""
    snan = struct.pack('<I', 0x7FA00000)
    assert np.isnan(np.frombuffer(snan, np.float32)[0])
    data = struct.pack('<fff', 1.0, 2.0, 3.0) + snan + struct.pack('<ff', 1.0, 1.0)
    layout = Layout([('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1)], 12, 2, 1, 24, False, data)
    cloud = convert(to_bag(layout))
    assert (len(cloud), cloud.num_dropped) == (1, 1)


@pytest.mark.parametrize('sec', [float('inf'), float('nan'), 'abc', None])
def test_unconvertible_stamp(sec):
    """Found by the fuzzer: ``sec = inf`` escaped as OverflowError."""
    msg = to_bag(Layout([('x', 0, 7, 1), ('y', 4, 7, 1), ('z', 8, 7, 1)], 12, 0, 1, 0, False, b''))
    msg.header.stamp.sec = sec
    with pytest.raises(CloudFormatError, match='header is malformed'):
        cloud_to_numpy(msg)
