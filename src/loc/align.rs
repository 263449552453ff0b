//! Photometric refinement: the query aligned to the render by every textured pixel, not only
//! the keypoints.
//!
//! PnP on matched keypoints leaves each frame a few centimetres to a decimetre off: a few
//! hundred keypoints, each placed to a pixel or so on a render that the map blurs. The
//! render at that pose also gives a depth for every pixel, so each textured pixel of the
//! render can be carried into the query through a candidate motion and compared with what
//! the query shows there. Gauss-Newton (damped, as Levenberg-Marquardt) on that photometric
//! error, over an image pyramid so that the coarse levels widen the basin, finds the small
//! motion from the render's camera to the query's. This is direct image alignment as
//! keyframe trackers do it (LSD-SLAM, DSO), with the map's render as the keyframe.
//!
//! The residual of a render pixel `u` with camera-frame point `X` (its rendered depth) is
//! `Q(pi(T X)) - (a R(u) + b)`: `Q` the query's luma, `R` the render's, `T` the motion, and
//! `a`, `b` an affine brightness change (the map's colours against the camera's exposure),
//! solved for beside the pose. A Huber weight keeps cars and other things the map lacks
//! from pulling the pose.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3, Vector6};

use crate::geom::{PinholeCamera, Se3};

type Mat8 = SMatrix<f64, 8, 8>;
type Vec8 = SVector<f64, 8>;

#[derive(Debug, Clone)]
pub struct AlignConfig {
    /// Renders at the refined pose, each followed by an alignment (0: off, the default of
    /// `gsreloc localize`; the tracker aligns once, and leaves out the road where it knows
    /// the camera's height over it: `TrackConfig::align_max_drop_m`).
    pub renders: u32,
    /// Pyramid levels, each half the size of the one before.
    pub levels: u32,
    /// Damped Gauss-Newton steps per level.
    pub iterations: u32,
    /// A render pixel takes part when its gradient (per pixel, in the compared values: see
    /// `local_radius`) is at least this: flat pixels say nothing about the motion.
    pub min_gradient: f32,
    /// Residuals beyond this are down-weighted (Huber)...
    pub huber: f32,
    /// ...and beyond this many times `huber` they are dropped: a shadow that the other
    /// hour's sun cast elsewhere is not a misplaced edge to be pulled onto (0: keep all).
    pub reject: f32,
    /// Both images are normalised to zero mean and unit spread within a window of this
    /// radius (pixels at the finest level; 0: raw luma) before they are compared, so that a
    /// change of light across a surface (another hour, another sun) does not read as motion.
    pub local_radius: u32,
    /// The weight, per pixel, of the gain's distance from 1. Without it the solver can
    /// drive the gain towards 0 and slide the render's texture onto flat parts of the
    /// query, which lowers the error without aligning anything.
    pub gain_prior: f64,
    /// At most this many pixels per level (evenly thinned); fewer than `min_pixels` at the
    /// finest level is a failure.
    pub max_pixels: usize,
    pub min_pixels: usize,
    /// An alignment that moves the camera farther than this (metres, degrees) from the
    /// pose it started at is not trusted.
    pub max_shift: f64,
    pub max_turn_deg: f64,
    /// Render pixels whose point lies more than this below the camera (metres, along the
    /// world's z, up) are left out (0: keep all). On a street the road near the camera
    /// carries the shadows of the facades: cast by another sun they lie elsewhere, and
    /// their long edges along the road would pull the camera sideways.
    pub max_drop_m: f64,
}

impl Default for AlignConfig {
    fn default() -> Self {
        AlignConfig {
            renders: 0,
            levels: 3,
            iterations: 12,
            min_gradient: 0.1,
            huber: 0.5,
            reject: 3.0,
            gain_prior: 1.0,
            local_radius: 4,
            max_pixels: 40_000,
            min_pixels: 500,
            max_shift: 0.5,
            max_turn_deg: 2.0,
            max_drop_m: 0.0,
        }
    }
}

