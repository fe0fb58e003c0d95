//! The message types ingest needs, read from decoded values by field name, so the same
//! code serves ROS 1 and ROS 2 (whose definitions of these types share field names).

use crate::value::Value;

fn stamp_ns(v: &Value) -> Option<i64> {
    v.path("header.stamp").and_then(Value::as_time_ns)
}

/// Move the `data` byte array out of a decoded message.
fn take_data(v: Value) -> Result<Vec<u8>, String> {
    match v {
        Value::Struct(fields) => {
            fields
                .into_iter()
                .find(|(n, _)| &**n == "data")
                .and_then(|(_, d)| match d {
                    Value::Bytes(b) => Some(b),
                    _ => None,
                })
        }
        _ => None,
    }
    .ok_or_else(|| "`data` is not a byte array".to_string())
}

fn need<'a>(v: &'a Value, path: &str, ty: &str) -> Result<&'a Value, String> {
    v.path(path)
        .ok_or_else(|| format!("{ty} without field `{path}`"))
}

#[derive(Clone, Debug, PartialEq)]
pub struct JointState {
    pub stamp_ns: Option<i64>,
    pub name: Vec<String>,
    pub position: Vec<f64>,
}

pub fn joint_state(v: &Value) -> Result<JointState, String> {
    const T: &str = "sensor_msgs/JointState";
    let name = need(v, "name", T)?
        .to_string_vec()
        .ok_or("`name` is not a string array")?;
    let position = need(v, "position", T)?
        .to_f64_vec()
        .ok_or("`position` is not a number array")?;
    if !position.is_empty() && position.len() != name.len() {
        return Err(format!(
            "{} names but {} positions",
            name.len(),
            position.len()
        ));
    }
    Ok(JointState {
        stamp_ns: stamp_ns(v),
        name,
        position,
    })
}

#[derive(Clone, Debug, PartialEq)]
pub struct CompressedImage {
    pub stamp_ns: Option<i64>,
    pub format: String,
    pub data: Vec<u8>,
}

pub fn compressed_image(v: Value) -> Result<CompressedImage, String> {
    const T: &str = "sensor_msgs/CompressedImage";
    let stamp_ns = stamp_ns(&v);
    let format = need(&v, "format", T)?
        .as_str()
        .ok_or("`format` is not a string")?
        .to_string();
    let data = take_data(v)?;
    Ok(CompressedImage {
        stamp_ns,
        format,
        data,
    })
}

#[derive(Clone, Debug, PartialEq)]
pub struct RawImage {
    pub stamp_ns: Option<i64>,
    pub width: u32,
    pub height: u32,
    pub encoding: String,
    pub step: u32,
    pub data: Vec<u8>,
}

pub fn raw_image(v: Value) -> Result<RawImage, String> {
    const T: &str = "sensor_msgs/Image";
    let u = |p: &str| -> Result<u32, String> {
        need(&v, p, T)?
            .as_i64()
            .and_then(|x| u32::try_from(x).ok())
            .ok_or_else(|| format!("`{p}` is not a u32"))
    };
    let (width, height, step) = (u("width")?, u("height")?, u("step")?);
    let encoding = need(&v, "encoding", T)?
        .as_str()
        .ok_or("`encoding` is not a string")?
        .to_string();
    let stamp_ns = stamp_ns(&v);
    let data = take_data(v)?;
    if (step as u64) * (height as u64) > data.len() as u64 {
        return Err(format!(
            "{width}x{height} image with step {step} needs {} bytes, has {}",
            step as u64 * height as u64,
            data.len()
        ));
    }
    Ok(RawImage {
        stamp_ns,
        width,
        height,
        encoding,
        step,
        data,
    })
}

#[derive(Clone, Debug, PartialEq)]
pub struct PoseStamped {
    pub stamp_ns: Option<i64>,
    pub frame_id: String,
    pub position_m: [f64; 3],
    /// x, y, z, w.
    pub orientation_xyzw: [f64; 4],
}

pub fn pose_stamped(v: &Value) -> Result<PoseStamped, String> {
    const T: &str = "geometry_msgs/PoseStamped";
    let n = |p: &str| -> Result<f64, String> {
        need(v, p, T)?
            .as_f64()
            .ok_or_else(|| format!("`{p}` is not a number"))
    };
    Ok(PoseStamped {
        stamp_ns: stamp_ns(v),
        frame_id: v
            .path("header.frame_id")
            .and_then(Value::as_str)
            .unwrap_or_default()
            .to_string(),
        position_m: [
            n("pose.position.x")?,
            n("pose.position.y")?,
            n("pose.position.z")?,
        ],
        orientation_xyzw: [
            n("pose.orientation.x")?,
            n("pose.orientation.y")?,
            n("pose.orientation.z")?,
            n("pose.orientation.w")?,
        ],
    })
}

/// A pose as (position m, quaternion x y z w).
pub type PoseXyzw = ([f64; 3], [f64; 4]);

/// `geometry_msgs/PoseArray`: its stamp and poses.
pub fn pose_array(v: &Value) -> Result<(Option<i64>, Vec<PoseXyzw>), String> {
    let Some(Value::Array(ps)) = v.field("poses") else {
        return Err("geometry_msgs/PoseArray without `poses`".into());
    };
    let mut out = Vec::with_capacity(ps.len());
    for p in ps {
        let n = |path: &str| -> Result<f64, String> {
            p.path(path)
                .and_then(Value::as_f64)
                .ok_or_else(|| format!("pose without `{path}`"))
        };
        out.push((
            [n("position.x")?, n("position.y")?, n("position.z")?],
            [
                n("orientation.x")?,
                n("orientation.y")?,
                n("orientation.z")?,
                n("orientation.w")?,
            ],
        ));
    }
    Ok((stamp_ns(v), out))
}

/// `foxglove_msgs/CompressedImage` (or `sensor_msgs/CompressedImage`): stamp and bytes.
pub fn any_compressed_image(v: Value) -> Result<CompressedImage, String> {
    if v.field("header").is_some() {
        return compressed_image(v);
    }
    let stamp_ns = v.field("timestamp").and_then(Value::as_time_ns);
    let format = v
        .field("format")
        .and_then(Value::as_str)
        .unwrap_or_default()
        .to_string();
    let data = take_data(v)?;
    Ok(CompressedImage {
        stamp_ns,
        format,
        data,
    })
}
