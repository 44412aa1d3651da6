"""PointCloud2 <-> numpy with real rclpy messages and rosbags' message classes."""

from __future__ import annotations

import array
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from relato_ros.pointcloud import (
    Cloud,
    CloudFormatError,
    cloud_to_numpy,
    ns_to_stamp,
    numpy_to_cloud,
    ros_types,
    stamp_to_ns,
)

ROOT = Path(__file__).resolve().parents[2]
TYPES = get_typestore(Stores.ROS2_JAZZY).types
F32, F64, U8, U16, I8, I16, I32, U32 = 7, 8, 2, 4, 1, 3, 5, 6
_KINDS = {1: 'i1', 2: 'u1', 3: 'i2', 4: 'u2', 5: 'i4', 6: 'u4', 7: 'f4', 8: 'f8'}


def _classes(flavour: str) -> tuple[type, type, type, type]:
    """(PointCloud2, PointField, Header, Time) of rclpy or rosbags."""
    if flavour == 'rclpy':
        from builtin_interfaces.msg import Time
        from sensor_msgs.msg import PointCloud2, PointField
        from std_msgs.msg import Header

        return PointCloud2, PointField, Header, Time
    return (
        TYPES['sensor_msgs/msg/PointCloud2'],
        TYPES['sensor_msgs/msg/PointField'],
        TYPES['std_msgs/msg/Header'],
        TYPES['builtin_interfaces/msg/Time'],
    )


def _types(flavour: str) -> dict[str, type]:
    """The message classes ``numpy_to_cloud`` builds, by ROS type name."""
    return dict(ros_types()) if flavour == 'rclpy' else TYPES


@pytest.fixture(params=['rclpy', 'rosbags'])
def flavour(request: pytest.FixtureRequest) -> str:
    return request.param


def build(
    flavour: str,
    columns: dict[str, tuple[int, int, np.ndarray]],
    point_step: int,
    *,
    height: int = 1,
    row_step: int | None = None,
    bigendian: bool = False,
    frame_id: str = 'velodyne',
    stamp_ns: int = 1_234_567_890_123,
    counts: dict[str, int] | None = None,
    data: object = None,
    width: int | None = None,
) -> object:
    """A PointCloud2 holding ``columns`` (name -> (offset, datatype, (N,) values)).

    ``N = width * height``; rows are ``row_step`` bytes apart (padding bytes are 0xAB).
    """
    cloud_type, field_type, header_type, time_type = _classes(flavour)
    num = len(next(iter(columns.values()))[2]) if columns else 0
    width = num // height if width is None else width
    row_step = width * point_step if row_step is None else row_step
    order = '>' if bigendian else '<'
    buf = np.full(row_step * height, 0xAB, dtype=np.uint8)
    if num:
        dtype = np.dtype(
            {
                'names': list(columns),
                'formats': [order + _KINDS[dt] for _, dt, _ in columns.values()],
                'offsets': [off for off, _, _ in columns.values()],
                'itemsize': point_step,
            }
        )
        view = np.ndarray((height, width), dtype=dtype, buffer=buf, strides=(row_step, point_step))
        for name, (_, _, values) in columns.items():
            view[name] = np.asarray(values).reshape(height, width)
    counts = counts or {}
    fields = [
        field_type(name=name, offset=off, datatype=dt, count=counts.get(name, 1))
        for name, (off, dt, _) in columns.items()
    ]
    if data is None:
        data = buf if flavour == 'rosbags' else buf.tobytes()
    return cloud_type(
        header=header_type(stamp=ns_to_stamp(stamp_ns, time_type), frame_id=frame_id),
        height=height,
        width=width,
        fields=fields,
        is_bigendian=bigendian,
        point_step=point_step,
        row_step=row_step,
        data=data,
        is_dense=False,
    )


@pytest.fixture
def points() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-80.0, 80.0, (500, 3)).astype(np.float32).astype(np.float64)
    intensity = rng.uniform(0.0, 1.0, 500).astype(np.float32)
    return xyz, intensity


def xyzi_columns(xyz, intensity, dtype=F32, size=4, iname='intensity', idtype=F32):
    cols = {
        'x': (0, dtype, xyz[:, 0]),
        'y': (size, dtype, xyz[:, 1]),
        'z': (2 * size, dtype, xyz[:, 2]),
    }
    if intensity is not None:
        cols[iname] = (3 * size, idtype, intensity)
    return cols


