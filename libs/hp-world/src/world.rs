//! The synthetic world: scenes (background, object, placement cell), the four paper
//! tasks as waypoints relative to the object, and their trajectories in the task frame
//! (the robot's pelvis frame, z up; the human's head sits where the robot's would).

use hp_core::geometry::{rotation_from_rpy, slerp};
use nalgebra::{Rotation3, Unit, UnitQuaternion, Vector3};

pub use hp_core::rng::Rng;

pub const TASKS: [&str; 4] = ["grasp_horizontal", "grasp_vertical", "pour", "cup_passing"];
pub const BACKGROUNDS: [&str; 6] = ["paper", "wooden", "red", "green", "blue_check", "marble"];
pub const OBJECTS: [&str; 6] = ["bottle", "box_1", "box_2", "can", "cup", "mug"];

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    Cylinder { radius_m: f64 },
    Box { half_x_m: f64, half_y_m: f64 },
}

/// How an object looks: shape, size, body colour and a band colour (the label).
#[derive(Clone, Copy, Debug)]
pub struct Look {
    pub shape: Shape,
    pub height_m: f64,
    pub body: [f64; 3],
    pub band: [f64; 3],
    pub band_at: (f64, f64),
}

pub fn look(object: &str) -> Look {
    let cyl = |r| Shape::Cylinder { radius_m: r };
    match object {
        "bottle" => Look {
            shape: cyl(0.035),
            height_m: 0.22,
            body: [0.55, 0.8, 0.9],
            band: [0.1, 0.3, 0.9],
            band_at: (0.45, 0.65),
        },
        "box_1" => Look {
            shape: Shape::Box {
                half_x_m: 0.03,
                half_y_m: 0.03,
            },
            height_m: 0.12,
            body: [0.95, 0.8, 0.1],
            band: [0.2, 0.2, 0.2],
            band_at: (0.8, 0.9),
        },
        "box_2" => Look {
            shape: Shape::Box {
                half_x_m: 0.025,
                half_y_m: 0.05,
            },
            height_m: 0.08,
            body: [0.15, 0.35, 0.85],
            band: [0.95, 0.95, 0.95],
            band_at: (0.3, 0.5),
        },
        "can" => Look {
            shape: cyl(0.033),
            height_m: 0.12,
            body: [0.85, 0.05, 0.08],
            band: [0.85, 0.85, 0.85],
            band_at: (0.35, 0.6),
        },
        "cup" => Look {
            shape: cyl(0.04),
            height_m: 0.10,
            body: [0.95, 0.95, 0.92],
            band: [0.1, 0.5, 0.2],
            band_at: (0.6, 0.75),
        },
        _ => Look {
            shape: cyl(0.042),
            height_m: 0.11,
            body: [0.5, 0.25, 0.6],
            band: [0.95, 0.7, 0.2],
            band_at: (0.2, 0.3),
        },
    }
}

pub fn description(task: &str, object: &str) -> String {
    let thing = match object {
        "bottle" => "the water bottle",
        "box_1" => "the yellow box",
        "box_2" => "the blue box",
        "can" => "a can of coke",
        "cup" => "the white cup",
        _ => "the purple mug",
    };
    match task {
        "grasp_horizontal" => format!("grasp {thing} with right hand"),
        "grasp_vertical" => format!("pick up {thing} from above with right hand"),
        "pour" => format!("pour from {thing} with right hand"),
        _ => format!("pass {thing} from the right hand to the left hand"),
    }
}

/// The table and the 3×3 placement grid in the task frame.
#[derive(Clone, Copy, Debug)]
pub struct Table {
    pub z_m: f64,
    pub grid_center: Vector3<f64>,
    pub cell_m: f64,
}

impl Table {
    /// Cell `k` (row-major, 0..=8; rows go away from the body, columns left to right).
    pub fn cell_center(&self, k: u8) -> Vector3<f64> {
        let row = (k / 3) as f64 - 1.0;
        let col = (k % 3) as f64 - 1.0;
        self.grid_center + Vector3::new(row * self.cell_m, -col * self.cell_m, 0.0)
    }
}

/// A hand's pose and closure at one instant.
#[derive(Clone, Copy, Debug)]
pub struct HandPose {
    pub pos_m: Vector3<f64>,
    pub rot: Rotation3<f64>,
    /// 0 open … 1 closed.
    pub closure: f64,
}

