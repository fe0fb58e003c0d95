//! Rotations and poses with the authors' conventions, and frame-named pose types.
//!
//! * **6D rotation** = the first two **rows** of the rotation matrix,
//!   `[R00, R01, R02, R10, R11, R12]` (pytorch3d `matrix_to_rotation_6d`); decoding is
//!   Gram–Schmidt on the two 3-vectors, the results stacked as **rows**.
//! * **XR y-up → z-up**: `G = [[0,0,-1],[-1,0,0],[0,1,0]]` (x_fwd = −z_xr, y_left = −x_xr,
//!   z_up = y_xr); poses become `G·M·G⁻¹`, points `G·p`.
//! * **Hand → Inspire**: `hand2inspire = [[0,-1,0],[0,0,-1],[1,0,0]]`, applied on the right
//!   of the wrist pose.
//!
//! `Pose<A, B>` is the transform `a_from_b`: it maps coordinates in frame `B` to frame
//! `A`. Composition only type-checks when the inner frames agree.

use std::fmt;
use std::marker::PhantomData;
use std::ops::Mul;

use nalgebra::{Matrix3, Matrix4, Quaternion, Rotation3, UnitQuaternion, Vector3};

/// Geometry input errors.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeomError {
    #[error("value {index} is not finite ({value})")]
    NonFinite { index: usize, value: f64 },
    #[error("expected {expected} values, found {found}")]
    WrongLength { expected: usize, found: usize },
    #[error("rotation matrix has determinant {det:.3e} (zero: tracking lost?)")]
    ZeroDeterminant { det: f64 },
    #[error("matrix is not a rotation: |RᵀR − I| = {error:.3e}, det = {det:.6}")]
    NotOrthonormal { error: f64, det: f64 },
    #[error("6D rotation is degenerate: {what}")]
    Degenerate6d { what: &'static str },
    #[error("bottom row of the 4×4 pose is {row:?}, not [0, 0, 0, 1]")]
    NotRigid { row: [f64; 4] },
}

/// Tolerance on `|RᵀR − I|` (max abs entry) for a matrix to count as a rotation.
pub const ORTHONORMAL_TOL: f64 = 1e-6;

fn check_finite(v: &[f64]) -> Result<(), GeomError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(GeomError::NonFinite {
            index,
            value: v[index],
        }),
        None => Ok(()),
    }
}

/// A validated rotation matrix.
pub fn rotation_from_matrix(m: &Matrix3<f64>) -> Result<Rotation3<f64>, GeomError> {
    check_finite(m.as_slice())?;
    let det = m.determinant();
    if det.abs() < 1e-9 {
        return Err(GeomError::ZeroDeterminant { det });
    }
    let error = (m.transpose() * m - Matrix3::identity()).abs().max();
    if error > ORTHONORMAL_TOL || det < 0.0 {
        return Err(GeomError::NotOrthonormal { error, det });
    }
    Ok(Rotation3::from_matrix_unchecked(*m))
}

/// Encode a rotation as the first two rows of its matrix.
pub fn rot6d_from_rotation(r: &Rotation3<f64>) -> [f64; 6] {
    let m = r.matrix();
    [
        m[(0, 0)],
        m[(0, 1)],
        m[(0, 2)],
        m[(1, 0)],
        m[(1, 1)],
        m[(1, 2)],
    ]
}