class TestRoundTrip:
    def test_xyz_intensity_frame_stamp(self, flavour, points):
        xyz, intensity = points
        cloud_type = _classes(flavour)[0]
        msg = numpy_to_cloud(
            xyz, intensity, frame_id='os_sensor', stamp_ns=1_700_000_000_123_456_789,
            types=_types(flavour),
        )  # fmt: skip
        assert isinstance(msg, cloud_type)
        assert (msg.point_step, msg.height, msg.width, msg.row_step) == (16, 1, 500, 8000)
        assert msg.is_dense and not msg.is_bigendian
        assert [f.name for f in msg.fields] == ['x', 'y', 'z', 'intensity']
        cloud = cloud_to_numpy(msg)
        assert isinstance(cloud, Cloud)
        assert cloud.xyz.dtype == np.float64 and cloud.xyz.shape == (500, 3)
        np.testing.assert_array_equal(cloud.xyz, xyz)
        assert cloud.intensity.dtype == np.float32
        np.testing.assert_array_equal(cloud.intensity, intensity)
        assert cloud.frame_id == 'os_sensor'
        assert cloud.stamp_ns == 1_700_000_000_123_456_789
        assert (cloud.num_raw, cloud.num_dropped, len(cloud)) == (500, 0, 500)

    def test_without_intensity(self, flavour, points):
        xyz, _ = points
        msg = numpy_to_cloud(xyz, frame_id='f', stamp_ns=5, types=_types(flavour))
        assert msg.point_step == 16 and [f.name for f in msg.fields] == ['x', 'y', 'z']
        cloud = cloud_to_numpy(msg)
        assert cloud.intensity is None
        np.testing.assert_array_equal(cloud.xyz, xyz)

    def test_empty(self, flavour):
        msg = numpy_to_cloud(np.zeros((0, 3)), frame_id='f', stamp_ns=0,
                             types=_types(flavour))  # fmt: skip
        cloud = cloud_to_numpy(msg)
        assert cloud.xyz.shape == (0, 3) and cloud.num_raw == 0 and cloud.intensity is None

    def test_default_type_is_rclpy(self, points):
        from sensor_msgs.msg import PointCloud2

        msg = numpy_to_cloud(points[0], frame_id='f', stamp_ns=1)
        assert isinstance(msg, PointCloud2) and isinstance(msg.data, array.array)

    def test_non_finite_input_is_not_dense(self, flavour, points):
        xyz = points[0].copy()
        xyz[3] = np.nan
        msg = numpy_to_cloud(xyz, frame_id='f', stamp_ns=1, types=_types(flavour))
        assert not msg.is_dense
        cloud = cloud_to_numpy(msg)
        assert (cloud.num_raw, cloud.num_dropped, len(cloud)) == (500, 1, 499)

    def test_bad_shapes(self, points):
        with pytest.raises(CloudFormatError, match=r'xyz must be \(N, 3\)'):
            numpy_to_cloud(np.zeros((4, 2)), frame_id='f', stamp_ns=0)
        with pytest.raises(CloudFormatError, match=r'intensity must be \(500,\)'):
            numpy_to_cloud(points[0], np.zeros(3), frame_id='f', stamp_ns=0)

    @pytest.mark.parametrize('ns', [0, 1, 999_999_999, 1_000_000_000, 1_733_000_000_987_654_321])
    def test_stamp_helpers(self, flavour, ns):
        stamp = ns_to_stamp(ns, _classes(flavour)[3])
        assert 0 <= stamp.nanosec < 1_000_000_000
        assert stamp_to_ns(stamp) == ns


