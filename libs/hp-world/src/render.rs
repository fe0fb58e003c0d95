//! A simple but honest renderer: a pinhole camera sees the table (its tablecloth), the
//! wall behind it, the object (ray-cast cylinder or box, Lambert-shaded, with its colour
//! band) and the hands drawn as joints and bones where they project.

use nalgebra::{Rotation3, Vector3};

use crate::world::{Look, Rng, Shape, Table};

#[derive(Clone, Copy, Debug)]
pub struct Camera {
    pub width: usize,
    pub height: usize,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub pos_m: Vector3<f64>,
    /// World from camera (columns: right, down, forward).
    pub rot: Rotation3<f64>,
}

impl Camera {
    /// A camera at `pos_m` looking along the head's x axis, pitched down by `pitch` rad.
    pub fn looking(
        width: usize,
        height: usize,
        f: f64,
        pos_m: Vector3<f64>,
        head: &Rotation3<f64>,
        pitch: f64,
    ) -> Camera {
        let fwd = Vector3::new(pitch.cos(), 0.0, -pitch.sin());
        let right = Vector3::new(0.0, -1.0, 0.0);
        let down = fwd.cross(&right);
        let base =
            Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[right, down, fwd]));
        Camera {
            width,
            height,
            fx: f,
            fy: f,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            pos_m,
            rot: head * base,
        }
    }

    pub fn offset(&self, along_right_m: f64) -> Camera {
        let mut c = *self;
        c.pos_m += self.rot * Vector3::new(along_right_m, 0.0, 0.0);
        c
    }

    /// Pixel coordinates and depth of a world point (None behind the camera).
    pub fn project(&self, p: &Vector3<f64>) -> Option<(f64, f64, f64)> {
        let c = self.rot.inverse() * (p - self.pos_m);
        (c.z > 0.02).then(|| {
            (
                self.fx * c.x / c.z + self.cx,
                self.fy * c.y / c.z + self.cy,
                c.z,
            )
        })
    }

    fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        self.rot * Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }
}

/// A tablecloth: a 256×256 tile covering 0.5 m.
pub struct Cloth {
    tile: Vec<[u8; 3]>,
}

const TILE: usize = 256;
const TILE_M: f64 = 0.5;

impl Cloth {
    pub fn new(name: &str) -> Cloth {
        let mut rng = Rng::new(
            name.bytes()
                .fold(7u64, |a, b| a.wrapping_mul(31).wrapping_add(b as u64)),
        );
        let mut tile = vec![[0u8; 3]; TILE * TILE];
        for y in 0..TILE {
            for x in 0..TILE {
                let n = rng.range(-0.4, 0.4);
                let c: [f64; 3] = match name {
                    "paper" => [235.0 + 8.0 * n, 232.0 + 8.0 * n, 220.0 + 8.0 * n],
                    "wooden" => {
                        let g = ((y as f64 * 0.21 + (x as f64 * 0.05).sin() * 3.0).sin() * 0.5
                            + 0.5)
                            * 40.0;
                        [
                            140.0 + g + 6.0 * n,
                            90.0 + g * 0.6 + 5.0 * n,
                            45.0 + g * 0.3 + 4.0 * n,
                        ]
                    }
                    "red" => {
                        let weave = if (x + y) % 4 < 2 { 12.0 } else { -12.0 };
                        [190.0 + weave + 8.0 * n, 30.0 + 6.0 * n, 35.0 + 6.0 * n]
                    }
                    "green" => {
                        let weave = if (x / 2 + y / 2) % 2 == 0 {
                            10.0
                        } else {
                            -10.0
                        };
                        [40.0 + 6.0 * n, 140.0 + weave + 8.0 * n, 60.0 + 6.0 * n]
                    }
                    "blue_check" => {
                        let on = ((x / 32) + (y / 32)) % 2 == 0;
                        if on {
                            [40.0 + 5.0 * n, 70.0 + 5.0 * n, 170.0 + 8.0 * n]
                        } else {
                            [225.0 + 5.0 * n, 228.0 + 5.0 * n, 235.0 + 5.0 * n]
                        }
                    }
                    _ => {
                        let v = ((x as f64 * 0.07 + y as f64 * 0.05).sin()
                            + (x as f64 * 0.013 - y as f64 * 0.031).sin())
                            * 20.0;
                        [
                            200.0 + v + 5.0 * n,
                            200.0 + v + 5.0 * n,
                            205.0 + v + 5.0 * n,
                        ]
                    }
                };
                tile[y * TILE + x] = c.map(|v| v.clamp(0.0, 255.0) as u8);
            }
        }
        Cloth { tile }
    }