/// Decode a 6D rotation: Gram–Schmidt on `a1 = d[0..3]`, `a2 = d[3..6]`, rows
/// `b1, b2, b1 × b2`. Degenerate inputs (a zero or parallel pair) are errors.
pub fn rotation_from_rot6d(d: &[f64]) -> Result<Rotation3<f64>, GeomError> {
    if d.len() != 6 {
        return Err(GeomError::WrongLength {
            expected: 6,
            found: d.len(),
        });
    }
    check_finite(d)?;
    let a1 = Vector3::new(d[0], d[1], d[2]);
    let a2 = Vector3::new(d[3], d[4], d[5]);
    let n1 = a1.norm();
    if n1 < 1e-9 {
        return Err(GeomError::Degenerate6d {
            what: "first row is zero",
        });
    }
    let b1 = a1 / n1;
    let u2 = a2 - b1 * b1.dot(&a2);
    let n2 = u2.norm();
    if n2 < 1e-9 * a2.norm().max(1e-300) || n2 < 1e-12 {
        return Err(GeomError::Degenerate6d {
            what: "second row is zero or parallel to the first",
        });
    }
    let b2 = u2 / n2;
    let b3 = b1.cross(&b2);
    let m = Matrix3::from_rows(&[b1.transpose(), b2.transpose(), b3.transpose()]);
    Ok(Rotation3::from_matrix_unchecked(m))
}

pub fn quaternion_from_rotation(r: &Rotation3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(r)
}

pub fn rotation_from_quaternion(q: &UnitQuaternion<f64>) -> Rotation3<f64> {
    q.to_rotation_matrix()
}

/// A quaternion from `[w, x, y, z]`, normalised; zero or non-finite input is an error.
pub fn quaternion_from_wxyz(q: &[f64]) -> Result<UnitQuaternion<f64>, GeomError> {
    if q.len() != 4 {
        return Err(GeomError::WrongLength {
            expected: 4,
            found: q.len(),
        });
    }
    check_finite(q)?;
    let raw = Quaternion::new(q[0], q[1], q[2], q[3]);
    if raw.norm() < 1e-12 {
        return Err(GeomError::Degenerate6d {
            what: "zero quaternion",
        });
    }
    Ok(UnitQuaternion::from_quaternion(raw))
}

/// Spherical linear interpolation along the shorter arc, at constant angular speed.
/// Nearly identical rotations fall back to normalised linear interpolation.
pub fn slerp(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>, t: f64) -> UnitQuaternion<f64> {
    let (qa, mut qb) = (a.into_inner(), b.into_inner());
    let mut dot = qa.dot(&qb);
    if dot < 0.0 {
        qb = -qb;
        dot = -dot;
    }
    if dot > 1.0 - 1e-12 {
        return UnitQuaternion::from_quaternion(qa * (1.0 - t) + qb * t);
    }
    let theta = dot.min(1.0).acos();
    let s = theta.sin();
    let wa = ((1.0 - t) * theta).sin() / s;
    let wb = (t * theta).sin() / s;
    UnitQuaternion::from_quaternion(qa * wa + qb * wb)
}

/// The angle (radians) of the relative rotation between two rotations.
pub fn angle_between(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    (a.inverse() * b).angle()
}

/// The XR (y-up) world to the z-up world used everywhere downstream.
pub fn xr_yup_to_zup() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, 0.0, -1.0, //
        -1.0, 0.0, 0.0, //
        0.0, 1.0, 0.0,
    ))
}

/// The rotation from the tracked hand frame to the Inspire hand-base frame.
pub fn hand_to_inspire() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, -1.0, 0.0, //
        0.0, 0.0, -1.0, //
        1.0, 0.0, 0.0,
    ))
}

/// A rotation from URDF roll-pitch-yaw (fixed axes X, Y, Z: `Rz(y)·Ry(p)·Rx(r)`).
pub fn rotation_from_rpy(roll: f64, pitch: f64, yaw: f64) -> Rotation3<f64> {
    Rotation3::from_euler_angles(roll, pitch, yaw)
}

