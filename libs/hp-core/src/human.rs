//! The authors' conventions for human (VR) captures, applied in one place.
//!
//! From the XR session (y-up) to the unified space (`opentv` Preprocessor +
//! `constants_vuer`):
//! * head: `G·M_head·G⁻¹`; only its rotation enters the state (translation dropped);
//! * wrist: `(G·M_wrist·G⁻¹)·hand2inspire`, then **only the head translation is
//!   subtracted** — the orientation stays in the world frame, not the head frame;
//! * landmarks: `hand2inspireᵀ · (G·M_wrist·G⁻¹)⁻¹ · (G·p)`, i.e. in the Inspire
//!   hand-base frame (keypoint 0, the wrist, is ≈ 0).

use nalgebra::Vector3;

use crate::geometry::{
    Pose, frame, hand_to_inspire, rot6d_from_rotation, xr_point_to_world, xr_pose_to_world,
};
use crate::layout::{self, Side};

/// WebXR joint indices of the fingertips (thumb, index, middle, ring, pinky).
pub const WEBXR_TIPS: [usize; 5] = [4, 9, 14, 19, 24];

/// The 25 WebXR hand joints as one chain per finger, from the wrist (0) out.
pub const FINGER_CHAINS: [&[usize]; 5] = [
    &[0, 1, 2, 3, 4],
    &[0, 5, 6, 7, 8, 9],
    &[0, 10, 11, 12, 13, 14],
    &[0, 15, 16, 17, 18, 19],
    &[0, 20, 21, 22, 23, 24],
];

/// The 24 bones (parent, child) of the WebXR hand: [`FINGER_CHAINS`] link by link.
pub const HAND_BONES: [(usize, usize); 24] = {
    let mut out = [(0, 0); 24];
    let (mut f, mut k) = (0, 0);
    while f < FINGER_CHAINS.len() {
        let chain = FINGER_CHAINS[f];
        let mut i = 1;
        while i < chain.len() {
            out[k] = (chain[i - 1], chain[i]);
            k += 1;
            i += 1;
        }
        f += 1;
    }
    out
};
/// Number of WebXR hand joints.
pub const WEBXR_JOINTS: usize = 25;

/// The head in the z-up world.
pub fn head_in_world(
    xr_from_head: &Pose<frame::XrWorld, frame::Head>,
) -> Pose<frame::World, frame::Head> {
    xr_pose_to_world(xr_from_head)
}

/// The hand base in the z-up world, its translation made head-relative as the authors
/// do (world axes, head position subtracted).
pub fn wrist_in_unified(
    xr_from_wrist: &Pose<frame::XrWorld, frame::XrWrist>,
    world_from_head: &Pose<frame::World, frame::Head>,
) -> Pose<frame::World, frame::HandBase> {
    let world_from_wrist = xr_pose_to_world(xr_from_wrist);
    let inspire: Pose<frame::XrWrist, frame::HandBase> =
        Pose::new(hand_to_inspire(), Vector3::zeros());
    let world_from_base = world_from_wrist * inspire;
    Pose::new(
        world_from_base.rotation,
        world_from_base.translation_m - world_from_head.translation_m,
    )
}

/// XR-world landmarks in the hand-base frame: `hand2inspireᵀ · (G·M·G⁻¹)⁻¹ · (G·p)`.
pub fn landmarks_in_hand_base(
    xr_from_wrist: &Pose<frame::XrWorld, frame::XrWrist>,
    landmarks_xr: &[Vector3<f64>],
) -> Vec<Vector3<f64>> {
    let world_from_wrist = xr_pose_to_world(xr_from_wrist);
    let inspire: Pose<frame::XrWrist, frame::HandBase> =
        Pose::new(hand_to_inspire(), Vector3::zeros());
    let base_from_world = (world_from_wrist * inspire).inverse();
    landmarks_xr
        .iter()
        .map(|p| base_from_world.transform_point(&xr_point_to_world(p)))
        .collect()
}

/// One tracked hand in the unified space.
pub struct HandInUnified {
    pub world_from_base: Pose<frame::World, frame::HandBase>,
    /// The 25 WebXR landmarks in the hand-base frame.
    pub landmarks: Vec<Vector3<f64>>,
}

