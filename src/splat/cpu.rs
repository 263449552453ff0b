//! The CPU reference renderer: the specification the GPU kernels are tested against.
//! Plain f64, one pixel at a time; no optimisation on purpose.
//!
//! Forward: EWA projection (`J W Σ Wᵀ Jᵀ + 0.3 px²`), an opacity-aware 3-ish-sigma radius,
//! 16x16 tiles, front-to-back compositing in (depth, index) order of colour, depth
//! (`Σ zᵢ αᵢ Tᵢ`) and alpha, `α = min(0.99, o·exp(power))` skipped below 1/255, stop once
//! `T` would fall below 1e-4. Backward: gradients of any loss on those three images with
//! respect to every Gaussian parameter and to the camera pose (a left twist
//! `T_cw ← exp(ξ) T_cw`, `ξ = [v; w]` in the camera frame).

use nalgebra::{Matrix2, Matrix2x3, Matrix3, Vector3};

use super::gaussian::{sigmoid, Gaussian, PARAMS};
use crate::geom::{PinholeCamera, WorldToCamera};

pub const TILE: u32 = 8;
/// Gaussians nearer than this to the camera plane are culled (metres).
pub const NEAR: f64 = 0.2;
pub const ALPHA_MIN: f64 = 1.0 / 255.0;
pub const ALPHA_MAX: f64 = 0.99;
pub const T_MIN: f64 = 1e-4;
pub const DILATION: f64 = 0.3;
/// The Jacobian is taken at a point no farther off the optical axis than this many times the
/// half field of view (as 3DGS does): beyond it the linearisation blows a Gaussian near the
/// camera plane up over the whole image.
pub const JACOBIAN_FOV_LIMIT: f64 = 1.3;

/// `(t, dt/dx, dt/dz)` for the clamped `t = clamp(x / z, -lim, lim) · z` the Jacobian uses.
fn clamp_off_axis(x: f64, z: f64, lim: f64) -> (f64, f64, f64) {
    let r = x / z;
    if r > lim {
        (lim * z, 0.0, lim)
    } else if r < -lim {
        (-lim * z, 0.0, -lim)
    } else {
        (x, 1.0, 0.0)
    }
}

fn fov_limits(cam: &PinholeCamera) -> (f64, f64) {
    (
        JACOBIAN_FOV_LIMIT * 0.5 * cam.width as f64 / cam.fx,
        JACOBIAN_FOV_LIMIT * 0.5 * cam.height as f64 / cam.fy,
    )
}

/// A Gaussian on the image plane.
#[derive(Debug, Clone, Copy)]
pub struct Projected {
    pub mean2d: [f64; 2],
    /// Inverse 2D covariance (a, b, c) = [[a, b], [b, c]].
    pub conic: [f64; 3],
    pub depth: f64,
    pub opacity: f64,
    pub colour: [f64; 3],
    pub radius: f64,
    /// Tiles touched, [x0, x1) x [y0, y1).
    pub tiles: [u32; 4],
}

/// Colour, depth and alpha images, row-major.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub width: u32,
    pub height: u32,
    pub colour: Vec<[f64; 3]>,
    pub depth: Vec<f64>,
    pub alpha: Vec<f64>,
}

/// Gradients of a loss: per Gaussian in field order, and for the pose twist `[v; w]`.
#[derive(Debug, Clone)]
pub struct Gradients {
    pub gaussians: Vec<[f64; PARAMS]>,
    pub pose: [f64; 6],
    /// By each Gaussian's projected 2D mean (pixels): what densification watches.
    pub mean2d: Vec<[f64; 2]>,
}

fn rotation_of(q: [f64; 4]) -> Matrix3<f64> {
    let [w, x, y, z] = q;
    Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    )
}

fn normalised(q: [f64; 4]) -> ([f64; 4], f64) {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
    (q.map(|v| v / n), n)
}

/// Everything the projection computes, kept for the backward pass.
struct Projection {
    out: Projected,
    p: Vector3<f64>,
    r: Matrix3<f64>,
    q: [f64; 4],
    q_norm: f64,
    scale: [f64; 3],
    cov_cam: Matrix3<f64>,
    j: Matrix2x3<f64>,
}

fn tiles_x(cam: &PinholeCamera) -> u32 {
    cam.width.div_ceil(TILE)
}

fn tiles_y(cam: &PinholeCamera) -> u32 {
    cam.height.div_ceil(TILE)
}