/// Coordinate frames named in pose types. Markers only.
pub mod frame {
    macro_rules! frames {
        ($($(#[$doc:meta])* $name:ident),* $(,)?) => {
            $( $(#[$doc])* #[derive(Debug, Clone, Copy, PartialEq, Eq)] pub struct $name; )*
        };
    }
    frames!(
        /// The XR session's world, y-up (WebXR, Vuer).
        XrWorld,
        /// The gravity-aligned z-up world (x forward, y left), yaw as the session started.
        World,
        /// The head (XR camera) frame.
        Head,
        /// The robot pelvis (root link) frame.
        Pelvis,
        /// A tracked wrist, as the XR runtime reports it.
        XrWrist,
        /// The Inspire hand-base frame of the left hand.
        LeftHandBase,
        /// The Inspire hand-base frame of the right hand.
        RightHandBase,
        /// An Inspire hand-base frame (either hand).
        HandBase,
        /// Any other link (kinematics).
        Link,
    );
}

/// A rigid transform `a_from_b`: rotation and translation (metres).
pub struct Pose<A, B> {
    pub rotation: Rotation3<f64>,
    pub translation_m: Vector3<f64>,
    _frames: PhantomData<(A, B)>,
}

impl<A, B> Clone for Pose<A, B> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<A, B> Copy for Pose<A, B> {}

impl<A, B> PartialEq for Pose<A, B> {
    fn eq(&self, o: &Self) -> bool {
        self.rotation == o.rotation && self.translation_m == o.translation_m
    }
}

impl<A, B> fmt::Debug for Pose<A, B> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "Pose<{}, {}>(R={:?}, t={:?})",
            std::any::type_name::<A>()
                .rsplit("::")
                .next()
                .unwrap_or("?"),
            std::any::type_name::<B>()
                .rsplit("::")
                .next()
                .unwrap_or("?"),
            self.rotation.matrix().as_slice(),
            self.translation_m.as_slice()
        )
    }
}

impl<A, B> Pose<A, B> {
    pub fn new(rotation: Rotation3<f64>, translation_m: Vector3<f64>) -> Self {
        Pose {
            rotation,
            translation_m,
            _frames: PhantomData,
        }
    }

    pub fn identity() -> Self {
        Pose::new(Rotation3::identity(), Vector3::zeros())
    }

    /// From a 4×4 homogeneous matrix, validated (finite, rigid, orthonormal).
    pub fn from_matrix(m: &Matrix4<f64>) -> Result<Self, GeomError> {
        check_finite(m.as_slice())?;
        let row = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        if row != [0.0, 0.0, 0.0, 1.0] {
            return Err(GeomError::NotRigid { row });
        }
        let r = rotation_from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned())?;
        Ok(Pose::new(r, m.fixed_view::<3, 1>(0, 3).into_owned()))
    }

    /// From 16 floats in column-major order (WebXR, Vuer, AVP JSON).
    pub fn from_column_major(v: &[f64]) -> Result<Self, GeomError> {
        if v.len() != 16 {
            return Err(GeomError::WrongLength {
                expected: 16,
                found: v.len(),
            });
        }
        Pose::from_matrix(&Matrix4::from_column_slice(v))
    }

    pub fn to_matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(self.rotation.matrix());
        m.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&self.translation_m);
        m
    }

    /// `b_from_a`.
    pub fn inverse(&self) -> Pose<B, A> {
        let r = self.rotation.inverse();
        Pose::new(r, -(r * self.translation_m))
    }

    /// Map a point given in `B` to `A`.
    pub fn transform_point(&self, p_b: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p_b + self.translation_m
    }

    /// Relabel the frames (for conversions the types cannot see, e.g. after a change
    /// of basis). Use sparingly and say why at the call site.
    pub fn relabel<C, D>(self) -> Pose<C, D> {
        Pose::new(self.rotation, self.translation_m)
    }

    /// Decoupled SE(3) interpolation: translation linearly, rotation by slerp.
    pub fn interpolate(&self, other: &Self, t: f64) -> Self {
        let qa = UnitQuaternion::from_rotation_matrix(&self.rotation);
        let qb = UnitQuaternion::from_rotation_matrix(&other.rotation);
        Pose::new(
            slerp(&qa, &qb, t).to_rotation_matrix(),
            self.translation_m * (1.0 - t) + other.translation_m * t,
        )
    }
}