/// The 54-D unified vector of a human frame.
pub fn unified_from_human(
    world_from_head: &Pose<frame::World, frame::Head>,
    left: &HandInUnified,
    right: &HandInUnified,
) -> [f64; 54] {
    let mut u = [0.0; 54];
    u[0..6].copy_from_slice(&rot6d_from_rotation(&world_from_head.rotation));
    for (side, hand) in [(Side::Left, left), (Side::Right, right)] {
        let rot = layout::wrist_rot6d(side);
        let pos = layout::wrist_pos(side);
        u[rot.offset..rot.offset + 6]
            .copy_from_slice(&rot6d_from_rotation(&hand.world_from_base.rotation));
        u[pos.offset..pos.offset + 3]
            .copy_from_slice(hand.world_from_base.translation_m.as_slice());
        for (i, &tip) in WEBXR_TIPS.iter().enumerate() {
            let f = layout::fingertip(side, i);
            if let Some(p) = hand.landmarks.get(tip) {
                u[f.offset..f.offset + 3].copy_from_slice(p.as_slice());
            }
        }
    }
    u
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation_from_rpy;
    use nalgebra::{Matrix3, Matrix4};

    fn mat4(p: &Pose<frame::XrWorld, frame::XrWrist>) -> Matrix4<f64> {
        p.to_matrix()
    }

    #[test]
    fn matches_the_reference_formulas_written_with_plain_matrices() {
        let g3 = Matrix3::new(0.0, 0.0, -1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0);
        let mut g = Matrix4::identity();
        g.fixed_view_mut::<3, 3>(0, 0).copy_from(&g3);
        let h2i3 = Matrix3::new(0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0);
        let mut h2i = Matrix4::identity();
        h2i.fixed_view_mut::<3, 3>(0, 0).copy_from(&h2i3);
        let head: Pose<frame::XrWorld, frame::Head> = Pose::new(
            rotation_from_rpy(0.1, 0.4, -0.2),
            Vector3::new(0.05, 1.6, -0.1),
        );
        let wrist: Pose<frame::XrWorld, frame::XrWrist> = Pose::new(
            rotation_from_rpy(-0.7, 0.2, 1.1),
            Vector3::new(0.25, 1.1, -0.45),
        );
        let world_head = head_in_world(&head);
        let got = wrist_in_unified(&wrist, &world_head);
        // rel_wrist = (G M G^-1) hand2inspire; t_wrist -= t_head
        let g_inv = g.try_inverse().unwrap();
        let mut want = g * mat4(&wrist) * g_inv * h2i;
        let head_t = (g * head.to_matrix() * g_inv)
            .fixed_view::<3, 1>(0, 3)
            .into_owned();
        let wt = want.fixed_view::<3, 1>(0, 3).into_owned() - head_t;
        want.fixed_view_mut::<3, 1>(0, 3).copy_from(&wt);
        assert!((got.to_matrix() - want).abs().max() < 1e-14);
        // keypoints: hand2inspire^T (G M G^-1)^-1 (G p)
        let p = Vector3::new(0.3, 1.0, -0.5);
        let gp = g3 * p;
        let m = g * mat4(&wrist) * g_inv;
        let local = h2i3.transpose() * (m.try_inverse().unwrap() * gp.push(1.0)).xyz();
        let ours = landmarks_in_hand_base(&wrist, &[p, wrist.translation_m]);
        assert!((ours[0] - local).norm() < 1e-14);
        assert!(
            ours[1].norm() < 1e-14,
            "keypoint 0 (the wrist) sits at the hand-base origin"
        );
    }

    #[test]
    fn the_unified_vector_carries_tips_in_order() {
        let head: Pose<frame::World, frame::Head> = Pose::identity();
        let lm: Vec<Vector3<f64>> = (0..25).map(|i| Vector3::new(i as f64, 0.0, 0.0)).collect();
        let hand = HandInUnified {
            world_from_base: Pose::identity(),
            landmarks: lm,
        };
        let u = unified_from_human(&head, &hand, &hand);
        let f = layout::field("left_ring_tip_pos_m").unwrap();
        assert_eq!(u[f.offset], 19.0);
        assert_eq!(&u[0..6], &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
    }
}