fn project_full(
    g: &[f64; PARAMS],
    cam: &PinholeCamera,
    pose: &WorldToCamera,
) -> Option<Projection> {
    let w = pose.0.rotation();
    let m = Vector3::new(g[0], g[1], g[2]);
    let p = pose.world_to_camera_point(&m);
    if p.z < NEAR {
        return None;
    }
    let opacity = sigmoid(g[13]);
    if opacity * 255.0 <= 1.0 {
        return None; // never reaches 1/255 anywhere
    }
    let scale = [g[3].exp(), g[4].exp(), g[5].exp()];
    let (q, q_norm) = normalised([g[6], g[7], g[8], g[9]]);
    let r = rotation_of(q);
    let ms = r * Matrix3::from_diagonal(&Vector3::new(scale[0], scale[1], scale[2]));
    let cov = ms * ms.transpose();
    let cov_cam = w * cov * w.transpose();
    let (x, y, z) = (p.x, p.y, p.z);
    let (lim_x, lim_y) = fov_limits(cam);
    let (tx, _, _) = clamp_off_axis(x, z, lim_x);
    let (ty, _, _) = clamp_off_axis(y, z, lim_y);
    let j = Matrix2x3::new(
        cam.fx / z,
        0.0,
        -cam.fx * tx / (z * z),
        0.0,
        cam.fy / z,
        -cam.fy * ty / (z * z),
    );
    let cov2d = j * cov_cam * j.transpose() + Matrix2::identity() * DILATION;
    let (a, b, c) = (cov2d[(0, 0)], cov2d[(0, 1)], cov2d[(1, 1)]);
    let det = a * c - b * b;
    if det <= 0.0 {
        return None;
    }
    let conic = [c / det, -b / det, a / det];
    let mid = 0.5 * (a + c);
    let lambda = mid + (mid * mid - det).max(0.1).sqrt();
    // Beyond this many sigmas o·exp(-d²/2) < 1/255: outside it nothing is drawn.
    let sigmas = (2.0 * (255.0 * opacity).ln()).sqrt();
    let radius = (sigmas * lambda.sqrt()).ceil();
    // Tiles of the ellipse's bounding box (grazing discs are wide and flat), within the circle.
    let (extent_x, extent_y) = ((sigmas * a.sqrt()).ceil(), (sigmas * c.sqrt()).ceil());
    let mean2d = [cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy];
    let t = TILE as f64;
    let clamp = |v: f64, hi: u32| (v.max(0.0) as u32).min(hi);
    let tiles = [
        clamp(((mean2d[0] - extent_x) / t).floor(), tiles_x(cam)),
        clamp(((mean2d[0] + extent_x) / t).ceil(), tiles_x(cam)),
        clamp(((mean2d[1] - extent_y) / t).floor(), tiles_y(cam)),
        clamp(((mean2d[1] + extent_y) / t).ceil(), tiles_y(cam)),
    ];
    if tiles[0] >= tiles[1] || tiles[2] >= tiles[3] {
        return None;
    }
    let out = Projected {
        mean2d,
        conic,
        depth: z,
        opacity,
        colour: [g[10], g[11], g[12]],
        radius,
        tiles,
    };
    Some(Projection {
        out,
        p,
        r,
        q,
        q_norm,
        scale,
        cov_cam,
        j,
    })
}

/// The projection of one Gaussian, or `None` when it is culled.
pub fn project(g: &Gaussian, cam: &PinholeCamera, pose: &WorldToCamera) -> Option<Projected> {
    project_full(&g.to_params(), cam, pose).map(|p| p.out)
}

/// Per tile, the Gaussians touching it in (depth, index) order.
fn bin(projected: &[Option<Projected>], cam: &PinholeCamera) -> Vec<Vec<usize>> {
    let (tx, ty) = (tiles_x(cam), tiles_y(cam));
    let mut tiles = vec![Vec::new(); (tx * ty) as usize];
    for (i, p) in projected.iter().enumerate() {
        let Some(p) = p else { continue };
        for y in p.tiles[2]..p.tiles[3] {
            for x in p.tiles[0]..p.tiles[1] {
                tiles[(y * tx + x) as usize].push(i);
            }
        }
    }
    for list in &mut tiles {
        list.sort_by_key(|&i| (depth_code(projected[i].unwrap().depth as f32), i));
        list.truncate(MAX_TILE_ENTRIES);
    }
    tiles
}