    fn at(&self, x_m: f64, y_m: f64) -> [u8; 3] {
        let u = ((x_m / TILE_M).rem_euclid(1.0) * TILE as f64) as usize % TILE;
        let v = ((y_m / TILE_M).rem_euclid(1.0) * TILE as f64) as usize % TILE;
        self.tile[v * TILE + u]
    }
}

/// How far the head cameras look down (rad below horizontal): the table's cells lie
/// 74–95° below the head (`kit`'s table is where the arms reach, nearly under the head),
/// so a 60° field of view centred 77° down sees them all.
pub const HEAD_CAMERA_PITCH_RAD: f64 = 1.35;
/// The stereo head camera's eyes: the left at −this, the right at +this along the
/// camera's x (human captures, robot episodes and the closed loop alike).
pub const EYE_OFFSET_M: f64 = 0.06;

/// The table top's extent in the task frame.
pub const TABLE_X_M: (f64, f64) = (0.05, 0.95);
pub const TABLE_Y_M: (f64, f64) = (-0.7, 0.7);

/// Render table, wall and object into `img` (RGB, row-major, `cam.width` wide at column
/// offset `x0` of a row `stride` pixels wide: side by side frames render each eye in place).
#[allow(clippy::too_many_arguments)]
pub fn scene(
    img: &mut [u8],
    stride: usize,
    x0: usize,
    cam: &Camera,
    table: &Table,
    cloth: &Cloth,
    look: &Look,
    object_m: &Vector3<f64>,
) {
    for v in 0..cam.height {
        for u in 0..cam.width {
            let d = cam.ray(u as f64 + 0.5, v as f64 + 0.5);
            let mut c = [170u8, 180, 190];
            if d.z < -1e-9 {
                let t = (table.z_m - cam.pos_m.z) / d.z;
                let hit = cam.pos_m + d * t;
                if hit.x >= TABLE_X_M.0
                    && hit.x <= TABLE_X_M.1
                    && hit.y >= TABLE_Y_M.0
                    && hit.y <= TABLE_Y_M.1
                {
                    c = cloth.at(hit.x, hit.y);
                } else {
                    c = [90, 90, 95];
                }
            } else {
                let g = (v as f64 / cam.height as f64 * 40.0) as u8;
                c[0] -= g / 2;
                c[1] -= g / 2;
            }
            let i = (v * stride + x0 + u) * 3;
            img[i..i + 3].copy_from_slice(&c);
        }
    }
    object(img, stride, x0, cam, look, object_m);
}