class TestLayouts:
    def test_float64_xyz(self, flavour, points):
        xyz, intensity = points
        msg = build(flavour, xyzi_columns(xyz, intensity, F64, 8), 32)
        cloud = cloud_to_numpy(msg)
        np.testing.assert_array_equal(cloud.xyz, xyz)
        np.testing.assert_array_equal(cloud.intensity, intensity)

    def test_float64_precision_kept(self, flavour):
        xyz = np.array([[1e-9 + 1.0, 2.0, 3.0], [4.0, 5.0, 6.000000001]])
        cloud = cloud_to_numpy(build(flavour, xyzi_columns(xyz, None, F64, 8), 24))
        np.testing.assert_array_equal(cloud.xyz, xyz)

    @pytest.mark.parametrize('name', ['i', 'reflectance'])
    def test_intensity_aliases(self, flavour, points, name):
        xyz, intensity = points
        cloud = cloud_to_numpy(build(flavour, xyzi_columns(xyz, intensity, iname=name), 16))
        np.testing.assert_array_equal(cloud.intensity, intensity)

    @pytest.mark.parametrize('idtype', [U8, U16, I16, U32, I32, I8, F64])
    def test_intensity_integer_and_double(self, flavour, idtype):
        xyz = np.arange(30, dtype=np.float64).reshape(10, 3) + 1.0
        values = np.arange(10) * 11
        cols = xyzi_columns(xyz, values, idtype=idtype)
        cloud = cloud_to_numpy(build(flavour, cols, 24))
        assert cloud.intensity.dtype == np.float32
        np.testing.assert_array_equal(cloud.intensity, values.astype(np.float32))

    def test_no_intensity(self, flavour, points):
        cloud = cloud_to_numpy(build(flavour, xyzi_columns(points[0], None), 12))
        assert cloud.intensity is None
        np.testing.assert_array_equal(cloud.xyz, points[0])

    def test_ouster_like_extra_fields(self, flavour, points):
        """Ouster's 48-byte point: x y z pad intensity(f32) t(u32) reflectivity ring ... ."""
        xyz, intensity = points
        n = len(xyz)
        cols = {
            'x': (0, F32, xyz[:, 0]),
            'y': (4, F32, xyz[:, 1]),
            'z': (8, F32, xyz[:, 2]),
            'intensity': (16, F32, intensity),
            't': (20, U32, np.arange(n)),
            'reflectivity': (24, U16, np.arange(n) % 7),
            'ring': (26, U16, np.arange(n) % 128),
            'ambient': (28, U16, np.arange(n) % 3),
            'range': (32, U32, np.arange(n) * 10),
        }
        cloud = cloud_to_numpy(build(flavour, cols, 48))
        np.testing.assert_array_equal(cloud.xyz, xyz)
        np.testing.assert_array_equal(cloud.intensity, intensity)

    def test_velodyne_like_32(self, flavour, points):
        """velodyne_pointcloud's XYZIRT: x y z pad intensity ring(u16) pad time(f32)."""
        xyz, intensity = points
        n = len(xyz)
        cols = {
            'x': (0, F32, xyz[:, 0]),
            'y': (4, F32, xyz[:, 1]),
            'z': (8, F32, xyz[:, 2]),
            'intensity': (16, F32, intensity),
            'ring': (20, U16, np.arange(n) % 64),
            'time': (24, F32, np.linspace(0, 0.1, n)),
        }
        cloud = cloud_to_numpy(build(flavour, cols, 32))
        np.testing.assert_array_equal(cloud.xyz, xyz)
        np.testing.assert_array_equal(cloud.intensity, intensity)

    def test_packed_unaligned_18(self, flavour, points):
        """Livox-like 18-byte packed points: x y z f32, intensity u8 at 12, tag u8, line u8."""
        xyz, _ = points
        n = len(xyz)
        values = np.arange(n) % 256
        cols = {
            'x': (0, F32, xyz[:, 0]),
            'y': (4, F32, xyz[:, 1]),
            'z': (8, F32, xyz[:, 2]),
            'intensity': (12, U8, values),
            'tag': (13, U8, np.zeros(n)),
            'line': (14, U8, np.arange(n) % 6),
        }
        cloud = cloud_to_numpy(build(flavour, cols, 18))
        np.testing.assert_array_equal(cloud.xyz, xyz)
        np.testing.assert_array_equal(cloud.intensity, values.astype(np.float32))

    def test_unaligned_float64_offsets(self, flavour, points):
        xyz, intensity = points
        cols = {
            'x': (1, F64, xyz[:, 0]),
            'y': (9, F64, xyz[:, 1]),
            'z': (17, F64, xyz[:, 2]),
            'i': (25, F32, intensity),
        }
        cloud = cloud_to_numpy(build(flavour, cols, 29))
        np.testing.assert_array_equal(cloud.xyz, xyz)
        np.testing.assert_array_equal(cloud.intensity, intensity)

    def test_field_order_does_not_matter(self, flavour, points):
        xyz, intensity = points
        cols = {
            'intensity': (0, F32, intensity),
            'z': (4, F32, xyz[:, 2]),
            'x': (8, F32, xyz[:, 0]),
            'y': (12, F32, xyz[:, 1]),
        }
        cloud = cloud_to_numpy(build(flavour, cols, 16))
        np.testing.assert_array_equal(cloud.xyz, xyz)

    def test_organized_with_row_padding(self, flavour, points):
        xyz, intensity = points  # 500 = 10 rows x 50 columns
        msg = build(flavour, xyzi_columns(xyz, intensity), 16, height=10, row_step=50 * 16 + 24)
        assert msg.height == 10 and msg.width == 50
        cloud = cloud_to_numpy(msg)
        assert cloud.num_raw == 500
        np.testing.assert_array_equal(cloud.xyz, xyz)  # row-major order kept
        np.testing.assert_array_equal(cloud.intensity, intensity)

    def test_non_finite_dropped_and_counted(self, flavour, points):
        xyz, intensity = points
        xyz = xyz.copy()
        xyz[[0, 7, 8]] = np.nan
        xyz[20, 1] = np.inf
        xyz[21, 2] = -np.inf
        xyz[30] = 0.0
        msg = build(flavour, xyzi_columns(xyz, intensity), 16, height=5)
        cloud = cloud_to_numpy(msg)
        keep = np.ones(500, bool)
        keep[[0, 7, 8, 20, 21, 30]] = False
        assert (cloud.num_raw, cloud.num_dropped, len(cloud)) == (500, 6, 494)
        assert np.isfinite(cloud.xyz).all()
        np.testing.assert_array_equal(cloud.xyz, xyz[keep])
        np.testing.assert_array_equal(cloud.intensity, intensity[keep])

    def test_keep_invalid_when_asked(self, flavour, points):
        xyz = points[0].copy()
        xyz[4] = np.nan
        cloud = cloud_to_numpy(build(flavour, xyzi_columns(xyz, None), 12), drop_invalid=False)
        assert (len(cloud), cloud.num_dropped) == (500, 0)
        assert np.isnan(cloud.xyz[4]).all()

    def test_all_non_finite_is_empty_not_error(self, flavour):
        xyz = np.full((20, 3), np.nan)
        cloud = cloud_to_numpy(build(flavour, xyzi_columns(xyz, np.ones(20)), 16))
        assert cloud.xyz.shape == (0, 3) and cloud.intensity.shape == (0,)
        assert (cloud.num_raw, cloud.num_dropped) == (20, 20)

    @pytest.mark.parametrize('dtype,size,step', [(F32, 4, 16), (F64, 8, 32)])
    def test_big_endian(self, flavour, points, dtype, size, step):
        xyz, intensity = points
        msg = build(flavour, xyzi_columns(xyz, intensity, dtype, size), step, bigendian=True)
        cloud = cloud_to_numpy(msg)
        np.testing.assert_array_equal(cloud.xyz, xyz)
        np.testing.assert_array_equal(cloud.intensity, intensity)

    def test_trailing_bytes_ignored(self, flavour, points):
        msg = build(flavour, xyzi_columns(*points), 16)
        raw = bytes(np.asarray(msg.data, dtype=np.uint8).tobytes()) + b'\x00' * 7
        msg.data = np.frombuffer(raw, np.uint8) if flavour == 'rosbags' else raw
        np.testing.assert_array_equal(cloud_to_numpy(msg).xyz, points[0])

    @pytest.mark.parametrize('kind', ['bytes', 'bytearray', 'array', 'list', 'numpy', 'memview'])
    def test_data_containers(self, points, kind):
        xyz, intensity = points
        raw = numpy_to_cloud(xyz, intensity, frame_id='f', stamp_ns=0, types=TYPES)
        payload = np.asarray(raw.data, np.uint8)
        raw.data = {
            'bytes': payload.tobytes(),
            'bytearray': bytearray(payload.tobytes()),
            'array': array.array('B', payload.tobytes()),
            'list': payload.tolist(),
            'numpy': payload,
            'memview': memoryview(payload.tobytes()),
        }[kind]
        cloud = cloud_to_numpy(raw)
        np.testing.assert_array_equal(cloud.xyz, xyz)
        np.testing.assert_array_equal(cloud.intensity, intensity)

    def test_zero_copy_view_of_rclpy_data(self, points):
        msg = numpy_to_cloud(points[0], frame_id='f', stamp_ns=0)
        assert isinstance(msg.data, array.array)
        np.testing.assert_array_equal(cloud_to_numpy(msg).xyz, points[0])


