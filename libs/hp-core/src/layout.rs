//! The unified human-centric state–action space (54-D), its mapping to the authors'
//! zero-padded 128-D vector, and the 26-D robot joint layout.
//!
//! The table here mirrors `schemas/unified-space.v1.json`; a test keeps them equal.

use crate::geometry::GeomError;

/// One named field of the 54-D space.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub len: usize,
    pub unit: &'static str,
    pub frame: &'static str,
    /// Where the field sits in the authors' 128-D vector.
    pub hat128_offset: usize,
}

/// Dimension of the unified space.
pub const DIM: usize = 54;
/// Dimension of the authors' padded vector.
pub const HAT_DIM: usize = 128;

const WORLD: &str = "world_zup";
const WRIST_POS: &str = "world_zup_minus_head";
const L_BASE: &str = "left_hand_base";
const R_BASE: &str = "right_hand_base";

/// The 54-D layout, in order. Fingertips are thumb, index, middle, ring, pinky (WebXR
/// joints 4, 9, 14, 19, 24).
pub const FIELDS: [Field; 15] = [
    Field {
        name: "head_rot6d",
        offset: 0,
        len: 6,
        unit: "1",
        frame: WORLD,
        hat128_offset: 3,
    },
    Field {
        name: "left_wrist_rot6d",
        offset: 6,
        len: 6,
        unit: "1",
        frame: WORLD,
        hat128_offset: 83,
    },
    Field {
        name: "left_wrist_pos_m",
        offset: 12,
        len: 3,
        unit: "m",
        frame: WRIST_POS,
        hat128_offset: 80,
    },
    Field {
        name: "right_wrist_rot6d",
        offset: 15,
        len: 6,
        unit: "1",
        frame: WORLD,
        hat128_offset: 33,
    },
    Field {
        name: "right_wrist_pos_m",
        offset: 21,
        len: 3,
        unit: "m",
        frame: WRIST_POS,
        hat128_offset: 30,
    },
    Field {
        name: "left_thumb_tip_pos_m",
        offset: 24,
        len: 3,
        unit: "m",
        frame: L_BASE,
        hat128_offset: 13,
    },
    Field {
        name: "left_index_tip_pos_m",
        offset: 27,
        len: 3,
        unit: "m",
        frame: L_BASE,
        hat128_offset: 16,
    },
    Field {
        name: "left_middle_tip_pos_m",
        offset: 30,
        len: 3,
        unit: "m",
        frame: L_BASE,
        hat128_offset: 19,
    },
    Field {
        name: "left_ring_tip_pos_m",
        offset: 33,
        len: 3,
        unit: "m",
        frame: L_BASE,
        hat128_offset: 22,
    },
    Field {
        name: "left_pinky_tip_pos_m",
        offset: 36,
        len: 3,
        unit: "m",
        frame: L_BASE,
        hat128_offset: 25,
    },
    Field {
        name: "right_thumb_tip_pos_m",
        offset: 39,
        len: 3,
        unit: "m",
        frame: R_BASE,
        hat128_offset: 43,
    },
    Field {
        name: "right_index_tip_pos_m",
        offset: 42,
        len: 3,
        unit: "m",
        frame: R_BASE,
        hat128_offset: 46,
    },
    Field {
        name: "right_middle_tip_pos_m",
        offset: 45,
        len: 3,
        unit: "m",
        frame: R_BASE,
        hat128_offset: 49,
    },
    Field {
        name: "right_ring_tip_pos_m",
        offset: 48,
        len: 3,
        unit: "m",
        frame: R_BASE,
        hat128_offset: 52,
    },
    Field {
        name: "right_pinky_tip_pos_m",
        offset: 51,
        len: 3,
        unit: "m",
        frame: R_BASE,
        hat128_offset: 55,
    },
];

/// Slots of the 128-D vector outside the 54 that the authors fill: head position (always
/// zero in their code), keypoint 0 of each hand (≈ 0 for people, exactly 0 for robots),
/// and the 26 robot joint positions (when raw qpos is used as state).
pub const HAT_HEAD_POS: std::ops::Range<usize> = 0..3;
pub const HAT_LEFT_KEYPOINT0: std::ops::Range<usize> = 10..13;
pub const HAT_RIGHT_KEYPOINT0: std::ops::Range<usize> = 40..43;
pub const HAT_QPOS: std::ops::Range<usize> = 100..126;

pub fn field(name: &str) -> Option<&'static Field> {
    FIELDS.iter().find(|f| f.name == name)
}

/// A side of the body.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Side {
    Left,
    Right,
}

