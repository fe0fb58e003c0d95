//! The stage's parameters, resolved and checked once.

use std::collections::BTreeMap;

use hp_core::kinematics::{Robot, RobotKind, TipConvention};
use hp_core::{Job, StageError};

/// The topics a ROS log is read from.
pub struct Topics {
    pub joints: String,
    /// One (left) or two (left, right) cameras; none is allowed.
    pub images: Vec<String>,
    pub left_wrist_cmd: String,
    pub right_wrist_cmd: String,
    pub head_cmd: String,
}

impl Topics {
    /// Whether the reader decodes this topic at all.
    pub fn wanted(&self, topic: &str) -> bool {
        topic == self.joints
            || self.images.iter().any(|t| t == topic)
            || [&self.left_wrist_cmd, &self.right_wrist_cmd, &self.head_cmd]
                .iter()
                .any(|t| *t == topic)
    }
}

pub struct Params {
    pub kind: RobotKind,
    pub robot: Robot,
    pub tips: TipConvention,
    pub topics: Topics,
    /// `action = "command"`: wrists and head from the teleop commands where present;
    /// otherwise the next state alone.
    pub use_commands: bool,
    pub tol_ns: i64,
    pub min_fraction: f64,
    /// Quality of the one re-encode: raw `sensor_msgs/Image` frames to JPEG.
    pub jpeg_quality: u8,
    /// `joint_map`: JointState names renamed to the URDF's.
    pub rename: BTreeMap<String, String>,
}

impl Params {
    pub fn from_job(job: &Job) -> Result<Params, StageError> {
        let kind = RobotKind::from_name(job.param_str("robot")?)
            .map_err(|e| StageError::internal(format!("parameter `robot`: {e}")))?;
        let robot = Robot::new(kind).map_err(StageError::from_error)?;
        let tips = TipConvention::from_name(job.param_str("tips")?)
            .ok_or_else(|| StageError::internal("parameter `tips`: expected `hat` or `clean`"))?;
        let images = job.param_str_list("image_topics")?;
        if images.len() > 2 {
            return Err(StageError::internal(
                "parameter `image_topics`: at most two cameras (left, right)",
            ));
        }
        let topics = Topics {
            joints: job.param_str("joint_topic")?.to_string(),
            images,
            left_wrist_cmd: job.param_str("left_wrist_cmd_topic")?.to_string(),
            right_wrist_cmd: job.param_str("right_wrist_cmd_topic")?.to_string(),
            head_cmd: job.param_str("head_cmd_topic")?.to_string(),
        };
        let use_commands = match job.param_str("action")? {
            "command" => true,
            "next_state" => false,
            other => {
                return Err(StageError::internal(format!(
                    "parameter `action`: `{other}` is not `command` or `next_state`"
                )));
            }
        };
        let mut rename = BTreeMap::new();
        for m in job.param_str_list("joint_map")? {
            let (a, b) = m.split_once('=').ok_or_else(|| {
                StageError::internal(format!("parameter `joint_map`: `{m}` is not `from=to`"))
            })?;
            rename.insert(a.trim().to_string(), b.trim().to_string());
        }
        Ok(Params {
            kind,
            robot,
            tips,
            topics,
            use_commands,
            tol_ns: (job.param_f64("sync_tolerance_ms")? * 1e6) as i64,
            min_fraction: job.param_f64("min_readable_fraction")?,
            jpeg_quality: job.param_i64("jpeg_quality")?.clamp(1, 100) as u8,
            rename,
        })
    }
}