STAMP_NS = 1_700_000_000_123_456_789  # the header stamp of the per-point time messages


def _driver_cloud(driver: str, xyz: np.ndarray, rel_s: np.ndarray) -> tuple[dict, int]:
    """(columns, point_step) of a driver's PointCloud2 layout, points ``rel_s`` s after the stamp.

    Ouster (ouster-ros): ``t`` UINT32 ns since the scan's start; Velodyne (velodyne_pointcloud
    XYZIRT): ``time`` FLOAT32 s relative to the stamp; Hesai (HesaiLidar_ROS_2.0): ``timestamp``
    FLOAT64 s since the epoch; Livox: ``offset_time`` UINT32 ns since the frame's start.
    """
    n = len(xyz)
    cols = {'x': (0, F32, xyz[:, 0]), 'y': (4, F32, xyz[:, 1]), 'z': (8, F32, xyz[:, 2])}
    if driver == 'ouster':
        cols['intensity'] = (16, F32, np.arange(n) % 255)
        cols['t'] = (20, U32, np.round(rel_s * 1e9).astype(np.uint32))
        cols['reflectivity'] = (24, U16, np.arange(n) % 7)
        cols['ring'] = (26, U16, np.arange(n) % 128)
        cols['ambient'] = (28, U16, np.arange(n) % 3)
        cols['range'] = (32, U32, np.arange(n) * 10)
        return cols, 48
    if driver == 'velodyne':
        cols['intensity'] = (16, F32, np.arange(n) % 255)
        cols['ring'] = (20, U16, np.arange(n) % 64)
        cols['time'] = (24, F32, rel_s.astype(np.float32))
        return cols, 32
    if driver == 'hesai':
        cols['intensity'] = (12, F32, np.arange(n) % 255)
        sec, nanosec = divmod(STAMP_NS, 10**9)
        cols['timestamp'] = (16, F64, sec + (nanosec * 1e-9 + rel_s))
        cols['ring'] = (24, U16, np.arange(n) % 32)
        return cols, 32
    assert driver == 'livox'
    cols['reflectivity'] = (12, U8, np.arange(n) % 255)
    cols['tag'] = (13, U8, np.zeros(n))
    cols['line'] = (14, U8, np.arange(n) % 6)
    cols['offset_time'] = (16, U32, np.round(rel_s * 1e9).astype(np.uint32))
    return cols, 20