/// A render (the keyframe): its camera, luma and per-pixel depth along the optical axis, 0
/// where the depth is not to be trusted (low alpha, depth edges).
pub struct Reference<'a> {
    pub cam: PinholeCamera,
    pub luma: &'a [f32],
    pub depth: &'a [f32],
}

/// What an alignment found.
#[derive(Debug, Clone, Copy)]
pub struct Alignment {
    /// The motion from the render's camera to the query's (points in the render's camera
    /// frame into the query's).
    pub motion: Se3,
    /// The brightness change: the query's luma is about `gain * render + offset`.
    pub gain: f64,
    pub offset: f64,
    /// Pixels used at the finest level.
    pub pixels: usize,
    /// Mean Huber cost at the finest level, at the start and at the end.
    pub cost_before: f64,
    pub cost_after: f64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AlignError {
    #[error("the query, render luma and depth have {query}, {luma} and {depth} pixels; the render is {width}x{height}")]
    Size {
        query: usize,
        luma: usize,
        depth: usize,
        width: u32,
        height: u32,
    },
    #[error("{pixels} render pixels have both texture and depth, fewer than the {needed} needed")]
    TooFewPixels { pixels: usize, needed: usize },
}

/// One level of the pyramid: the render's pixels that take part and the query's luma with
/// its gradients.
struct Level {
    cam: PinholeCamera,
    /// Camera-frame point and render luma of each pixel that takes part.
    points: Vec<(Vector3<f64>, f64)>,
    query: Image,
    gx: Vec<f32>,
    gy: Vec<f32>,
}

/// A plain luma image.
#[derive(Clone)]
struct Image {
    width: u32,
    height: u32,
    data: Vec<f32>,
}

impl Image {
    fn at(&self, x: u32, y: u32) -> f32 {
        self.data[(y * self.width + x) as usize]
    }

    /// Half size by 2x2 means.
    fn half(&self) -> Image {
        let (w, h) = (self.width / 2, self.height / 2);
        let mut data = Vec::with_capacity((w * h) as usize);
        for y in 0..h {
            for x in 0..w {
                let s = self.at(2 * x, 2 * y)
                    + self.at(2 * x + 1, 2 * y)
                    + self.at(2 * x, 2 * y + 1)
                    + self.at(2 * x + 1, 2 * y + 1);
                data.push(s / 4.0);
            }
        }
        Image {
            width: w,
            height: h,
            data,
        }
    }

    /// Each pixel less the mean of the window of `radius` around it, over the window's
    /// spread (`ncc::locally_normalised`).
    fn locally_normalised(&self, radius: u32) -> Image {
        Image {
            width: self.width,
            height: self.height,
            data: super::ncc::locally_normalised(
                &self.data,
                self.width as usize,
                self.height as usize,
                radius as usize,
            ),
        }
    }

    /// Central differences, 0 on the border.
    fn gradients(&self) -> (Vec<f32>, Vec<f32>) {
        let n = (self.width * self.height) as usize;
        let (mut gx, mut gy) = (vec![0.0; n], vec![0.0; n]);
        for y in 1..self.height.saturating_sub(1) {
            for x in 1..self.width.saturating_sub(1) {
                let k = (y * self.width + x) as usize;
                gx[k] = 0.5 * (self.at(x + 1, y) - self.at(x - 1, y));
                gy[k] = 0.5 * (self.at(x, y + 1) - self.at(x, y - 1));
            }
        }
        (gx, gy)
    }