/// Ray-cast the object inside its projected bounding box.
fn object(
    img: &mut [u8],
    stride: usize,
    x0: usize,
    cam: &Camera,
    look: &Look,
    base: &Vector3<f64>,
) {
    let (rx, ry) = match look.shape {
        Shape::Cylinder { radius_m } => (radius_m, radius_m),
        Shape::Box { half_x_m, half_y_m } => (half_x_m, half_y_m),
    };
    let mut bb = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
    for dx in [-rx, rx] {
        for dy in [-ry, ry] {
            for dz in [0.0, look.height_m] {
                if let Some((u, v, _)) = cam.project(&(base + Vector3::new(dx, dy, dz))) {
                    bb = (bb.0.min(u), bb.1.min(v), bb.2.max(u), bb.3.max(v));
                }
            }
        }
    }
    if bb.0 > bb.2 {
        return;
    }
    let light = Vector3::new(-0.4, 0.5, 0.8).normalize();
    let u0 = bb.0.floor().max(0.0) as usize;
    let u1 = (bb.2.ceil() as usize).min(cam.width);
    let v0 = bb.1.floor().max(0.0) as usize;
    let v1 = (bb.3.ceil() as usize).min(cam.height);
    for v in v0..v1 {
        for u in u0..u1 {
            let d = cam.ray(u as f64 + 0.5, v as f64 + 0.5);
            let o = cam.pos_m - base;
            let hit = match look.shape {
                Shape::Cylinder { radius_m } => {
                    // Side: |(o + t d)_xy| = r; top: z = h.
                    let a = d.x * d.x + d.y * d.y;
                    let b = 2.0 * (o.x * d.x + o.y * d.y);
                    let c = o.x * o.x + o.y * o.y - radius_m * radius_m;
                    let disc = b * b - 4.0 * a * c;
                    let mut best: Option<(f64, Vector3<f64>)> = None;
                    if disc >= 0.0 && a > 1e-12 {
                        let t = (-b - disc.sqrt()) / (2.0 * a);
                        let z = o.z + t * d.z;
                        if t > 0.0 && (0.0..=look.height_m).contains(&z) {
                            let p = o + d * t;
                            best = Some((z, Vector3::new(p.x, p.y, 0.0).normalize()));
                        }
                    }
                    if d.z.abs() > 1e-12 {
                        let t = (look.height_m - o.z) / d.z;
                        let p = o + d * t;
                        if t > 0.0 && p.x * p.x + p.y * p.y <= radius_m * radius_m {
                            let side_t = best.map(|_| f64::MAX);
                            if side_t.is_none() || o.z > look.height_m {
                                best = Some((look.height_m, Vector3::z()));
                            }
                        }
                    }
                    best
                }
                Shape::Box { half_x_m, half_y_m } => {
                    let lo = Vector3::new(-half_x_m, -half_y_m, 0.0);
                    let hi = Vector3::new(half_x_m, half_y_m, look.height_m);
                    let (mut tmin, mut tmax, mut axis) = (0.0f64, f64::MAX, 0usize);
                    let mut ok = true;
                    for k in 0..3 {
                        if d[k].abs() < 1e-12 {
                            if o[k] < lo[k] || o[k] > hi[k] {
                                ok = false;
                            }
                            continue;
                        }
                        let (mut t1, mut t2) = ((lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]);
                        if t1 > t2 {
                            std::mem::swap(&mut t1, &mut t2);
                        }
                        if t1 > tmin {
                            tmin = t1;
                            axis = k;
                        }
                        tmax = tmax.min(t2);
                    }
                    if ok && tmin <= tmax && tmin > 0.0 {
                        let mut n = Vector3::zeros();
                        n[axis] = -d[axis].signum();
                        Some((o.z + tmin * d.z, n))
                    } else {
                        None
                    }
                }
            };
            if let Some((z, n)) = hit {
                let frac = z / look.height_m;
                let col = if frac >= look.band_at.0 && frac <= look.band_at.1 {
                    look.band
                } else {
                    look.body
                };
                let shade = 0.45 + 0.55 * n.dot(&light).max(0.0);
                let i = (v * stride + x0 + u) * 3;
                for k in 0..3 {
                    img[i + k] = (col[k] * shade * 255.0).clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
}

/// Draw a hand (or robot hand/arm): disks at the joints, lines along the bones.
#[allow(clippy::too_many_arguments)]
pub fn skeleton(
    img: &mut [u8],
    stride: usize,
    x0: usize,
    cam: &Camera,
    points: &[Vector3<f64>],
    bones: &[(usize, usize)],
    radius_m: f64,
    color: [u8; 3],
) {
    let proj: Vec<Option<(f64, f64, f64)>> = points.iter().map(|p| cam.project(p)).collect();
    for &(a, b) in bones {
        if let (Some(pa), Some(pb)) = (proj[a], proj[b]) {
            let steps = ((pa.0 - pb.0).abs().max((pa.1 - pb.1).abs()) as usize).clamp(1, 2000);
            for s in 0..=steps {
                let t = s as f64 / steps as f64;
                let (u, v, z) = (
                    pa.0 + (pb.0 - pa.0) * t,
                    pa.1 + (pb.1 - pa.1) * t,
                    pa.2 + (pb.2 - pa.2) * t,
                );
                disk(
                    img,
                    stride,
                    x0,
                    cam,
                    u,
                    v,
                    radius_m * 0.6 * cam.fx / z,
                    color,
                );
            }
        }
    }
    for p in proj.iter().flatten() {
        let dark = color.map(|c| (c as f64 * 0.7) as u8);
        disk(
            img,
            stride,
            x0,
            cam,
            p.0,
            p.1,
            radius_m * cam.fx / p.2,
            dark,
        );
    }
}

#[allow(clippy::too_many_arguments)]
fn disk(
    img: &mut [u8],
    stride: usize,
    x0: usize,
    cam: &Camera,
    u: f64,
    v: f64,
    r: f64,
    color: [u8; 3],
) {
    let r = r.clamp(0.5, 200.0);
    let (ua, ub) = (
        (u - r).floor().max(0.0) as usize,
        ((u + r).ceil() as usize).min(cam.width),
    );
    let (va, vb) = (
        (v - r).floor().max(0.0) as usize,
        ((v + r).ceil() as usize).min(cam.height),
    );
    for y in va..vb {
        for x in ua..ub {
            let (dx, dy) = (x as f64 + 0.5 - u, y as f64 + 0.5 - v);
            if dx * dx + dy * dy <= r * r {
                let i = (y * stride + x0 + x) * 3;
                img[i..i + 3].copy_from_slice(&color);
            }
        }
    }
}