impl Side {
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];

    /// The URDF link prefix (`L`, `R`).
    pub fn prefix(self) -> &'static str {
        match self {
            Side::Left => "L",
            Side::Right => "R",
        }
    }

    /// The field-name prefix (`left`, `right`).
    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }

    fn index(self) -> usize {
        match self {
            Side::Left => 0,
            Side::Right => 1,
        }
    }
}

/// Fingers in the unified order (WebXR tips 4, 9, 14, 19, 24).
pub const FINGERS: [&str; 5] = ["thumb", "index", "middle", "ring", "pinky"];

/// `<side>_wrist_rot6d`.
pub fn wrist_rot6d(side: Side) -> &'static Field {
    &FIELDS[1 + 2 * side.index()]
}

/// `<side>_wrist_pos_m`.
pub fn wrist_pos(side: Side) -> &'static Field {
    &FIELDS[2 + 2 * side.index()]
}

/// `<side>_<finger>_tip_pos_m`, `finger` indexing [`FINGERS`] (< 5).
pub fn fingertip(side: Side, finger: usize) -> &'static Field {
    assert!(finger < FINGERS.len(), "finger {finger} of 5");
    &FIELDS[5 + 5 * side.index() + finger]
}

/// What a 128-D vector holds besides the 54 unified dimensions, so that
/// 128 → 54 → 128 is exact.
#[derive(Clone, Debug, PartialEq)]
pub struct HatExtras<T> {
    pub head_pos: [T; 3],
    pub left_keypoint0: [T; 3],
    pub right_keypoint0: [T; 3],
    pub qpos: [T; 26],
}

impl<T: Copy + Default> Default for HatExtras<T> {
    fn default() -> Self {
        HatExtras {
            head_pos: [T::default(); 3],
            left_keypoint0: [T::default(); 3],
            right_keypoint0: [T::default(); 3],
            qpos: [T::default(); 26],
        }
    }
}

/// Errors of the 54/128-D mappings.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LayoutError {
    #[error("expected a {expected}-D vector, found {found}")]
    WrongLength { expected: usize, found: usize },
    #[error("index {index} of the 128-D vector is padding but holds a non-zero value")]
    NonZeroPadding { index: usize },
    #[error("index {index} is not finite")]
    NonFinite { index: usize },
    #[error(transparent)]
    Geometry(#[from] GeomError),
}

/// Whether index `i` of the 128-D vector is padding (never written by the authors).
pub fn is_hat_padding(i: usize) -> bool {
    HAT_PADDING.get(i).copied().unwrap_or(true)
}

/// Per index of the 128-D vector: padding (not a field of [`FIELDS`] nor one of the
/// extras). A table, because `from_hat128` checks every index of every frame.
const HAT_PADDING: [bool; HAT_DIM] = {
    let mut pad = [true; HAT_DIM];
    let mut f = 0;
    while f < FIELDS.len() {
        let mut i = FIELDS[f].hat128_offset;
        while i < FIELDS[f].hat128_offset + FIELDS[f].len {
            pad[i] = false;
            i += 1;
        }
        f += 1;
    }
    let extras = [
        HAT_HEAD_POS,
        HAT_LEFT_KEYPOINT0,
        HAT_RIGHT_KEYPOINT0,
        HAT_QPOS,
    ];
    let mut e = 0;
    while e < extras.len() {
        let mut i = extras[e].start;
        while i < extras[e].end {
            pad[i] = false;
            i += 1;
        }
        e += 1;
    }
    pad
};

/// 54-D → 128-D, bit for bit; padding is zero.
pub fn to_hat128<T: Copy + Default>(
    u: &[T],
    extras: &HatExtras<T>,
) -> Result<[T; HAT_DIM], LayoutError> {
    if u.len() != DIM {
        return Err(LayoutError::WrongLength {
            expected: DIM,
            found: u.len(),
        });
    }
    let mut v = [T::default(); HAT_DIM];
    for f in &FIELDS {
        v[f.hat128_offset..f.hat128_offset + f.len].copy_from_slice(&u[f.offset..f.offset + f.len]);
    }
    v[HAT_HEAD_POS].copy_from_slice(&extras.head_pos);
    v[HAT_LEFT_KEYPOINT0].copy_from_slice(&extras.left_keypoint0);
    v[HAT_RIGHT_KEYPOINT0].copy_from_slice(&extras.right_keypoint0);
    v[HAT_QPOS].copy_from_slice(&extras.qpos);
    Ok(v)
}