    /// Bilinear samples of three planes of this image's size (its luma and gradients) at
    /// `(x, y)` in pixel-edge coordinates (pixel centres at +0.5), the weights found once;
    /// `None` off the image.
    fn sample3(&self, planes: [&[f32]; 3], x: f64, y: f64) -> Option<[f64; 3]> {
        let (sx, sy) = (x - 0.5, y - 0.5);
        if sx < 0.0 || sy < 0.0 {
            return None;
        }
        let (x0, y0) = (sx.floor() as u32, sy.floor() as u32);
        if x0 + 1 >= self.width || y0 + 1 >= self.height {
            return None;
        }
        let (fx, fy) = (sx - x0 as f64, sy - y0 as f64);
        let k = (y0 * self.width + x0) as usize;
        let w = self.width as usize;
        Some(planes.map(|data| {
            let v = |i: usize| data[i] as f64;
            (1.0 - fy) * ((1.0 - fx) * v(k) + fx * v(k + 1))
                + fy * ((1.0 - fx) * v(k + w) + fx * v(k + w + 1))
        }))
    }
}

/// Half size of a depth map: the mean of four valid depths that agree within `max_jump`
/// (relative), else 0.
fn half_depth(depth: &Image, max_jump: f32) -> Image {
    let (w, h) = (depth.width / 2, depth.height / 2);
    let mut data = Vec::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            let d = [
                depth.at(2 * x, 2 * y),
                depth.at(2 * x + 1, 2 * y),
                depth.at(2 * x, 2 * y + 1),
                depth.at(2 * x + 1, 2 * y + 1),
            ];
            let lo = d.iter().copied().fold(f32::INFINITY, f32::min);
            let hi = d.iter().copied().fold(0.0, f32::max);
            data.push(if lo > 0.0 && hi - lo <= max_jump * lo {
                d.iter().sum::<f32>() / 4.0
            } else {
                0.0
            });
        }
    }
    Image {
        width: w,
        height: h,
        data,
    }
}

/// The residual of one render pixel (point `x` in the render's camera, render luma `r`)
/// under the motion `t` and brightness `(a, b)`, and its Jacobian in the step
/// `[v; w; da; db]` with the motion's update `exp([v; w]) * t`. `None` when the point
/// leaves the query.
fn residual(
    level: &Level,
    t: &Se3,
    x: &Vector3<f64>,
    r: f64,
    a: f64,
    b: f64,
) -> Option<(f64, Vec8)> {
    let (level_cam, query) = (&level.cam, &level.query);
    let p = t.transform_point(x);
    if p.z < 0.1 {
        return None;
    }
    let u = level_cam.fx * p.x / p.z + level_cam.cx;
    let v = level_cam.fy * p.y / p.z + level_cam.cy;
    let [q, qx, qy] = query.sample3([&query.data, &level.gx, &level.gy], u, v)?;
    // d(pixel)/d(point) times the image gradient, then the point's motion under the step.
    let gu = qx * level_cam.fx / p.z;
    let gv = qy * level_cam.fy / p.z;
    let jv = Vector3::new(gu, gv, -(gu * p.x + gv * p.y) / p.z);
    let jw = p.cross(&jv);
    let j = Vec8::from_column_slice(&[jv.x, jv.y, jv.z, jw.x, jw.y, jw.z, -r, -1.0]);
    Some((q - (a * r + b), j))
}

