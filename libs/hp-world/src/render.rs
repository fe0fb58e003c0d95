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

    /// The ray through pixel coordinates (u, v): what `Rays` computes row by row.
    #[cfg(test)]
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
        let u = (wrap01(x_m / TILE_M) * TILE as f64) as usize % TILE;
        let v = (wrap01(y_m / TILE_M) * TILE as f64) as usize % TILE;
        self.tile[v * TILE + u]
    }
}

/// `x.rem_euclid(1.0)`, bit for bit, without the software `fmod` it calls (a tenth of a
/// synthetic world's time): both are one rounding of the same real number, x − ⌊x⌋. ⌊x⌋
/// by truncation, not `f64::floor` (a libm call on baseline x86-64): exact for |x| < 2⁶³,
/// and the cloth is only looked up on the table (|x| < 2).
fn wrap01(x: f64) -> f64 {
    let t = x as i64 as f64;
    x - if t > x { t - 1.0 } else { t }
}

/// The table, its cloth and the wall as a camera sees them: what `scene` draws before the
/// object. A camera that does not move (the robot's head, the closed loop's eyes) draws
/// it once and `scene_over` copies it each frame.
pub struct Backdrop {
    /// The camera it was drawn for, the one `scene_over` draws the object with.
    cam: Camera,
    rays: Rays,
    rgb: Vec<u8>,
}

impl Backdrop {
    pub fn new(cam: &Camera, table: &Table, cloth: &Cloth) -> Backdrop {
        let rays = Rays::new(cam);
        let mut rgb = vec![0u8; cam.width * cam.height * 3];
        backdrop(&mut rgb, cam.width, 0, cam, &rays, table, cloth);
        Backdrop {
            cam: *cam,
            rays,
            rgb,
        }
    }

    pub fn camera(&self) -> &Camera {
        &self.cam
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
    let rays = Rays::new(cam);
    backdrop(img, stride, x0, cam, &rays, table, cloth);
    object(img, stride, x0, cam, &rays, look, object_m);
}

/// `scene` through the backdrop's camera, its table and wall drawn once: the same pixels,
/// the per-pixel ray casting of table and wall left out.
pub fn scene_over(
    img: &mut [u8],
    stride: usize,
    x0: usize,
    back: &Backdrop,
    look: &Look,
    object_m: &Vector3<f64>,
) {
    let row = back.cam.width * 3;
    for (v, src) in back.rgb.chunks_exact(row).enumerate() {
        let i = (v * stride + x0) * 3;
        img[i..i + row].copy_from_slice(src);
    }
    object(img, stride, x0, &back.cam, &back.rays, look, object_m);
}

/// Every pixel's ray, `cam.ray(u + ½, v + ½)` bit for bit (a unit test holds them equal on
/// every pixel): R·(x, y, 1) summed in nalgebra's order, (R₀·x + R₁·y) + R₂, with R₀·x per
/// column and R₁·y per row computed once instead of a matrix product per pixel.
struct Rays {
    /// R₀·x of each column.
    rx: Vec<[f64; 3]>,
    r1: [f64; 3],
    r2: [f64; 3],
    cy: f64,
    fy: f64,
}

impl Rays {
    fn new(cam: &Camera) -> Rays {
        let m = cam.rot.matrix();
        let col = |j: usize| [m[(0, j)], m[(1, j)], m[(2, j)]];
        let r0 = col(0);
        Rays {
            rx: (0..cam.width)
                .map(|u| {
                    let x = (u as f64 + 0.5 - cam.cx) / cam.fx;
                    r0.map(|m| m * x)
                })
                .collect(),
            r1: col(1),
            r2: col(2),
            cy: cam.cy,
            fy: cam.fy,
        }
    }

    /// R₁·y of row `v`.
    fn row(&self, v: usize) -> [f64; 3] {
        let y = (v as f64 + 0.5 - self.cy) / self.fy;
        self.r1.map(|m| m * y)
    }