/// One keyframe: both hands, the object's attachment.
#[derive(Clone, Copy, Debug)]
struct Key {
    t_s: f64,
    hands: [HandPose; 2],
    /// Which hand carries the object from this key on (None: on the table).
    carried_by: Option<usize>,
}

/// A task execution: keyframes, interpolated on demand.
pub struct Trajectory {
    keys: Vec<Key>,
    pub object_rest_m: Vector3<f64>,
    pub duration_s: f64,
}

fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

impl Trajectory {
    /// Plan `task` on `object_m` from the rest poses; a pour turns the right hand 1.4 rad
    /// about `pour_axis` (in that hand's frame; `Kit::pour_axis`); `speed` scales every
    /// segment's duration (1 = robot speed); `rng` draws the per-episode variation.
    pub fn plan(
        task: &str,
        object_m: Vector3<f64>,
        height_m: f64,
        rest: [HandPose; 2],
        pour_axis: &Unit<Vector3<f64>>,
        speed: f64,
        rng: &mut Rng,
    ) -> Trajectory {
        let j = |rng: &mut Rng, s: f64| {
            Vector3::new(rng.range(-s, s), rng.range(-s, s), rng.range(-s, s))
        };
        let grip_z = object_m.z + height_m * 0.55;
        let [l0, r0] = rest;
        let hp = |p: Vector3<f64>, rot: Rotation3<f64>, c: f64| HandPose {
            pos_m: p,
            rot,
            closure: c,
        };
        let tilt_down = r0.rot * rotation_from_rpy(0.0, 0.9, 0.0);
        let pour_rot = r0.rot * Rotation3::from_axis_angle(pour_axis, 1.4);
        let side_off = Vector3::new(-0.02, 0.09, 0.0);
        // (segment duration at robot speed, left, right, carried_by)
        let mut seq: Vec<(f64, HandPose, HandPose, Option<usize>)> = vec![(0.0, l0, r0, None)];
        match task {
            "grasp_horizontal" => {
                let at = Vector3::new(object_m.x, object_m.y, grip_z) + side_off;
                seq.push((
                    2.0,
                    l0,
                    hp(
                        at + Vector3::new(-0.06, 0.06, 0.04) + j(rng, 0.01),
                        r0.rot,
                        0.0,
                    ),
                    None,
                ));
                seq.push((1.5, l0, hp(at + j(rng, 0.005), r0.rot, 0.0), None));
                seq.push((1.0, l0, hp(at, r0.rot, 1.0), Some(1)));
                seq.push((
                    1.5,
                    l0,
                    hp(
                        at + Vector3::new(0.0, 0.0, 0.10) + j(rng, 0.01),
                        r0.rot,
                        1.0,
                    ),
                    Some(1),
                ));
                seq.push((
                    1.0,
                    l0,
                    hp(at + Vector3::new(0.0, 0.0, 0.10), r0.rot, 1.0),
                    Some(1),
                ));
            }
            "grasp_vertical" => {
                // From above, 3 cm over the top; a tall object (the 22 cm bottle) is taken
                // lower down its neck so the hand stays in the arm's workspace.
                let top = height_m.min(0.14);
                let at = Vector3::new(object_m.x, object_m.y, object_m.z + top + 0.03);
                seq.push((
                    2.0,
                    l0,
                    hp(
                        at + Vector3::new(0.0, 0.0, 0.08) + j(rng, 0.01),
                        tilt_down,
                        0.0,
                    ),
                    None,
                ));
                seq.push((1.5, l0, hp(at + j(rng, 0.005), tilt_down, 0.0), None));
                seq.push((1.0, l0, hp(at, tilt_down, 1.0), Some(1)));
                seq.push((
                    2.0,
                    l0,
                    hp(
                        at + Vector3::new(0.0, 0.0, 0.12) + j(rng, 0.01),
                        tilt_down,
                        1.0,
                    ),
                    Some(1),
                ));
            }
            "pour" => {
                let at = Vector3::new(object_m.x, object_m.y, grip_z) + side_off;
                let over = at + Vector3::new(0.0, 0.15, 0.12) + j(rng, 0.01);
                seq.push((
                    2.0,
                    l0,
                    hp(at + Vector3::new(-0.06, 0.06, 0.04), r0.rot, 0.0),
                    None,
                ));
                seq.push((1.0, l0, hp(at, r0.rot, 1.0), Some(1)));
                seq.push((1.5, l0, hp(over, r0.rot, 1.0), Some(1)));
                seq.push((1.5, l0, hp(over, pour_rot, 1.0), Some(1)));
                seq.push((1.5, l0, hp(over, r0.rot, 1.0), Some(1)));
            }
            _ => {
                // cup passing: right grasps, brings it to the middle, left takes it.
                let at = Vector3::new(object_m.x, object_m.y, grip_z) + side_off;
                let mid = Vector3::new(object_m.x, 0.0, grip_z + 0.08) + j(rng, 0.01);
                seq.push((
                    2.0,
                    l0,
                    hp(at + Vector3::new(-0.06, 0.06, 0.04), r0.rot, 0.0),
                    None,
                ));
                seq.push((1.0, l0, hp(at, r0.rot, 1.0), Some(1)));
                seq.push((1.5, l0, hp(mid - side_off, r0.rot, 1.0), Some(1)));
                let left_at = mid - side_off + Vector3::new(0.0, 0.18, 0.0);
                seq.push((
                    1.5,
                    hp(left_at, l0.rot, 0.0),
                    hp(mid - side_off, r0.rot, 1.0),
                    Some(1),
                ));
                seq.push((
                    1.0,
                    hp(left_at, l0.rot, 1.0),
                    hp(mid - side_off, r0.rot, 0.0),
                    Some(0),
                ));
                seq.push((
                    1.5,
                    hp(left_at + Vector3::new(0.0, 0.1, 0.0), l0.rot, 1.0),
                    r0,
                    Some(0),
                ));
            }
        }
        let mut t = 0.0;
        let mut keys = Vec::new();
        for (d, l, r, c) in seq {
            t += d * speed * rng.range(0.8, 1.2);
            keys.push(Key {
                t_s: t,
                hands: [l, r],
                carried_by: c,
            });
        }
        Trajectory {
            duration_s: t,
            keys,
            object_rest_m: object_m,
        }
    }