/// The normal equations of one level at `(t, a, b)`: Huber-weighted `J^T J`, `J^T r`, the
/// mean cost and the pixels that landed on the query. The pixels are summed in
/// [`SUM_CHUNKS`] runs, spread over the cores (the alignment is a large part of a tracked
/// frame's live path, which runs nothing else meanwhile); the runs' sums are added in their
/// order, so the result does not depend on how many cores there are.
fn normal_equations(
    level: &Level,
    t: &Se3,
    a: f64,
    b: f64,
    cfg: &AlignConfig,
) -> (Mat8, Vec8, f64, usize) {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    let threads = if level.points.len() < PARALLEL_FROM {
        1
    } else {
        // Asked once: the answer reads the affinity mask and the cgroup's quota.
        *CORES.get_or_init(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
    };
    normal_equations_on(level, t, a, b, cfg, threads)
}

/// [`normal_equations`] on `threads` threads, the calling one among them.
fn normal_equations_on(
    level: &Level,
    t: &Se3,
    a: f64,
    b: f64,
    cfg: &AlignConfig,
    threads: usize,
) -> (Mat8, Vec8, f64, usize) {
    let runs = level.points.len().div_ceil(SUM_CHUNKS).max(1);
    let chunks: Vec<_> = level.points.chunks(runs).collect();
    let sum = |chunk: &[(Vector3<f64>, f64)]| partial_normal_equations(level, chunk, t, a, b, cfg);
    let partials: Vec<Partial> = if threads <= 1 {
        chunks.iter().map(|c| sum(c)).collect()
    } else {
        let per_thread = chunks.len().div_ceil(threads);
        std::thread::scope(|scope| {
            let mut groups = chunks.chunks(per_thread);
            let first = groups.next().unwrap_or_default();
            let others: Vec<_> = groups
                .map(|group| scope.spawn(move || group.iter().map(|c| sum(c)).collect::<Vec<_>>()))
                .collect();
            let mut partials: Vec<Partial> = first.iter().map(|c| sum(c)).collect();
            for h in others {
                partials.extend(h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)));
            }
            partials
        })
    };
    let (mut h, mut g, mut cost, mut n) = (Mat8::zeros(), Vec8::zeros(), 0.0, 0usize);
    for p in &partials {
        h += p.h;
        g += p.g;
        cost += p.cost;
        n += p.n;
    }
    for r in 0..8 {
        for c in 0..r {
            h[(c, r)] = h[(r, c)];
        }
    }
    let prior = cfg.gain_prior * n as f64;
    h[(6, 6)] += prior;
    g[6] += prior * (a - 1.0);
    cost += 0.5 * prior * (a - 1.0).powi(2);
    (h, g, cost / n.max(1) as f64, n)
}

/// The pixels of a level are summed in this many runs, whatever the cores.
const SUM_CHUNKS: usize = 8;
/// Levels of fewer pixels are summed on the calling thread. A scoped thread's start and join
/// took 52-57 us on the 2-core machine, what summing about 1,000 pixels takes; this keeps a
/// margin of four for a slower start, and leaves the coarsest level (2,000-2,600 pixels on
/// the revisit drive) to one thread.
const PARALLEL_FROM: usize = 4096;

/// One run's sums: `J^T J`'s lower triangle, `J^T r`, the cost and the pixels.
struct Partial {
    h: Mat8,
    g: Vec8,
    cost: f64,
    n: usize,
}

fn partial_normal_equations(
    level: &Level,
    points: &[(Vector3<f64>, f64)],
    t: &Se3,
    a: f64,
    b: f64,
    cfg: &AlignConfig,
) -> Partial {
    let huber = cfg.huber as f64;
    let (mut h, mut g, mut cost, mut n) = (Mat8::zeros(), Vec8::zeros(), 0.0, 0usize);
    for (x, r) in points {
        let Some((res, j)) = residual(level, t, x, *r, a, b) else {
            continue;
        };
        let e = res.abs();
        let limit = cfg.reject as f64 * huber;
        let (w, c) = if limit > 0.0 && e > limit {
            (0.0, huber * (limit - 0.5 * huber))
        } else if e <= huber {
            (1.0, 0.5 * e * e)
        } else {
            (huber / e, huber * (e - 0.5 * huber))
        };
        // J^T J's lower triangle only (it is symmetric, and the Cholesky factorisation
        // reads no other): 36 products a pixel, not 64, each as `w * j * j^T` forms it.
        for r in 0..8 {
            let wr = w * j[r];
            for c in 0..=r {
                h[(r, c)] += wr * j[c];
            }
        }
        g += w * res * j;
        cost += c;
        n += 1;
    }
    Partial { h, g, cost, n }
}

fn build_level(
    cam: PinholeCamera,
    render: &Image,
    depth: &Image,
    query: Image,
    cfg: &AlignConfig,
) -> Level {
    let (rx, ry) = render.gradients();
    let mut points = Vec::new();
    for y in 1..render.height.saturating_sub(1) {
        for x in 1..render.width.saturating_sub(1) {
            let k = (y * render.width + x) as usize;
            let z = depth.data[k];
            if z <= 0.0 || rx[k].hypot(ry[k]) < cfg.min_gradient {
                continue;
            }
            let uv = PinholeCamera::pixel_centre(x, y);
            points.push((cam.unproject(&uv, z as f64), render.data[k] as f64));
        }
    }
    if points.len() > cfg.max_pixels && cfg.max_pixels > 0 {
        let stride = points.len().div_ceil(cfg.max_pixels);
        points = points.into_iter().step_by(stride).collect();
    }
    let (gx, gy) = query.gradients();
    Level {
        cam,
        points,
        query,
        gx,
        gy,
    }
}