impl<A, B, C> Mul<Pose<B, C>> for Pose<A, B> {
    type Output = Pose<A, C>;
    fn mul(self, rhs: Pose<B, C>) -> Pose<A, C> {
        Pose::new(
            self.rotation * rhs.rotation,
            self.rotation * rhs.translation_m + self.translation_m,
        )
    }
}

/// An XR (y-up) pose re-expressed in the z-up world: `G·M·G⁻¹`.
pub fn xr_pose_to_world<B>(m: &Pose<frame::XrWorld, B>) -> Pose<frame::World, B> {
    let g = xr_yup_to_zup();
    Pose::new(g * m.rotation * g.inverse(), g * m.translation_m)
}

/// An XR (y-up) point in the z-up world: `G·p`.
pub fn xr_point_to_world(p: &Vector3<f64>) -> Vector3<f64> {
    xr_yup_to_zup() * p
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn rot_strategy() -> impl Strategy<Value = Rotation3<f64>> {
        (-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0)
            .prop_filter("non-zero quaternion", |(w, x, y, z)| {
                w * w + x * x + y * y + z * z > 1e-3
            })
            .prop_map(|(w, x, y, z)| {
                UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)).to_rotation_matrix()
            })
    }

    #[test]
    fn rot6d_is_the_first_two_rows() {
        let r = rotation_from_rpy(0.3, -0.2, 1.1);
        let d = rot6d_from_rotation(&r);
        let m = r.matrix();
        assert_eq!(
            d,
            [
                m[(0, 0)],
                m[(0, 1)],
                m[(0, 2)],
                m[(1, 0)],
                m[(1, 1)],
                m[(1, 2)]
            ]
        );
        // pytorch3d's decoder on a known non-orthonormal input: rows b1, b2, b3.
        let r = rotation_from_rot6d(&[2.0, 0.0, 0.0, 1.0, 3.0, 0.0]).unwrap();
        assert_eq!(
            r.matrix(),
            &Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
        );
    }

    #[test]
    fn conventions_match_the_reference() {
        // x_fwd = −z_xr, y_left = −x_xr, z_up = y_xr.
        let g = xr_yup_to_zup();
        assert_eq!(
            g * Vector3::new(0.0, 0.0, -1.0),
            Vector3::new(1.0, 0.0, 0.0)
        );
        assert_eq!(
            g * Vector3::new(-1.0, 0.0, 0.0),
            Vector3::new(0.0, 1.0, 0.0)
        );
        assert_eq!(g * Vector3::new(0.0, 1.0, 0.0), Vector3::new(0.0, 0.0, 1.0));
        assert!((hand_to_inspire().matrix().determinant() - 1.0).abs() < 1e-15);
        // URDF rpy = Rz(yaw) Ry(pitch) Rx(roll).
        let r = rotation_from_rpy(0.1, 0.2, 0.3);
        let manual = Rotation3::from_axis_angle(&Vector3::z_axis(), 0.3)
            * Rotation3::from_axis_angle(&Vector3::y_axis(), 0.2)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), 0.1);
        assert!((r.matrix() - manual.matrix()).abs().max() < 1e-15);
    }

    #[test]
    fn bad_matrices_are_typed_errors() {
        let zero = [0.0; 16];
        assert!(matches!(
            Pose::<frame::World, frame::Head>::from_column_major(&zero),
            Err(GeomError::NotRigid { .. })
        ));
        let mut m = Matrix4::<f64>::identity();
        m[(0, 0)] = 0.0;
        m[(1, 1)] = 0.0;
        m[(2, 2)] = 0.0;
        assert!(matches!(
            Pose::<frame::World, frame::Head>::from_matrix(&m),
            Err(GeomError::ZeroDeterminant { .. })
        ));
        let mut m = Matrix4::<f64>::identity();
        m[(0, 1)] = 0.5;
        assert!(matches!(
            Pose::<frame::World, frame::Head>::from_matrix(&m),
            Err(GeomError::NotOrthonormal { .. })
        ));
        let mut m = Matrix4::<f64>::identity();
        m[(2, 3)] = f64::NAN;
        assert!(matches!(
            Pose::<frame::World, frame::Head>::from_matrix(&m),
            Err(GeomError::NonFinite { index: 14, .. })
        ));
        assert!(matches!(
            rotation_from_rot6d(&[1.0, 0.0, 0.0, 2.0, 0.0, 0.0]),
            Err(GeomError::Degenerate6d { .. })
        ));
        assert!(matches!(
            rotation_from_rot6d(&[1.0; 5]),
            Err(GeomError::WrongLength { .. })
        ));
        assert!(matches!(
            rotation_from_rot6d(&[1.0, 0.0, f64::INFINITY, 0.0, 1.0, 0.0]),
            Err(GeomError::NonFinite { index: 2, .. })
        ));
    }

    #[test]
    fn poses_compose_by_frame() {
        let world_from_head: Pose<frame::World, frame::Head> = Pose::new(
            rotation_from_rpy(0.0, 0.0, 0.5),
            Vector3::new(1.0, 0.0, 1.5),
        );
        let head_from_wrist: Pose<frame::Head, frame::XrWrist> = Pose::new(
            rotation_from_rpy(0.2, 0.0, 0.0),
            Vector3::new(0.3, -0.2, -0.4),
        );
        let world_from_wrist = world_from_head * head_from_wrist;
        let back = world_from_head.inverse() * world_from_wrist;
        assert!((back.translation_m - head_from_wrist.translation_m).norm() < 1e-15);
        let p = Vector3::new(0.1, 0.2, 0.3);
        let direct = world_from_wrist.transform_point(&p);
        let stepwise = world_from_head.transform_point(&head_from_wrist.transform_point(&p));
        assert!((direct - stepwise).norm() < 1e-15);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]

        #[test]
        fn rot6d_decode_encode_is_identity(r in rot_strategy()) {
            let back = rotation_from_rot6d(&rot6d_from_rotation(&r)).unwrap();
            prop_assert!((back.matrix() - r.matrix()).abs().max() < 1e-12);
        }

        #[test]
        fn decode_of_arbitrary_6d_is_orthonormal(d in proptest::array::uniform6(-10.0f64..10.0)) {
            let a1 = Vector3::new(d[0], d[1], d[2]);
            let a2 = Vector3::new(d[3], d[4], d[5]);
            prop_assume!(a1.norm() > 1e-3 && a1.cross(&a2).norm() > 1e-3 * a2.norm().max(1e-3));
            let r = rotation_from_rot6d(&d).unwrap();
            let m = r.matrix();
            prop_assert!((m.transpose() * m - Matrix3::identity()).abs().max() < 1e-12);
            prop_assert!((m.determinant() - 1.0).abs() < 1e-12);
            // The first row keeps the direction of a1.
            prop_assert!((m.row(0).transpose() - a1.normalize()).norm() < 1e-12);
        }

        #[test]
        fn slerp_endpoints_unit_norm_and_constant_speed(a in rot_strategy(), b in rot_strategy(), t in 0.0f64..1.0) {
            let (qa, qb) = (quaternion_from_rotation(&a), quaternion_from_rotation(&b));
            prop_assert!(slerp(&qa, &qb, 0.0).angle_to(&qa) < 1e-7);
            prop_assert!(slerp(&qa, &qb, 1.0).angle_to(&qb) < 1e-7);
            let q = slerp(&qa, &qb, t);
            prop_assert!((q.into_inner().norm() - 1.0).abs() < 1e-12);
            let total = qa.angle_to(&qb);
            prop_assert!((qa.angle_to(&q) - t * total).abs() < 1e-6);
            prop_assert!((q.angle_to(&qb) - (1.0 - t) * total).abs() < 1e-6);
        }

        #[test]
        fn quaternion_round_trip(r in rot_strategy()) {
            let back = rotation_from_quaternion(&quaternion_from_rotation(&r));
            prop_assert!((back.matrix() - r.matrix()).abs().max() < 1e-12);
        }
    }
}