def _serialized_both_ways(columns: dict, point_step: int) -> list[object]:
    """The cloud serialized to CDR (as recorded in a bag, as sent over DDS), read by both."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    store = get_typestore(Stores.ROS2_JAZZY)
    msg = build('rosbags', columns, point_step, stamp_ns=STAMP_NS)
    raw = bytes(store.serialize_cdr(msg, 'sensor_msgs/msg/PointCloud2'))
    return [
        store.deserialize_cdr(raw, 'sensor_msgs/msg/PointCloud2'),
        deserialize_message(raw, PointCloud2),
    ]


class TestPerPointTime:
    """``with_times=True``: each driver's time field, in seconds relative to the header stamp."""

    # what a field holds is exact in its own unit: whole ns (ouster, livox) and float32 s
    # (velodyne) are exact in float64 after the scale; hesai's absolute float64 s near 1.7e9
    # are only good to half an ulp, 2**-23 s (1.2e-7 s): the field as written holds that much
    @pytest.mark.parametrize(
        ('driver', 'field', 'atol'),
        [
            ('ouster', 't', 0.0),
            ('velodyne', 'time', 0.0),
            ('hesai', 'timestamp', 2.0**-22),
            ('livox', 'offset_time', 0.0),
        ],
    )
    def test_each_drivers_field_from_serialized_messages(self, points, driver, field, atol):
        xyz = points[0].copy()
        xyz[[5, 77]] = 0.0  # dropped: their times go with them
        n = len(xyz)
        rel_s = np.linspace(0.0, 0.0999, n) if driver != 'velodyne' else np.linspace(-0.1, 0, n)
        cols, step = _driver_cloud(driver, xyz, rel_s)
        if driver in ('ouster', 'livox'):
            expected = cols[field][2].astype(np.float64) / 1e9
        elif driver == 'velodyne':
            expected = cols[field][2].astype(np.float64)
        else:
            expected = rel_s
        keep = np.ones(n, bool)
        keep[[5, 77]] = False
        for msg in _serialized_both_ways(cols, step):
            cloud = cloud_to_numpy(msg, with_times=True)
            assert cloud.time_field == field
            assert cloud.times.dtype == np.float64 and cloud.times.shape == (n - 2,)
            np.testing.assert_allclose(cloud.times, expected[keep], rtol=0, atol=atol)
            np.testing.assert_array_equal(cloud.xyz, xyz[keep])
            assert cloud.stamp_ns == STAMP_NS
            all_points = cloud_to_numpy(msg, with_times=True, drop_invalid=False)
            np.testing.assert_allclose(all_points.times, expected, rtol=0, atol=atol)
            # not asked: what callers always got, times or not
            plain = cloud_to_numpy(msg)
            assert plain.times is None and plain.time_field is None
            np.testing.assert_array_equal(plain.xyz, cloud.xyz)

    def test_big_endian_ouster(self, flavour, points):
        xyz = points[0]
        rel_s = np.linspace(0.0, 0.05, len(xyz))
        cols, step = _driver_cloud('ouster', xyz, rel_s)
        cloud = cloud_to_numpy(build(flavour, cols, step, bigendian=True), with_times=True)
        np.testing.assert_array_equal(cloud.times, cols['t'][2].astype(np.float64) / 1e9)

    def test_no_time_field(self, flavour, points):
        msg = numpy_to_cloud(points[0], frame_id='f', stamp_ns=3, types=_types(flavour))
        cloud = cloud_to_numpy(msg, with_times=True)
        assert cloud.times is None and cloud.time_field is None and len(cloud) == 500

    def test_the_first_convention_wins(self, flavour, points):
        xyz = points[0]
        cols, step = _driver_cloud('velodyne', xyz, np.full(len(xyz), -0.25))
        cols['t'] = (28, U32, np.full(len(xyz), 7))
        cloud = cloud_to_numpy(build(flavour, cols, step), with_times=True)
        assert cloud.time_field == 't' and np.all(cloud.times == 7e-9)

    def test_a_wrong_datatype_is_refused_only_when_asked(self, flavour, points):
        xyz = points[0]
        cols, step = _driver_cloud('ouster', xyz, np.zeros(len(xyz)))
        cols['t'] = (20, F32, np.zeros(len(xyz)))
        msg = build(flavour, cols, step)
        with pytest.raises(CloudFormatError, match="time field 't' is FLOAT32.*Ouster.*UINT32"):
            cloud_to_numpy(msg, with_times=True)
        assert cloud_to_numpy(msg).times is None

    def test_a_duplicate_time_field_is_refused_only_when_asked(self, flavour, points):
        xyz = points[0]
        cols, step = _driver_cloud('livox', xyz, np.zeros(len(xyz)))
        msg = build(flavour, cols, step)
        msg.fields.append(_classes(flavour)[1](name='offset_time', offset=16, datatype=U32,
                                               count=1))  # fmt: skip
        with pytest.raises(CloudFormatError, match="'offset_time' is declared twice"):
            cloud_to_numpy(msg, with_times=True)
        assert len(cloud_to_numpy(msg)) == len(xyz)