/// Leaves out (depth 0) the render pixels whose point lies more than `max_drop` metres
/// under the camera along the world's z (up), for a camera turned by `rotation` (camera to
/// world); `max_drop` 0 leaves every pixel. `depth` is along the optical axis, row-major over
/// `cam`'s pixels.
pub fn leave_out_low(
    depth: &mut [f32],
    cam: &PinholeCamera,
    rotation: &Matrix3<f64>,
    max_drop: f64,
) {
    if max_drop <= 0.0 {
        return;
    }
    let w = cam.width.max(1);
    for (k, z) in depth.iter_mut().enumerate() {
        let uv = PinholeCamera::pixel_centre(k as u32 % w, k as u32 / w);
        let up = (rotation * cam.unproject(&uv, *z as f64)).z;
        if up < -max_drop {
            *z = 0.0;
        }
    }
}

/// Aligns `query` (luma at the reference's size) to `key`, starting from the motion `start`
/// (the identity when the reference was rendered at the query's predicted pose).
/// `max_jump` is the relative depth step that marks an edge when the depth is halved.
pub fn align(
    key: &Reference,
    query: &[f32],
    start: &Se3,
    max_jump: f32,
    cfg: &AlignConfig,
) -> Result<Alignment, AlignError> {
    let (w, h) = (key.cam.width, key.cam.height);
    let n = (w * h) as usize;
    if query.len() != n || key.luma.len() != n || key.depth.len() != n {
        return Err(AlignError::Size {
            query: query.len(),
            luma: key.luma.len(),
            depth: key.depth.len(),
            width: w,
            height: h,
        });
    }
    let image = |d: &[f32]| Image {
        width: w,
        height: h,
        data: d.to_vec(),
    };
    let (mut render, mut q) = (image(key.luma), image(query));
    if cfg.local_radius > 0 {
        (render, q) = (
            render.locally_normalised(cfg.local_radius),
            q.locally_normalised(cfg.local_radius),
        );
    }
    let (mut depth, mut cam) = (image(key.depth), key.cam);
    let mut levels = vec![build_level(cam, &render, &depth, q.clone(), cfg)];
    for _ in 1..cfg.levels.max(1) {
        if render.width < 16 || render.height < 16 {
            break;
        }
        (render, depth, q, cam) = (
            render.half(),
            half_depth(&depth, max_jump),
            q.half(),
            cam.box_filtered(2),
        );
        levels.push(build_level(cam, &render, &depth, q.clone(), cfg));
    }
    let finest = &levels[0];
    if finest.points.len() < cfg.min_pixels {
        return Err(AlignError::TooFewPixels {
            pixels: finest.points.len(),
            needed: cfg.min_pixels,
        });
    }
    let (_, _, cost_before, _) = normal_equations(finest, start, 1.0, 0.0, cfg);
    let (mut t, mut a, mut b) = (*start, 1.0, 0.0);
    for level in levels.iter().rev() {
        (t, a, b) = descend(level, t, a, b, cfg);
    }
    let (_, _, cost_after, pixels) = normal_equations(finest, &t, a, b, cfg);
    if cost_after.is_nan() || cost_after >= cost_before {
        // The start explains the query best.
        (t, a, b) = (*start, 1.0, 0.0);
    }
    Ok(Alignment {
        motion: t,
        gain: a,
        offset: b,
        pixels,
        cost_before,
        cost_after: cost_after.min(cost_before),
    })
}