/// 128-D → 54-D plus the extras, bit for bit. Non-zero padding is an error naming the
/// index (it means the file is not in the authors' layout).
pub fn from_hat128<T: Copy + Default + PartialEq>(
    v: &[T],
) -> Result<([T; DIM], HatExtras<T>), LayoutError> {
    if v.len() != HAT_DIM {
        return Err(LayoutError::WrongLength {
            expected: HAT_DIM,
            found: v.len(),
        });
    }
    if let Some(index) = (0..HAT_DIM).find(|&i| is_hat_padding(i) && v[i] != T::default()) {
        return Err(LayoutError::NonZeroPadding { index });
    }
    let mut u = [T::default(); DIM];
    for f in &FIELDS {
        u[f.offset..f.offset + f.len].copy_from_slice(&v[f.hat128_offset..f.hat128_offset + f.len]);
    }
    let mut e = HatExtras::default();
    e.head_pos.copy_from_slice(&v[HAT_HEAD_POS]);
    e.left_keypoint0.copy_from_slice(&v[HAT_LEFT_KEYPOINT0]);
    e.right_keypoint0.copy_from_slice(&v[HAT_RIGHT_KEYPOINT0]);
    e.qpos.copy_from_slice(&v[HAT_QPOS]);
    Ok((u, e))
}

/// The authors' 26-D robot joint vector: left arm 7, left hand 6, right arm 7, right
/// hand 6. Hand order: index, middle, pinky, ring, thumb_yaw, thumb_pitch (pinocchio's
/// name-sorted order; pinky before ring).
pub const ROBOT_JOINT_DIM: usize = 26;
pub const HAND_ORDER: [&str; 6] = [
    "index_proximal",
    "middle_proximal",
    "pinky_proximal",
    "ring_proximal",
    "thumb_proximal_yaw",
    "thumb_proximal_pitch",
];

/// Inspire DDS/hardware order per hand: pinky, ring, middle, index, thumb_bend
/// (= thumb_proximal_pitch), thumb_rotation (= thumb_proximal_yaw); the 12-value
/// hardware vector is the right hand (ids 0–5) then the left (ids 6–11).
pub const INSPIRE_HW_ORDER: [&str; 6] = [
    "pinky_proximal",
    "ring_proximal",
    "middle_proximal",
    "index_proximal",
    "thumb_proximal_pitch",
    "thumb_proximal_yaw",
];

/// The authors' mapping of normalised Inspire commands (1 = open) back to joint angles,
/// in [`HAND_ORDER`]: `q = (1 − x)·(upper − lower) + lower`.
pub const INSPIRE_LOWER: [f64; 6] = [0.0, 0.0, 0.0, 0.0, -0.1, 0.0];
pub const INSPIRE_UPPER: [f64; 6] = [1.7, 1.7, 1.7, 1.7, 1.3, 0.5];

/// Reorder one hand's 6 values from hardware order to [`HAND_ORDER`].
pub fn inspire_hw_to_hand_order(hw: &[f64; 6]) -> [f64; 6] {
    let mut out = [0.0; 6];
    for (i, name) in HAND_ORDER.iter().enumerate() {
        let j = INSPIRE_HW_ORDER
            .iter()
            .position(|n| n == name)
            .expect("the two orders name the same joints");
        out[i] = hw[j];
    }
    out
}

/// Split the 12-value hardware vector (right 0–5, left 6–11) into (left, right), each in
/// [`HAND_ORDER`].
pub fn inspire_hw12_to_hands(hw: &[f64]) -> Result<([f64; 6], [f64; 6]), LayoutError> {
    if hw.len() != 12 {
        return Err(LayoutError::WrongLength {
            expected: 12,
            found: hw.len(),
        });
    }
    if let Some(index) = hw.iter().position(|x| !x.is_finite()) {
        return Err(LayoutError::NonFinite { index });
    }
    let right: [f64; 6] = hw[0..6].try_into().expect("6 values");
    let left: [f64; 6] = hw[6..12].try_into().expect("6 values");
    Ok((
        inspire_hw_to_hand_order(&left),
        inspire_hw_to_hand_order(&right),
    ))
}

/// Normalised Inspire command (in [`HAND_ORDER`], 1 = open) to joint angles (radians).
pub fn inspire_open_to_q(x: &[f64; 6]) -> Result<[f64; 6], LayoutError> {
    let mut q = [0.0; 6];
    for i in 0..6 {
        if !x[i].is_finite() {
            return Err(LayoutError::NonFinite { index: i });
        }
        q[i] = (1.0 - x[i]) * (INSPIRE_UPPER[i] - INSPIRE_LOWER[i]) + INSPIRE_LOWER[i];
    }
    Ok(q)
}

/// Joint angles to the normalised command (inverse of [`inspire_open_to_q`]).
pub fn inspire_q_to_open(q: &[f64; 6]) -> [f64; 6] {
    let mut x = [0.0; 6];
    for i in 0..6 {
        x[i] = 1.0 - (q[i] - INSPIRE_LOWER[i]) / (INSPIRE_UPPER[i] - INSPIRE_LOWER[i]);
    }
    x
}