/// A tile blends at most this many of its nearest intersections: a fixed budget per tile,
/// within llvmpipe's limit of 65535 loop iterations per shader invocation (all loops
/// counted together), past which it silently stops a loop.
pub const MAX_TILE_ENTRIES: usize = 60_000;

/// Depths past this share the last sort code (metres).
pub const DEPTH_CODE_FAR: f32 = 10000.0;

/// The order key of a depth: log-spaced 16-bit codes from `NEAR` to `DEPTH_CODE_FAR`, steps
/// of 1.7e-4 relative. Gaussians are blended front to back by this code, then by index:
/// fine enough for the order, and half the GPU sort's passes of the float's 32 bits.
pub fn depth_code(depth: f32) -> u32 {
    let near = NEAR as f32;
    let code = (depth / near).ln() / (DEPTH_CODE_FAR / near).ln();
    (code.clamp(0.0, 1.0) * 65535.0 + 0.5) as u32
}

/// One contribution to a pixel: Gaussian, its alpha, its Gaussian falloff, T before it.
struct Contribution {
    index: usize,
    alpha: f64,
    falloff: f64,
    t_before: f64,
    clamped: bool,
}

fn composite(
    list: &[usize],
    projected: &[Option<Projected>],
    px: f64,
    py: f64,
) -> Vec<Contribution> {
    let mut out = Vec::new();
    let mut t = 1.0;
    for &i in list {
        let p = projected[i]
            .as_ref()
            .expect("binned Gaussians are projected");
        let (dx, dy) = (px - p.mean2d[0], py - p.mean2d[1]);
        let power =
            -0.5 * (p.conic[0] * dx * dx + 2.0 * p.conic[1] * dx * dy + p.conic[2] * dy * dy);
        if power > 0.0 {
            continue;
        }
        let falloff = power.exp();
        let raw = p.opacity * falloff;
        let alpha = raw.min(ALPHA_MAX);
        if alpha < ALPHA_MIN {
            continue;
        }
        let next = t * (1.0 - alpha);
        if next < T_MIN {
            break;
        }
        out.push(Contribution {
            index: i,
            alpha,
            falloff,
            t_before: t,
            clamped: raw > ALPHA_MAX,
        });
        t = next;
    }
    out
}

fn tile_of(cam: &PinholeCamera, x: u32, y: u32) -> usize {
    ((y / TILE) * tiles_x(cam) + x / TILE) as usize
}

/// Projections (kept for the backward pass), their image-plane part, and the tile lists.
type Prepared = (
    Vec<Option<Projection>>,
    Vec<Option<Projected>>,
    Vec<Vec<usize>>,
);

fn prepare(params: &[[f64; PARAMS]], cam: &PinholeCamera, pose: &WorldToCamera) -> Prepared {
    let full: Vec<Option<Projection>> = params.iter().map(|g| project_full(g, cam, pose)).collect();
    let projected: Vec<Option<Projected>> =
        full.iter().map(|p| p.as_ref().map(|p| p.out)).collect();
    let tiles = bin(&projected, cam);
    (full, projected, tiles)
}

/// Renders colour, depth and alpha (no background: colour is premultiplied by alpha).
pub fn render(gaussians: &[Gaussian], cam: &PinholeCamera, pose: &WorldToCamera) -> Rendered {
    let params: Vec<[f64; PARAMS]> = gaussians.iter().map(Gaussian::to_params).collect();
    render_params(&params, cam, pose)
}

pub fn render_params(
    params: &[[f64; PARAMS]],
    cam: &PinholeCamera,
    pose: &WorldToCamera,
) -> Rendered {
    let (_, projected, tiles) = prepare(params, cam, pose);
    let n = (cam.width * cam.height) as usize;
    let mut r = Rendered {
        width: cam.width,
        height: cam.height,
        colour: vec![[0.0; 3]; n],
        depth: vec![0.0; n],
        alpha: vec![0.0; n],
    };
    for y in 0..cam.height {
        for x in 0..cam.width {
            let k = (y * cam.width + x) as usize;
            for c in composite(
                &tiles[tile_of(cam, x, y)],
                &projected,
                x as f64 + 0.5,
                y as f64 + 0.5,
            ) {
                let p = projected[c.index].unwrap();
                let w = c.alpha * c.t_before;
                for ch in 0..3 {
                    r.colour[k][ch] += p.colour[ch] * w;
                }
                r.depth[k] += p.depth * w;
                r.alpha[k] += w;
            }
        }
    }
    r
}