/// Damped Gauss-Newton on one level from `(t, a, b)`.
fn descend(
    level: &Level,
    mut t: Se3,
    mut a: f64,
    mut b: f64,
    cfg: &AlignConfig,
) -> (Se3, f64, f64) {
    let min_points = 8 * 8;
    let (mut h, mut g, mut cost, mut n) = normal_equations(level, &t, a, b, cfg);
    let mut lambda = 1e-4;
    for _ in 0..cfg.iterations {
        if n < min_points {
            break;
        }
        let mut damped = h;
        for k in 0..8 {
            damped[(k, k)] += lambda * h[(k, k)].max(1e-12);
        }
        let Some(step) = damped.cholesky().map(|c| c.solve(&(-g))) else {
            break;
        };
        let twist = Vector6::from_column_slice(&step.as_slice()[..6]);
        let t_new = Se3::exp(&twist).compose(&t);
        let (a_new, b_new) = (a + step[6], b + step[7]);
        let (h2, g2, c2, n2) = normal_equations(level, &t_new, a_new, b_new, cfg);
        if n2 >= min_points && c2 < cost {
            (t, a, b, h, g, cost, n) = (t_new, a_new, b_new, h2, g2, c2, n2);
            lambda = (lambda * 0.25).max(1e-7);
            if twist.norm() < 1e-6 {
                break;
            }
        } else {
            lambda *= 8.0;
            if lambda > 1e4 {
                break;
            }
        }
    }
    (t, a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_road_and_what_stands_low_on_it_are_left_out() {
        // A level camera 1.6 m above a flat road (z = 0) facing a wall 10 m ahead.
        let cam = camera();
        let pose = crate::geom::kitti360::level_camera(Vector3::new(0.0, 0.0, 1.6), 0.3);
        let r = pose.0.rotation();
        let (w, h) = (cam.width, cam.height);
        let mut depth = Vec::new();
        let mut height = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let ray = r * cam.unproject(&PinholeCamera::pixel_centre(x, y), 1.0);
                // The road where the ray reaches it before the wall, else the wall.
                let to_road = if ray.z < 0.0 {
                    1.6 / -ray.z
                } else {
                    f64::INFINITY
                };
                let z = to_road.min(10.0);
                depth.push(z as f32);
                height.push(1.6 + ray.z * z);
            }
        }
        let all = depth.clone();
        let mut kept = depth.clone();
        leave_out_low(&mut kept, &cam, &r, 0.6);
        let mut left_out = 0;
        for k in 0..depth.len() {
            if height[k] < 0.99 {
                assert_eq!(kept[k], 0.0, "pixel {k} at {:.2} m kept", height[k]);
                left_out += 1;
            } else if height[k] > 1.01 {
                assert_eq!(
                    kept[k], depth[k],
                    "pixel {k} at {:.2} m left out",
                    height[k]
                );
            }
        }
        // The road fills the lower part of the image; some of it must be there to leave out.
        assert!(left_out > depth.len() / 4, "{left_out} of {}", depth.len());
        leave_out_low(&mut depth, &cam, &r, 0.0);
        assert_eq!(depth, all, "0 leaves every pixel");
    }

    /// A street canyon seen from its middle: ground 1.5 m below the camera, walls 4 m to
    /// either side, a facade 30 m ahead; each surface painted with a smooth texture. Returns
    /// the luma and depth a camera at `pose` (camera-to-canyon) sees at pixel `uv`.
    fn canyon(pose: &Se3, cam: &PinholeCamera, uv: &nalgebra::Vector2<f64>) -> (f32, f32) {
        let d_cam = cam.unproject(uv, 1.0);
        let o = pose.translation();
        let d = pose.rotation() * d_cam;
        let mut best = (f64::INFINITY, 0.0f64);
        // (axis, plane coordinate, texture axes)
        let planes: [(usize, f64, usize, usize); 4] = [
            (1, 1.5, 0, 2),
            (0, -4.0, 1, 2),
            (0, 4.0, 1, 2),
            (2, 30.0, 0, 1),
        ];
        for (axis, c, s1, s2) in planes {
            if d[axis].abs() < 1e-9 {
                continue;
            }
            let lambda = (c - o[axis]) / d[axis];
            if lambda > 0.0 && lambda < best.0 {
                let p = o + d * lambda;
                let tex = 0.5
                    + 0.2 * (2.1 * p[s1]).sin() * (1.7 * p[s2]).cos()
                    + 0.1 * (5.3 * p[s1] + 0.7 * p[s2]).sin();
                best = (lambda, tex);
            }
        }
        // Depth along the optical axis: lambda times the ray's z in the camera (1).
        (best.1 as f32, best.0 as f32)
    }

    /// How far (metres, degrees) an alignment's motion is from the true one.
    fn off_by(found: &Alignment, truth: &Se3) -> (f64, f64) {
        let err = found.motion.inverse().compose(truth).log();
        (
            Vector3::new(err[0], err[1], err[2]).norm(),
            Vector3::new(err[3], err[4], err[5]).norm().to_degrees(),
        )
    }

    fn render(pose: &Se3, cam: &PinholeCamera) -> (Vec<f32>, Vec<f32>) {
        let mut luma = Vec::new();
        let mut depth = Vec::new();
        for y in 0..cam.height {
            for x in 0..cam.width {
                let (l, z) = canyon(pose, cam, &PinholeCamera::pixel_centre(x, y));
                luma.push(l);
                depth.push(z);
            }
        }
        (luma, depth)
    }

    fn camera() -> PinholeCamera {
        PinholeCamera {
            fx: 180.0,
            fy: 180.0,
            cx: 176.0,
            cy: 47.0,
            width: 352,
            height: 94,
        }
    }

    #[test]
    fn recovers_a_known_motion_and_brightness() {
        let cam = camera();
        let render_pose = Se3::identity();
        // The query camera 6 cm right, 3 cm down, 10 cm ahead, turned 0.4 degrees.
        let motion = Se3::exp(&Vector6::new(0.06, 0.03, 0.10, 0.002, 0.007, -0.003));
        let query_pose = render_pose.compose(&motion.inverse());
        let (luma, depth) = render(&render_pose, &cam);
        let (q, _) = render(&query_pose, &cam);
        let q: Vec<f32> = q.iter().map(|v| 0.9 * v + 0.04).collect();
        let key = Reference {
            cam,
            luma: &luma,
            depth: &depth,
        };
        // On raw luma the brightness change is solved for beside the motion.
        let raw = AlignConfig {
            local_radius: 0,
            gain_prior: 0.0,
            huber: 0.05,
            min_gradient: 0.01,
            ..AlignConfig::default()
        };
        let found = align(&key, &q, &Se3::identity(), 0.15, &raw).unwrap();
        let (dt, dr) = off_by(&found, &motion);
        assert!(
            dt < 0.005 && dr < 0.02,
            "raw: off by {dt:.4} m, {dr:.4} degrees"
        );
        // Gain and offset trade against each other over a narrow range of luma; at the
        // texture's mean (0.5) the brightness is pinned.
        let mid = found.gain * 0.5 + found.offset;
        assert!((mid - 0.49).abs() < 0.005, "brightness at 0.5: {mid}");
        assert!((found.gain - 0.9).abs() < 0.05, "gain {}", found.gain);
        assert!(found.cost_after < 0.1 * found.cost_before);
        // Locally normalised, the brightness change is gone before the solve; the windows
        // do not move with the surfaces, which costs some precision.
        let found = align(&key, &q, &Se3::identity(), 0.15, &AlignConfig::default()).unwrap();
        let (dt, dr) = off_by(&found, &motion);
        assert!(
            dt < 0.02 && dr < 0.05,
            "normalised: off by {dt:.4} m, {dr:.4} degrees"
        );
        assert!(found.cost_after < 0.1 * found.cost_before);
    }

    #[test]
    fn the_normal_equations_are_the_same_on_any_number_of_threads() {
        let cam = camera();
        let (luma, depth) = render(&Se3::identity(), &cam);
        let motion = Se3::exp(&Vector6::new(0.02, -0.01, 0.05, 0.001, -0.002, 0.003));
        let (q, _) = render(&motion.inverse(), &cam);
        let image = |d: &[f32]| Image {
            width: cam.width,
            height: cam.height,
            data: d.to_vec(),
        };
        let cfg = AlignConfig::default();
        let level = build_level(cam, &image(&luma), &image(&depth), image(&q), &cfg);
        assert!(level.points.len() > 1000, "{} pixels", level.points.len());
        let on = |threads| normal_equations_on(&level, &motion, 0.95, 0.01, &cfg, threads);
        let one = on(1);
        for threads in [2, 3, 8, 16] {
            let (h, g, cost, n) = on(threads);
            assert_eq!(
                (h, g, cost.to_bits(), n),
                (one.0, one.1, one.2.to_bits(), one.3)
            );
        }
        // And the same sums as one run over every pixel, to rounding (the gain's prior
        // added after them).
        let whole = partial_normal_equations(&level, &level.points, &motion, 0.95, 0.01, &cfg);
        assert_eq!(whole.n, one.3);
        assert!(whole.n > 1000);
        let prior = cfg.gain_prior * whole.n as f64;
        for r in 0..8 {
            for c in 0..=r {
                let b = one.0[(r, c)] - if (r, c) == (6, 6) { prior } else { 0.0 };
                let a = whole.h[(r, c)];
                assert!(
                    (a - b).abs() <= 1e-9 * a.abs().max(1.0),
                    "H[{r},{c}] {a} {b}"
                );
            }
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let cam = camera();
        // A luma ramp: bilinear sampling and central differences are exact on it, so the
        // analytic chain (projection, motion, brightness) can be held to the numeric one.
        let query = Image {
            width: cam.width,
            height: cam.height,
            data: (0..cam.width * cam.height)
                .map(|k| 0.2 + 0.0017 * (k % cam.width) as f32 + 0.0031 * (k / cam.width) as f32)
                .collect(),
        };
        let (gx, gy) = query.gradients();
        let level = Level {
            cam,
            points: Vec::new(),
            query,
            gx,
            gy,
        };
        let t = Se3::exp(&Vector6::new(0.02, -0.01, 0.05, 0.001, -0.002, 0.003));
        let x = Vector3::new(-1.3, 0.8, 9.0);
        let (r0, j) = residual(&level, &t, &x, 0.4, 1.1, 0.02).unwrap();
        let eps = 1e-6;
        for k in 0..8 {
            let mut step = Vec8::zeros();
            step[k] = eps;
            let twist = Vector6::from_column_slice(&step.as_slice()[..6]);
            let tk = Se3::exp(&twist).compose(&t);
            let (rk, _) = residual(&level, &tk, &x, 0.4, 1.1 + step[6], 0.02 + step[7]).unwrap();
            let numeric = (rk - r0) / eps;
            assert!(
                (numeric - j[k]).abs() <= 1e-4 * j[k].abs().max(1.0),
                "d r / d step[{k}]: analytic {} numeric {numeric}",
                j[k]
            );
        }
    }

    #[test]
    fn a_flat_render_is_refused() {
        let cam = camera();
        let n = (cam.width * cam.height) as usize;
        let (luma, depth) = (vec![0.5; n], vec![10.0; n]);
        let key = Reference {
            cam,
            luma: &luma,
            depth: &depth,
        };
        let err = align(&key, &luma, &Se3::identity(), 0.15, &AlignConfig::default()).unwrap_err();
        assert!(matches!(err, AlignError::TooFewPixels { pixels: 0, .. }));
    }

    #[test]
    fn a_wrong_size_query_is_refused() {
        let cam = camera();
        let n = (cam.width * cam.height) as usize;
        let (luma, depth) = render(&Se3::identity(), &cam);
        let key = Reference {
            cam,
            luma: &luma,
            depth: &depth,
        };
        let err = align(
            &key,
            &vec![0.5; n - cam.height as usize],
            &Se3::identity(),
            0.15,
            &AlignConfig::default(),
        );
        assert!(matches!(err, Err(AlignError::Size { .. })));
    }
}