    /// The grasp: the first key at which a hand carries the object (time, hand, that
    /// hand's position).
    pub fn grasp(&self) -> Option<(f64, usize, Vector3<f64>)> {
        self.keys
            .iter()
            .find_map(|k| k.carried_by.map(|h| (k.t_s, h, k.hands[h].pos_m)))
    }

    fn segment(&self, t: f64) -> (usize, f64) {
        let t = t.clamp(0.0, self.duration_s);
        let k = self
            .keys
            .iter()
            .position(|k| k.t_s >= t)
            .unwrap_or(self.keys.len() - 1)
            .max(1);
        let (a, b) = (&self.keys[k - 1], &self.keys[k]);
        let s = if b.t_s > a.t_s {
            (t - a.t_s) / (b.t_s - a.t_s)
        } else {
            1.0
        };
        (k, min_jerk(s))
    }

    pub fn hands(&self, t: f64) -> [HandPose; 2] {
        let (k, s) = self.segment(t);
        let (a, b) = (&self.keys[k - 1], &self.keys[k]);
        let mut out = a.hands;
        for (h, o) in out.iter_mut().enumerate() {
            let (p, q) = (&a.hands[h], &b.hands[h]);
            let qa = UnitQuaternion::from_rotation_matrix(&p.rot);
            let qb = UnitQuaternion::from_rotation_matrix(&q.rot);
            *o = HandPose {
                pos_m: p.pos_m * (1.0 - s) + q.pos_m * s,
                rot: slerp(&qa, &qb, s).to_rotation_matrix(),
                closure: p.closure * (1.0 - s) + q.closure * s,
            };
        }
        out
    }

    /// The object's position: on the table, or following the hand that carries it.
    pub fn object(&self, t: f64) -> Vector3<f64> {
        let (k, _) = self.segment(t);
        let carrier = self.keys[k - 1].carried_by.filter(|_| t > self.keys[0].t_s);
        // The offset between the carrying hand and the object at the key it was taken.
        let mut pos = self.object_rest_m;
        let mut owner: Option<(usize, Vector3<f64>)> = None;
        for i in 0..k {
            let key = &self.keys[i];
            match (key.carried_by, owner) {
                (Some(h), Some((o, _))) if o == h => {}
                (Some(h), _) => {
                    let off = pos - key.hands[h].pos_m;
                    owner = Some((h, off));
                }
                (None, _) => owner = None,
            }
            if let Some((h, off)) = owner {
                pos = key.hands[h].pos_m + off;
            }
        }
        match (carrier, owner) {
            (Some(h), Some((o, off))) if h == o => self.hands(t)[h].pos_m + off,
            _ => pos,
        }
    }
}