/// Gradients with respect to the projected quantities of one Gaussian.
#[derive(Debug, Clone, Copy, Default)]
struct ProjectedGrad {
    mean2d: [f64; 2],
    conic: [f64; 3],
    opacity: f64,
    colour: [f64; 3],
    depth: f64,
}

/// The gradients of `L = Σ d_colour·colour + Σ d_depth·depth + Σ d_alpha·alpha`, i.e. the
/// backward pass given the upstream image gradients.
pub fn backward(
    gaussians: &[Gaussian],
    cam: &PinholeCamera,
    pose: &WorldToCamera,
    d_colour: &[[f64; 3]],
    d_depth: &[f64],
    d_alpha: &[f64],
) -> Gradients {
    let params: Vec<[f64; PARAMS]> = gaussians.iter().map(Gaussian::to_params).collect();
    backward_params(&params, cam, pose, d_colour, d_depth, d_alpha)
}

pub fn backward_params(
    params: &[[f64; PARAMS]],
    cam: &PinholeCamera,
    pose: &WorldToCamera,
    d_colour: &[[f64; 3]],
    d_depth: &[f64],
    d_alpha: &[f64],
) -> Gradients {
    let (full, projected, tiles) = prepare(params, cam, pose);
    let mut pg = vec![ProjectedGrad::default(); params.len()];
    for y in 0..cam.height {
        for x in 0..cam.width {
            let k = (y * cam.width + x) as usize;
            let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
            let contributions = composite(&tiles[tile_of(cam, x, y)], &projected, px, py);
            let (gc, gd, ga) = (d_colour[k], d_depth[k], d_alpha[k]);
            // Sums of what lies behind each contribution, accumulated back to front.
            let (mut behind_c, mut behind_d, mut behind_a) = ([0.0f64; 3], 0.0f64, 0.0f64);
            for c in contributions.iter().rev() {
                let p = projected[c.index].unwrap();
                let g = &mut pg[c.index];
                let w = c.alpha * c.t_before;
                let mut d_alpha_i = 0.0;
                for ch in 0..3 {
                    g.colour[ch] += gc[ch] * w;
                    d_alpha_i +=
                        gc[ch] * (p.colour[ch] * c.t_before - behind_c[ch] / (1.0 - c.alpha));
                }
                g.depth += gd * w;
                d_alpha_i += gd * (p.depth * c.t_before - behind_d / (1.0 - c.alpha));
                d_alpha_i += ga * (c.t_before - behind_a / (1.0 - c.alpha));
                for (b, colour) in behind_c.iter_mut().zip(p.colour) {
                    *b += colour * w;
                }
                behind_d += p.depth * w;
                behind_a += w;
                if c.clamped {
                    continue;
                }
                g.opacity += d_alpha_i * c.falloff;
                let d_power = d_alpha_i * c.alpha;
                let (dx, dy) = (px - p.mean2d[0], py - p.mean2d[1]);
                g.mean2d[0] += d_power * (p.conic[0] * dx + p.conic[1] * dy);
                g.mean2d[1] += d_power * (p.conic[1] * dx + p.conic[2] * dy);
                g.conic[0] += d_power * -0.5 * dx * dx;
                g.conic[1] += d_power * -dx * dy;
                g.conic[2] += d_power * -0.5 * dy * dy;
            }
        }
    }
    let mut grads = Gradients {
        gaussians: vec![[0.0; PARAMS]; params.len()],
        pose: [0.0; 6],
        mean2d: pg.iter().map(|g| g.mean2d).collect(),
    };
    let w = pose.0.rotation();
    for (i, f) in full.iter().enumerate() {
        let Some(f) = f else { continue };
        project_backward(f, &pg[i], cam, &w, &mut grads.gaussians[i], &mut grads.pose);
    }
    grads
}

fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