    fn at(&self, ry: &[f64; 3], u: usize) -> [f64; 3] {
        let rx = &self.rx[u];
        [
            (rx[0] + ry[0]) + self.r2[0],
            (rx[1] + ry[1]) + self.r2[1],
            (rx[2] + ry[2]) + self.r2[2],
        ]
    }
}

/// Table (its cloth) and wall, each pixel's ray cast once.
fn backdrop(
    img: &mut [u8],
    stride: usize,
    x0: usize,
    cam: &Camera,
    rays: &Rays,
    table: &Table,
    cloth: &Cloth,
) {
    let dz_m = table.z_m - cam.pos_m.z;
    for v in 0..cam.height {
        let ry = rays.row(v);
        let g = (v as f64 / cam.height as f64 * 40.0) as u8;
        let wall = [170 - g / 2, 180 - g / 2, 190];
        let start = (v * stride + x0) * 3;
        let out = &mut img[start..start + cam.width * 3];
        for (u, px) in out.chunks_exact_mut(3).enumerate() {
            let d = rays.at(&ry, u);
            let c = if d[2] < -1e-9 {
                let t = dz_m / d[2];
                let (hx, hy) = (cam.pos_m.x + d[0] * t, cam.pos_m.y + d[1] * t);
                if (TABLE_X_M.0..=TABLE_X_M.1).contains(&hx)
                    && (TABLE_Y_M.0..=TABLE_Y_M.1).contains(&hy)
                {
                    cloth.at(hx, hy)
                } else {
                    [90, 90, 95]
                }
            } else {
                wall
            };
            px.copy_from_slice(&c);
        }
    }
}

/// Ray-cast the object inside its projected bounding box.
fn object(
    img: &mut [u8],
    stride: usize,
    x0: usize,
    cam: &Camera,
    rays: &Rays,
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
    let o = cam.pos_m - base;
    for v in v0..v1 {
        let ry = rays.row(v);
        for u in u0..u1 {
            let d = Vector3::from(rays.at(&ry, u));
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

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    /// The renderer before `backdrop`: one `cam.ray` and one `rem_euclid` per pixel.
    fn per_pixel(img: &mut [u8], cam: &Camera, table: &Table, tile: &Cloth) {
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
                        let iu = ((hit.x / TILE_M).rem_euclid(1.0) * TILE as f64) as usize % TILE;
                        let iv = ((hit.y / TILE_M).rem_euclid(1.0) * TILE as f64) as usize % TILE;
                        c = tile.tile[iv * TILE + iu];
                    } else {
                        c = [90, 90, 95];
                    }
                } else {
                    let g = (v as f64 / cam.height as f64 * 40.0) as u8;
                    c[0] -= g / 2;
                    c[1] -= g / 2;
                }
                let i = (v * cam.width + u) * 3;
                img[i..i + 3].copy_from_slice(&c);
            }
        }
    }

    fn cameras() -> Vec<Camera> {
        let head = Vector3::new(0.2, 0.0, 0.5);
        let mut cams = Vec::new();
        for (w, h) in [(640, 480), (320, 240), (97, 61)] {
            let still = Camera::looking(
                w,
                h,
                400.0 * w as f64 / 640.0,
                head,
                &Rotation3::identity(),
                HEAD_CAMERA_PITCH_RAD,
            );
            cams.push(still.offset(-EYE_OFFSET_M));
            cams.push(still.offset(EYE_OFFSET_M));
            // A swaying, turning human head.
            let turned = Rotation3::from_euler_angles(0.03, -0.11, 0.27);
            cams.push(Camera::looking(
                w,
                h,
                500.0,
                head + Vector3::new(-0.01, 0.02, 0.03),
                &turned,
                0.9,
            ));
        }
        cams
    }

    #[test]
    fn wrap01_is_rem_euclid_bit_for_bit() {
        let mut rng = crate::world::Rng::new(3);
        let mut xs = vec![
            0.0,
            -0.0,
            1.0,
            -1.0,
            -2.0,
            1e-300,
            -1e-300,
            -1e-17,
            0.5,
            -0.5,
            1e15 + 0.3,
            -1e15 - 0.3,
            f64::from_bits(1.0f64.to_bits() - 1),
            -f64::from_bits(1.0f64.to_bits() - 1),
        ];
        xs.extend((0..100_000).map(|_| rng.range(-4.0, 4.0)));
        xs.extend((0..10_000).map(|_| rng.range(-1e-6, 1e-6)));
        for x in xs {
            let (a, b) = (wrap01(x), x.rem_euclid(1.0));
            // -0.0 and 0.0 index the same texel.
            assert!(
                a == b && (a * 256.0) as usize == (b * 256.0) as usize,
                "{x}: {a} vs {b}"
            );
        }
    }

    #[test]
    fn rays_are_the_cameras_bit_for_bit() {
        for cam in cameras() {
            let rays = Rays::new(&cam);
            for v in 0..cam.height {
                let ry = rays.row(v);
                for u in 0..cam.width {
                    let want = cam.ray(u as f64 + 0.5, v as f64 + 0.5);
                    let got = rays.at(&ry, u);
                    assert!(
                        (0..3).all(|k| got[k].to_bits() == want[k].to_bits()),
                        "pixel ({u}, {v}) of {}x{}: {got:?} vs {want:?}",
                        cam.width,
                        cam.height
                    );
                }
            }
        }
    }

    #[test]
    fn the_backdrop_is_the_per_pixel_ray_cast_bit_for_bit() {
        let table = Table {
            z_m: 0.0,
            grid_center: Vector3::new(0.45, 0.0, 0.0),
            cell_m: 0.12,
        };
        let look = crate::world::look("cup");
        for name in ["wooden", "blue_check", "paper"] {
            let cloth = Cloth::new(name);
            for cam in cameras() {
                let mut want = vec![0u8; cam.width * cam.height * 3];
                per_pixel(&mut want, &cam, &table, &cloth);
                let mut got = vec![0u8; want.len()];
                backdrop(
                    &mut got,
                    cam.width,
                    0,
                    &cam,
                    &Rays::new(&cam),
                    &table,
                    &cloth,
                );
                assert!(got == want, "{name}, {}x{}", cam.width, cam.height);
                // The scene with its object, drawn through the backdrop or not: equal.
                let obj = Vector3::new(0.45, -0.05, 0.0);
                scene(&mut want, cam.width, 0, &cam, &table, &cloth, &look, &obj);
                let back = Backdrop::new(&cam, &table, &cloth);
                scene_over(&mut got, cam.width, 0, &back, &look, &obj);
                assert!(
                    got == want,
                    "scene_over, {name}, {}x{}",
                    cam.width,
                    cam.height
                );
            }
        }
    }
}