class TestRejections:
    def xyz(self, n=8):
        return np.arange(3 * n, dtype=np.float64).reshape(n, 3) + 1.0

    def test_missing_axis(self, flavour):
        cols = xyzi_columns(self.xyz(), np.ones(8))
        del cols['z']
        with pytest.raises(CloudFormatError, match=r"lacks field\(s\) \['z'\]"):
            cloud_to_numpy(build(flavour, cols, 16))

    def test_no_fields_at_all(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(), None), 12)
        msg.fields = []
        with pytest.raises(CloudFormatError, match=r"lacks field\(s\) \['x', 'y', 'z'\]"):
            cloud_to_numpy(msg)

    @pytest.mark.parametrize('datatype', [U8, I16, I32, U32])
    def test_integer_axis(self, flavour, datatype):
        cols = xyzi_columns(self.xyz(), None)
        cols['y'] = (4, datatype, np.ones(8))
        with pytest.raises(CloudFormatError, match="field 'y' has datatype .*FLOAT32 or FLOAT64"):
            cloud_to_numpy(build(flavour, cols, 16))

    def test_axis_count(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(), None), 16, counts={'x': 2})
        with pytest.raises(CloudFormatError, match="field 'x' has count 2; x/y/z need count 1"):
            cloud_to_numpy(msg)

    def test_field_beyond_point_step(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(), np.ones(8)), 16)
        msg.point_step = 14
        msg.row_step = 14 * 8
        with pytest.raises(CloudFormatError, match="'intensity' .* exceeds point_step 14"):
            cloud_to_numpy(msg)

    def test_ignored_field_beyond_point_step(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(), None), 16, counts={})
        msg.fields = list(msg.fields) + [
            _classes(flavour)[1](name='ring', offset=15, datatype=U16, count=1)
        ]
        with pytest.raises(CloudFormatError, match="'ring' .* exceeds point_step 16"):
            cloud_to_numpy(msg)

    def test_zero_point_step(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(), None), 12)
        msg.point_step = 0
        with pytest.raises(CloudFormatError, match='point_step 0 is not in 1..'):
            cloud_to_numpy(msg)

    def test_negative_point_step(self):
        msg = build('rosbags', xyzi_columns(self.xyz(), None), 12)
        msg.point_step = -12
        with pytest.raises(CloudFormatError, match='point_step -12 is not in 1..'):
            cloud_to_numpy(msg)

    def test_absurd_point_step(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(1), None), 12)
        msg.point_step = (1 << 20) + 1
        msg.row_step = msg.point_step
        with pytest.raises(CloudFormatError, match='point_step 1048577 is not in 1..1048576'):
            cloud_to_numpy(msg)

    def test_too_many_points(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(), None), 12)
        with pytest.raises(CloudFormatError, match='declares 8 points .* more than max_points 7'):
            cloud_to_numpy(msg, max_points=7)

    def test_huge_declared_size_without_data(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(), None), 12)
        msg.width, msg.height = 4_000_000_000, 4_000_000_000
        with pytest.raises(CloudFormatError, match='more than max_points 5000000'):
            cloud_to_numpy(msg)

    def test_row_step_too_small(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(), None), 12, height=2)
        msg.row_step = 4 * 12 - 1
        with pytest.raises(CloudFormatError, match=r'row_step 47 < width \* point_step = 4 \* 12'):
            cloud_to_numpy(msg)

    def test_data_too_short(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(), None), 12, height=2)
        raw = np.asarray(msg.data, np.uint8)[:-1]
        msg.data = raw if flavour == 'rosbags' else raw.tobytes()
        with pytest.raises(CloudFormatError, match=r'95 bytes, less than .* = 48 \* 2 = 96'):
            cloud_to_numpy(msg)

    def test_data_too_short_for_row_padding(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(), None), 12, height=2)
        msg.row_step = 60  # claims padding the data does not have
        with pytest.raises(CloudFormatError, match=r'96 bytes, less than row_step'):
            cloud_to_numpy(msg)

    @pytest.mark.parametrize('code', [0, 9, 200])
    def test_unknown_datatype(self, flavour, code):
        cols = xyzi_columns(self.xyz(), None)
        msg = build(flavour, cols, 16)
        msg.fields = list(msg.fields) + [
            _classes(flavour)[1](name='ring', offset=12, datatype=code, count=1)
        ]
        with pytest.raises(CloudFormatError, match=f"'ring' has unknown datatype code {code}"):
            cloud_to_numpy(msg)

    def test_duplicate_axis(self, flavour):
        msg = build(flavour, xyzi_columns(self.xyz(), None), 16)
        msg.fields = list(msg.fields) + [
            _classes(flavour)[1](name='x', offset=12, datatype=F32, count=1)
        ]
        with pytest.raises(CloudFormatError, match="field 'x' is declared twice"):
            cloud_to_numpy(msg)

    def test_data_not_bytes(self):
        msg = build('rosbags', xyzi_columns(self.xyz(), None), 12)
        msg.data = np.asarray(msg.data).astype(np.float32)
        with pytest.raises(CloudFormatError, match='dtype float32, expected uint8'):
            cloud_to_numpy(msg)
        msg.data = [0, 1, 300]
        with pytest.raises(CloudFormatError, match='outside 0..255'):
            cloud_to_numpy(msg)
        msg.data = 'abc'
        with pytest.raises(CloudFormatError, match='data of type str is not a byte buffer'):
            cloud_to_numpy(msg)

    def test_too_many_fields(self):
        msg = build('rosbags', xyzi_columns(self.xyz(), None), 12)
        pad = TYPES['sensor_msgs/msg/PointField'](name='pad', offset=0, datatype=U8, count=1)
        msg.fields = list(msg.fields) + [pad] * 1021
        assert len(cloud_to_numpy(msg)) == 8  # 1024 fields: still fine
        msg.fields = list(msg.fields) + [pad]
        with pytest.raises(CloudFormatError, match='more than 1024 fields'):
            cloud_to_numpy(msg)

    def test_not_a_cloud(self):
        with pytest.raises(CloudFormatError, match='header is malformed'):
            cloud_to_numpy(object())

    def test_is_a_data_error(self):
        from relato_core.errors import DataError

        assert issubclass(CloudFormatError, DataError)
        assert issubclass(CloudFormatError, ValueError)


