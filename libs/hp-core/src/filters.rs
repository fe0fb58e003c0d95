//! The authors' teleoperation input filters (`hat-reference.md` §5.1, OpenTeleVision's
//! `RobotController.update`), from their equations:
//!
//! - [`LowPass`] (`LPFilter(α)`, fingertips 0.5, and the joint output low-pass
//!   `q = interp(q_prev, q, 0.5)`): `y₀ = x₀`, `y ← y + α(x − y)`.
//! - [`Se3LowPass`] (`LPSE3Filter(α)`, head 0.9): `y₀ = X₀`, `y ← y·exp(α·log(y⁻¹X))`, the
//!   interpolation on SE(3) (a screw motion, pinocchio's `SE3.Interpolate`).
//! - [`ConstrainedSe3LowPass`] (`LPConstrainedSE3Filter(α)`, wrists 0.5, dt = 1/60 s,
//!   per-axis speed ≤ 100 and acceleration ≤ 1000 in the 6-D twist): the interpolated pose
//!   `I = y·exp(α·log(y⁻¹X))` gives the twist `v* = log(I⁻¹·y)/dt`; `a = clip((v* − v)/dt,
//!   ±a_max)`, `v ← clip(v + a·dt, ±v_max)`, `y ← y·exp(v·dt)⁻¹`. Unclipped, `y ← I`.
//!
//! Twists are pinocchio's `Motion` order: linear first, then angular.

use nalgebra::{Matrix3, Rotation3, Vector3, Vector6};

use crate::geometry::Pose;

/// `[w]×`.
fn hat(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w[2], w[1], w[2], 0.0, -w[0], -w[1], w[0], 0.0)
}

/// SE(3) exponential of a twist (linear, angular).
pub fn exp6<A, B>(nu: &Vector6<f64>) -> Pose<A, B> {
    let v = Vector3::new(nu[0], nu[1], nu[2]);
    let w = Vector3::new(nu[3], nu[4], nu[5]);
    let th = w.norm();
    let r = Rotation3::from_scaled_axis(w);
    let k = hat(&w);
    let (b, c) = if th < 1e-6 {
        // Taylor: (1 − cos θ)/θ², (θ − sin θ)/θ³.
        (0.5 - th * th / 24.0, 1.0 / 6.0 - th * th / 120.0)
    } else {
        (
            (1.0 - th.cos()) / (th * th),
            (th - th.sin()) / (th * th * th),
        )
    };
    let vm = Matrix3::identity() + k * b + k * k * c;
    Pose::new(r, vm * v)
}

