//! Standard message definitions, used only when a file carries none for a type (older
//! rosbag2 `.db3` files) or carries one that does not fit its data. Field lists follow the
//! public ROS 2 interface definitions (`builtin_interfaces`, `std_msgs`, `geometry_msgs`,
//! `sensor_msgs`, `tf2_msgs`, `rcl_interfaces`); ROS 1 bags always carry their own.

use crate::msgdef::{Dialect, MsgDef, Registry, normalise_type_name, parse_body};

const DEFS: &[(&str, &str)] = &[
    ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n"),
    ("builtin_interfaces/Duration", "int32 sec\nuint32 nanosec\n"),
    (
        "std_msgs/Header",
        "builtin_interfaces/Time stamp\nstring frame_id\n",
    ),
    ("std_msgs/String", "string data\n"),
    ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
    ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
    (
        "geometry_msgs/Quaternion",
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    ),
    (
        "geometry_msgs/Pose",
        "Point position\nQuaternion orientation\n",
    ),
    (
        "geometry_msgs/PoseStamped",
        "std_msgs/Header header\nPose pose\n",
    ),
    (
        "geometry_msgs/PoseArray",
        "std_msgs/Header header\nPose[] poses\n",
    ),
    (
        "foxglove_msgs/CompressedImage",
        "builtin_interfaces/Time timestamp\nstring frame_id\nuint8[] data\nstring format\n",
    ),
    (
        "geometry_msgs/Transform",
        "Vector3 translation\nQuaternion rotation\n",
    ),
    (
        "geometry_msgs/TransformStamped",
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
    ),
    ("geometry_msgs/Twist", "Vector3 linear\nVector3 angular\n"),
    (
        "sensor_msgs/JointState",
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n",
    ),
    (
        "sensor_msgs/CompressedImage",
        "std_msgs/Header header\nstring format\nuint8[] data\n",
    ),
    (
        "sensor_msgs/Image",
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
    ),
    (
        "tf2_msgs/TFMessage",
        "geometry_msgs/TransformStamped[] transforms\n",
    ),
    (
        "service_msgs/ServiceEventInfo",
        "uint8 REQUEST_SENT=0\nuint8 REQUEST_RECEIVED=1\nuint8 RESPONSE_SENT=2\nuint8 RESPONSE_RECEIVED=3\nuint8 event_type\nbuiltin_interfaces/Time stamp\nchar[16] client_gid\nint64 sequence_number\n",
    ),
    (
        "rcl_interfaces/Log",
        "byte DEBUG=10\nbyte INFO=20\nbyte WARN=30\nbyte ERROR=40\nbyte FATAL=50\nbuiltin_interfaces/Time stamp\nuint8 level\nstring name\nstring msg\nstring file\nstring function\nuint32 line\n",
    ),
];

/// The bundled definition of one type (ROS 2 dialect only).
pub fn definition(name: &str, dialect: Dialect) -> Option<MsgDef> {
    if dialect != Dialect::Ros2 {
        return None;
    }
    let name = normalise_type_name(name);
    let (_, body) = DEFS.iter().find(|(n, _)| *n == name)?;
    parse_body(&name, body, dialect).ok()
}

/// A complete registry for `name` from bundled definitions alone.
pub fn registry(name: &str, dialect: Dialect) -> Option<Registry> {
    definition(name, dialect)?;
    let f = |n: &str| definition(n, dialect);
    Registry::from_lookup(name, dialect, &f).ok()
}

/// The full `ros2msg` text of a bundled type, as rosbag2 stores it: the type's own
/// definition, then each dependency after a line of 80 `=` and `MSG: pkg/Type`.
pub fn definition_text(name: &str) -> Option<String> {
    let root = normalise_type_name(name);
    let body = |n: &str| DEFS.iter().find(|(d, _)| *d == n).map(|(_, b)| *b);
    let mut out = body(&root)?.to_string();
    let reg = registry(&root, Dialect::Ros2)?;
    for (dep, _) in reg.defs.iter().filter(|(d, _)| **d != root) {
        out.push_str(&"=".repeat(80));
        out.push_str(&format!("\nMSG: {dep}\n"));
        out.push_str(body(dep)?);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_bundled_definition_is_complete() {
        for (name, _) in DEFS {
            let r = registry(name, Dialect::Ros2).unwrap_or_else(|| panic!("{name}"));
            assert!(!r.root_def().fields.is_empty(), "{name}");
        }
    }
}