fn project_backward(
    f: &Projection,
    g: &ProjectedGrad,
    cam: &PinholeCamera,
    w: &Matrix3<f64>,
    out: &mut [f64; PARAMS],
    pose: &mut [f64; 6],
) {
    let (x, y, z) = (f.p.x, f.p.y, f.p.z);
    let (fx, fy) = (cam.fx, cam.fy);
    // Opacity and colour.
    let o = f.out.opacity;
    out[13] += g.opacity * o * (1.0 - o);
    out[10] += g.colour[0];
    out[11] += g.colour[1];
    out[12] += g.colour[2];
    // Conic -> 2D covariance: d(Σ⁻¹) = -Σ⁻¹ dΣ Σ⁻¹.
    let [a, b, c] = f.out.conic;
    let q2 = Matrix2::new(a, b, b, c);
    let g_conic = Matrix2::new(g.conic[0], 0.5 * g.conic[1], 0.5 * g.conic[1], g.conic[2]);
    let g_cov2d = -(q2 * g_conic * q2);
    // 2D covariance -> camera covariance and the Jacobian.
    let g_cov_cam = f.j.transpose() * g_cov2d * f.j;
    let g_j = 2.0 * g_cov2d * f.j * f.cov_cam;
    // Jacobian and mean -> camera point.
    let (lim_x, lim_y) = fov_limits(cam);
    let (tx, dtx_dx, dtx_dz) = clamp_off_axis(x, z, lim_x);
    let (ty, dty_dy, dty_dz) = clamp_off_axis(y, z, lim_y);
    let mut g_p = Vector3::new(0.0, 0.0, g.depth);
    g_p.x += g_j[(0, 2)] * (-fx / (z * z)) * dtx_dx + g.mean2d[0] * fx / z;
    g_p.y += g_j[(1, 2)] * (-fy / (z * z)) * dty_dy + g.mean2d[1] * fy / z;
    g_p.z += g_j[(0, 0)] * (-fx / (z * z))
        + g_j[(0, 2)] * (2.0 * fx * tx / (z * z * z) - fx * dtx_dz / (z * z))
        + g_j[(1, 1)] * (-fy / (z * z))
        + g_j[(1, 2)] * (2.0 * fy * ty / (z * z * z) - fy * dty_dz / (z * z));
    g_p.z += -g.mean2d[0] * fx * x / (z * z) - g.mean2d[1] * fy * y / (z * z);
    // Camera point -> mean, and the pose twist (p' = p + v + w × p).
    let g_m = w.transpose() * g_p;
    out[0] += g_m.x;
    out[1] += g_m.y;
    out[2] += g_m.z;
    let g_rot_point = f.p.cross(&g_p);
    for k in 0..3 {
        pose[k] += g_p[k];
        pose[3 + k] += g_rot_point[k];
    }
    // Camera covariance -> pose rotation (Σc' = (I + [w]×) Σc (I + [w]×)ᵀ).
    for k in 0..3 {
        let e = hat(&Vector3::ith(k, 1.0)) * f.cov_cam;
        pose[3 + k] += 2.0 * g_cov_cam.component_mul(&e).sum();
    }
    // Camera covariance -> world covariance -> M = R S -> scale and rotation.
    let g_cov = w.transpose() * g_cov_cam * w;
    let s = f.scale;
    let ms = f.r * Matrix3::from_diagonal(&Vector3::new(s[0], s[1], s[2]));
    let g_m_mat = 2.0 * g_cov * ms;
    let mut g_r = Matrix3::zeros();
    for k in 0..3 {
        let g_s = (0..3).map(|i| g_m_mat[(i, k)] * f.r[(i, k)]).sum::<f64>();
        out[3 + k] += g_s * s[k];
        for i in 0..3 {
            g_r[(i, k)] = g_m_mat[(i, k)] * s[k];
        }
    }
    let [qw, qx, qy, qz] = f.q;
    let dr = [
        Matrix3::new(
            0.0,
            -2.0 * qz,
            2.0 * qy,
            2.0 * qz,
            0.0,
            -2.0 * qx,
            -2.0 * qy,
            2.0 * qx,
            0.0,
        ),
        Matrix3::new(
            0.0,
            2.0 * qy,
            2.0 * qz,
            2.0 * qy,
            -4.0 * qx,
            -2.0 * qw,
            2.0 * qz,
            2.0 * qw,
            -4.0 * qx,
        ),
        Matrix3::new(
            -4.0 * qy,
            2.0 * qx,
            2.0 * qw,
            2.0 * qx,
            0.0,
            2.0 * qz,
            -2.0 * qw,
            2.0 * qz,
            -4.0 * qy,
        ),
        Matrix3::new(
            -4.0 * qz,
            -2.0 * qw,
            2.0 * qx,
            2.0 * qw,
            -4.0 * qz,
            2.0 * qy,
            2.0 * qx,
            2.0 * qy,
            0.0,
        ),
    ];
    let g_qn: Vec<f64> = dr.iter().map(|d| g_r.component_mul(d).sum()).collect();
    let dot: f64 = (0..4).map(|k| g_qn[k] * f.q[k]).sum();
    for k in 0..4 {
        out[6 + k] += (g_qn[k] - f.q[k] * dot) / f.q_norm;
    }
}