/// SO(3) logarithm, accurate near 0 (nalgebra's `scaled_axis` drops angles below its ε).
fn log3(r: &Rotation3<f64>) -> Vector3<f64> {
    let m = r.matrix();
    // sin θ · axis, and cos θ.
    let s = Vector3::new(
        m[(2, 1)] - m[(1, 2)],
        m[(0, 2)] - m[(2, 0)],
        m[(1, 0)] - m[(0, 1)],
    ) * 0.5;
    let c = ((m.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    let th = s.norm().atan2(c);
    if th < 1e-4 {
        s * (1.0 + th * th / 6.0)
    } else if th > std::f64::consts::PI - 1e-4 {
        r.scaled_axis()
    } else {
        s * (th / th.sin())
    }
}

/// SE(3) logarithm (linear, angular); the rotation angle in [0, π].
pub fn log6<A, B>(m: &Pose<A, B>) -> Vector6<f64> {
    let w = log3(&m.rotation);
    let th = w.norm();
    let k = hat(&w);
    let d = if th < 1e-6 {
        1.0 / 12.0 + th * th / 720.0
    } else {
        (1.0 - th * th.sin() / (2.0 * (1.0 - th.cos()))) / (th * th)
    };
    let vinv = Matrix3::identity() - k * 0.5 + k * k * d;
    let v = vinv * m.translation_m;
    Vector6::new(v[0], v[1], v[2], w[0], w[1], w[2])
}

/// `a·exp(t·log(a⁻¹·b))`.
pub fn interpolate_se3<A, B>(a: &Pose<A, B>, b: &Pose<A, B>, t: f64) -> Pose<A, B> {
    let rel: Pose<B, B> = (a.inverse() * *b).relabel();
    *a * exp6::<B, B>(&(log6(&rel) * t))
}

/// `LPFilter(α)` over vectors.
#[derive(Clone, Debug)]
pub struct LowPass {
    pub alpha: f64,
    y: Option<Vec<f64>>,
}

impl LowPass {
    pub fn new(alpha: f64) -> LowPass {
        LowPass { alpha, y: None }
    }

    pub fn next(&mut self, x: &[f64]) -> Vec<f64> {
        let y = match self.y.take() {
            Some(y) if y.len() == x.len() => y
                .iter()
                .zip(x)
                .map(|(y, x)| y + self.alpha * (x - y))
                .collect(),
            _ => x.to_vec(),
        };
        self.y = Some(y.clone());
        y
    }
}

/// `LPSE3Filter(α)`.
#[derive(Clone, Debug)]
pub struct Se3LowPass<A, B> {
    pub alpha: f64,
    y: Option<Pose<A, B>>,
}

impl<A, B> Se3LowPass<A, B> {
    pub fn new(alpha: f64) -> Self {
        Se3LowPass { alpha, y: None }
    }

    pub fn next(&mut self, x: &Pose<A, B>) -> Pose<A, B> {
        let y = match &self.y {
            Some(y) => interpolate_se3(y, x, self.alpha),
            None => *x,
        };
        self.y = Some(y);
        y
    }
}

/// `LPConstrainedSE3Filter(α, dt)`.
#[derive(Clone, Debug)]
pub struct ConstrainedSe3LowPass<A, B> {
    pub alpha: f64,
    pub dt: f64,
    pub max_vel: f64,
    pub max_acc: f64,
    state: Option<(Pose<A, B>, Vector6<f64>)>,
}

impl<A, B> ConstrainedSe3LowPass<A, B> {
    /// The authors' wrist filter: dt = 1/60 s, |v| ≤ 1e2, |a| ≤ 1e3 per twist axis.
    pub fn new(alpha: f64) -> Self {
        ConstrainedSe3LowPass {
            alpha,
            dt: 1.0 / 60.0,
            max_vel: 1e2,
            max_acc: 1e3,
            state: None,
        }
    }

    pub fn next(&mut self, x: &Pose<A, B>) -> Pose<A, B> {
        let Some((prev, vel)) = &self.state else {
            self.state = Some((*x, Vector6::zeros()));
            return *x;
        };
        let ip = interpolate_se3(prev, x, self.alpha);
        let rel: Pose<B, B> = (ip.inverse() * *prev).relabel();
        let ip_vel = log6(&rel) / self.dt;
        let acc = ((ip_vel - vel) / self.dt).map(|a| a.clamp(-self.max_acc, self.max_acc));
        let v = (vel + acc * self.dt).map(|v| v.clamp(-self.max_vel, self.max_vel));
        let step: Pose<B, B> = exp6(&(v * self.dt));
        let pos = *prev * step.inverse();
        self.state = Some((pos, v));
        pos
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::frame;

    type P = Pose<frame::World, frame::World>;

    #[test]
    fn exp_and_log_invert_each_other() {
        for nu in [
            Vector6::new(0.1, -0.2, 0.3, 0.4, -0.5, 0.6),
            Vector6::new(1.0, 2.0, 3.0, 1e-9, 0.0, -1e-9),
            Vector6::new(0.0, 0.0, 0.0, 3.0, 0.0, 0.0),
        ] {
            let m: P = exp6(&nu);
            let back = log6(&m);
            assert!((back - nu).norm() < 1e-9, "{nu:?} -> {back:?}");
        }
        // Unclipped, the constrained filter is the plain SE(3) low-pass.
        let a: P = exp6(&Vector6::new(0.1, 0.0, 0.2, 0.0, 0.3, 0.0));
        let b: P = exp6(&Vector6::new(0.2, -0.1, 0.0, 0.2, 0.0, 0.1));
        let (mut f, mut g) = (ConstrainedSe3LowPass::new(0.5), Se3LowPass::new(0.5));
        f.next(&a);
        g.next(&a);
        let (x, y) = (f.next(&b), g.next(&b));
        assert!((x.translation_m - y.translation_m).norm() < 1e-12);
        assert!(crate::geometry::angle_between(&x.rotation, &y.rotation) < 1e-12);
    }
}