@pytest.mark.data
def test_kitti_scan_round_trip(kitti00_seq, flavour, profile_events):
    scan = np.fromfile(kitti00_seq / 'velodyne' / '000000.bin', np.float32).reshape(-1, 4)
    numpy_to_cloud(scan[:10, :3], frame_id='velo', stamp_ns=0, types=_types(flavour))  # warm up
    start = time.perf_counter()
    msg = numpy_to_cloud(scan[:, :3], scan[:, 3], frame_id='velo', stamp_ns=42,
                         types=_types(flavour))  # fmt: skip
    written = time.perf_counter()
    cloud = cloud_to_numpy(msg)
    done = time.perf_counter()
    print(
        f'\nKITTI 00/000000 ({len(scan)} points, {flavour}): write {1e3 * (written - start):.1f} '
        f'ms, read {1e3 * (done - written):.1f} ms, round trip {1e3 * (done - start):.1f} ms'
    )
    # vectorised, not a loop per point (a count, not a clock: the timings above are printed)
    _, events = profile_events(cloud_to_numpy, msg)
    assert events < 2000, events
    nonzero = np.any(scan[:, :3] != 0, axis=1)
    assert cloud.num_raw == len(scan) and cloud.num_dropped == int((~nonzero).sum())
    np.testing.assert_array_equal(cloud.xyz, scan[nonzero, :3].astype(np.float64))
    np.testing.assert_array_equal(cloud.intensity, scan[nonzero, 3])