#[cfg(test)]
mod tests {

    #[test]
    fn side_accessors_name_their_fields() {
        for side in Side::BOTH {
            let s = side.name();
            assert_eq!(wrist_rot6d(side).name, format!("{s}_wrist_rot6d"));
            assert_eq!(wrist_pos(side).name, format!("{s}_wrist_pos_m"));
            for (i, f) in FINGERS.iter().enumerate() {
                assert_eq!(fingertip(side, i).name, format!("{s}_{f}_tip_pos_m"));
            }
        }
    }
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn fields_tile_0_to_54() {
        let mut next = 0;
        for f in &FIELDS {
            assert_eq!(f.offset, next, "{}", f.name);
            next += f.len;
        }
        assert_eq!(next, DIM);
        // The reference's constants: L EEF 80:89, R EEF 30:39, head 0:9, L keypoints 10:28,
        // R keypoints 40:58.
        assert_eq!(field("left_wrist_pos_m").unwrap().hat128_offset, 80);
        assert_eq!(field("left_wrist_rot6d").unwrap().hat128_offset, 83);
        assert_eq!(field("right_wrist_pos_m").unwrap().hat128_offset, 30);
        assert_eq!(field("right_wrist_rot6d").unwrap().hat128_offset, 33);
        assert_eq!(field("left_pinky_tip_pos_m").unwrap().hat128_offset + 3, 28);
        assert_eq!(
            field("right_pinky_tip_pos_m").unwrap().hat128_offset + 3,
            58
        );
        let padding: Vec<usize> = (0..HAT_DIM).filter(|&i| is_hat_padding(i)).collect();
        let expected: Vec<usize> = [9]
            .into_iter()
            .chain(28..30)
            .chain(39..40)
            .chain(58..80)
            .chain(89..100)
            .chain(126..128)
            .collect();
        assert_eq!(padding, expected);
    }

    #[test]
    fn bad_vectors_are_errors() {
        assert_eq!(
            to_hat128(&[0.0f32; 53], &HatExtras::default()).unwrap_err(),
            LayoutError::WrongLength {
                expected: 54,
                found: 53
            }
        );
        let mut v = [0.0f32; 128];
        v[60] = 1.0;
        assert_eq!(
            from_hat128(&v).unwrap_err(),
            LayoutError::NonZeroPadding { index: 60 }
        );
        assert!(inspire_hw12_to_hands(&[0.0; 11]).is_err());
        let mut hw = [0.5; 12];
        hw[7] = f64::NAN;
        assert_eq!(
            inspire_hw12_to_hands(&hw).unwrap_err(),
            LayoutError::NonFinite { index: 7 }
        );
    }

    #[test]
    fn inspire_orders_and_ranges() {
        // hardware [pinky, ring, middle, index, thumb_bend, thumb_rot] -> authors' order
        let hand = inspire_hw_to_hand_order(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(hand, [4.0, 3.0, 1.0, 2.0, 6.0, 5.0]);
        let mut hw = [0.0; 12];
        hw[3] = 0.25; // right index
        hw[9] = 0.75; // left index
        let (l, r) = inspire_hw12_to_hands(&hw).unwrap();
        assert_eq!((l[0], r[0]), (0.75, 0.25));
        assert_eq!(inspire_open_to_q(&[1.0; 6]).unwrap(), INSPIRE_LOWER);
        assert_eq!(inspire_open_to_q(&[0.0; 6]).unwrap(), INSPIRE_UPPER);
        let q = [0.3, 1.0, 1.6, 0.0, 0.2, 0.45];
        let back = inspire_open_to_q(&inspire_q_to_open(&q)).unwrap();
        for i in 0..6 {
            assert!((back[i] - q[i]).abs() < 1e-15);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(128))]

        #[test]
        fn unified_to_hat_and_back_is_exact(u in proptest::collection::vec(any::<f32>(), DIM),
                                           q in proptest::collection::vec(any::<f32>(), 26)) {
            let mut extras = HatExtras::default();
            extras.qpos.copy_from_slice(&q);
            extras.left_keypoint0 = [1e-4, -2e-5, 3.0];
            let v = to_hat128(&u, &extras).unwrap();
            let (back, e) = from_hat128(&v).unwrap();
            prop_assert_eq!(back.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), u.iter().map(|x| x.to_bits()).collect::<Vec<_>>());
            prop_assert_eq!(e.qpos.map(f32::to_bits), extras.qpos.map(f32::to_bits));
            prop_assert_eq!(e.left_keypoint0, extras.left_keypoint0);
            let again = to_hat128(&back, &e).unwrap();
            prop_assert_eq!(again.map(f32::to_bits), v.map(f32::to_bits));
        }
    }
}
