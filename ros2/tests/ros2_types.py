"""The ROS 2 wire types the interop peers use, as Cyclone DDS IDL structs (field order and DDS
type names as ROS 2's rosidl generates them: `pkg::msg::dds_::Type_`). Imported by
ros2_interop.py and nav2_layer_peer.py; `load()` imports cyclonedds, so `--check` can run first.
"""

import sys
from dataclasses import dataclass, field
from types import SimpleNamespace


def check():
    """Exit status for `--check`: 0 when cyclonedds imports, 3 (with the reason) otherwise."""
    try:
        import cyclonedds.domain  # noqa: F401
        import cyclonedds.idl  # noqa: F401
    except Exception as e:  # noqa: BLE001
        print(f"cyclonedds cannot be imported: {e}", file=sys.stderr)
        return 3
    return 0


def load():
    from cyclonedds.core import Policy, Qos
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.idl import IdlStruct
    from cyclonedds.idl.types import array, float32, float64, int8, int32, sequence, uint8, uint16, uint32
    from cyclonedds.pub import DataWriter
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration

    @dataclass
    class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
        sec: int32 = 0
        nanosec: uint32 = 0

    @dataclass
    class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
        stamp: Time = field(default_factory=Time)
        frame_id: str = ""

    @dataclass
    class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
        header: Header = field(default_factory=Header)
        height: uint32 = 0
        width: uint32 = 0
        encoding: str = ""
        is_bigendian: uint8 = 0
        step: uint32 = 0
        # ROS's uint8[]; a bytes value serialises as is (iterating it gives the ints).
        data: sequence[uint8] = b""

    @dataclass
    class CompressedImage(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
        header: Header = field(default_factory=Header)
        format: str = ""
        data: sequence[uint8] = b""

    @dataclass
    class VisionClass(IdlStruct, typename="vision_msgs::msg::dds_::VisionClass_"):
        class_id: uint16 = 0
        class_name: str = ""

    @dataclass
    class LabelInfo(IdlStruct, typename="vision_msgs::msg::dds_::LabelInfo_"):
        header: Header = field(default_factory=Header)
        class_map: sequence[VisionClass] = field(default_factory=list)
        threshold: float32 = 0.0

    @dataclass
    class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
        x: float64 = 0.0
        y: float64 = 0.0
        z: float64 = 0.0

    @dataclass
    class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
        x: float64 = 0.0
        y: float64 = 0.0
        z: float64 = 0.0
        w: float64 = 1.0

    @dataclass
    class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
        position: Point = field(default_factory=Point)
        orientation: Quaternion = field(default_factory=Quaternion)

    @dataclass
    class MapMetaData(IdlStruct, typename="nav_msgs::msg::dds_::MapMetaData_"):
        map_load_time: Time = field(default_factory=Time)
        resolution: float32 = 0.0
        width: uint32 = 0
        height: uint32 = 0
        origin: Pose = field(default_factory=Pose)

    @dataclass
    class OccupancyGrid(IdlStruct, typename="nav_msgs::msg::dds_::OccupancyGrid_"):
        header: Header = field(default_factory=Header)
        info: MapMetaData = field(default_factory=MapMetaData)
        data: sequence[int8] = field(default_factory=list)

    @dataclass
    class KeyValue(IdlStruct, typename="diagnostic_msgs::msg::dds_::KeyValue_"):
        key: str = ""
        value: str = ""

    @dataclass
    class DiagnosticStatus(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticStatus_"):
        level: uint8 = 0
        name: str = ""
        message: str = ""
        hardware_id: str = ""
        values: sequence[KeyValue] = field(default_factory=list)

    @dataclass
    class DiagnosticArray(IdlStruct, typename="diagnostic_msgs::msg::dds_::DiagnosticArray_"):
        header: Header = field(default_factory=Header)
        status: sequence[DiagnosticStatus] = field(default_factory=list)

    @dataclass
    class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
        x_offset: uint32 = 0
        y_offset: uint32 = 0
        height: uint32 = 0
        width: uint32 = 0
        do_rectify: bool = False

    @dataclass
    class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
        header: Header = field(default_factory=Header)
        height: uint32 = 0
        width: uint32 = 0
        distortion_model: str = ""
        d: sequence[float64] = field(default_factory=list)
        k: array[float64, 9] = field(default_factory=lambda: [0.0] * 9)
        r: array[float64, 9] = field(default_factory=lambda: [0.0] * 9)
        p: array[float64, 12] = field(default_factory=lambda: [0.0] * 12)
        binning_x: uint32 = 0
        binning_y: uint32 = 0
        roi: RegionOfInterest = field(default_factory=RegionOfInterest)

    @dataclass
    class PointField(IdlStruct, typename="sensor_msgs::msg::dds_::PointField_"):
        name: str = ""
        offset: uint32 = 0
        datatype: uint8 = 0
        count: uint32 = 0

    @dataclass
    class PointCloud2(IdlStruct, typename="sensor_msgs::msg::dds_::PointCloud2_"):
        header: Header = field(default_factory=Header)
        height: uint32 = 0
        width: uint32 = 0
        fields: sequence[PointField] = field(default_factory=list)
        is_bigendian: bool = False
        point_step: uint32 = 0
        row_step: uint32 = 0
        data: sequence[uint8] = b""
        is_dense: bool = False

    @dataclass
    class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
        x: float64 = 0.0
        y: float64 = 0.0
        z: float64 = 0.0

    @dataclass
    class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
        translation: Vector3 = field(default_factory=Vector3)
        rotation: Quaternion = field(default_factory=Quaternion)

    @dataclass
    class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
        header: Header = field(default_factory=Header)
        child_frame_id: str = ""
        transform: Transform = field(default_factory=Transform)

    @dataclass
    class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
        transforms: sequence[TransformStamped] = field(default_factory=list)

    return SimpleNamespace(**{k: v for k, v in locals().items() if not k.startswith("_")})