@pytest.mark.data
def test_kitti_raw_zero_point_dropped(raw22):
    scan = np.fromfile(raw22 / 'velodyne' / '0000000000.bin', np.float32).reshape(-1, 4)
    zeros = int(np.all(scan[:, :3] == 0, axis=1).sum())
    assert zeros >= 1
    cloud = cloud_to_numpy(numpy_to_cloud(scan[:, :3], scan[:, 3], frame_id='v', stamp_ns=0))
    assert cloud.num_dropped == zeros and len(cloud) == len(scan) - zeros
    assert np.any(cloud.xyz != 0, axis=1).all()


def test_rclpy_cdr_read_by_rosbags(points):
    """An rclpy message serialized to CDR (as a bag stores it) and read back by rosbags."""
    from rclpy.serialization import serialize_message

    xyz, intensity = points
    xyz = xyz.copy()
    xyz[11] = np.nan
    msg = build('rclpy', xyzi_columns(xyz, intensity, F64, 8), 32, height=4, row_step=125 * 32 + 8,
                bigendian=False, stamp_ns=1_600_000_000_000_000_001)  # fmt: skip
    raw = serialize_message(msg)
    store = get_typestore(Stores.ROS2_JAZZY)
    decoded = store.deserialize_cdr(raw, 'sensor_msgs/msg/PointCloud2')
    assert isinstance(decoded.data, np.ndarray)
    direct, via_bag = cloud_to_numpy(msg), cloud_to_numpy(decoded)
    np.testing.assert_array_equal(direct.xyz, via_bag.xyz)
    np.testing.assert_array_equal(direct.intensity, via_bag.intensity)
    assert (direct.frame_id, direct.stamp_ns) == (via_bag.frame_id, via_bag.stamp_ns)
    assert (via_bag.num_raw, via_bag.num_dropped) == (500, 1)
    # And the other way: a rosbags message serialized by rosbags, deserialized by rclpy.
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    out = numpy_to_cloud(via_bag.xyz, via_bag.intensity, frame_id='b', stamp_ns=7,
                         types=TYPES)  # fmt: skip
    back = deserialize_message(
        bytes(store.serialize_cdr(out, 'sensor_msgs/msg/PointCloud2')), PointCloud2
    )
    again = cloud_to_numpy(back)
    np.testing.assert_array_equal(again.xyz, via_bag.xyz)
    assert (again.frame_id, again.stamp_ns) == ('b', 7)


def test_import_is_ros_free():
    """The bag tools import this module without ROS: no rclpy/sensor_msgs at import time."""
    import subprocess
    import sys

    code = (
        'import sys, relato_ros.pointcloud; '
        "bad = [m for m in ('rclpy', 'sensor_msgs', 'std_msgs') if m in sys.modules]; "
        'assert not bad, bad'
    )
    subprocess.run([sys.executable, '-c', code], check=True, cwd=ROOT)
