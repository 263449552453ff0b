//! The reprojection loss of training: image t warped into frame t+1 through the rendered
//! depth of t and the relative pose, compared with image t+1 (mean L1 over the pixels that
//! land inside t+1 on both masks), and its gradient with respect to the rendered depth of t.
//! Geometry the photometric loss alone leaves loose (a wall drifting along its own texture)
//! is held by it: a wrong depth sends the pixel to the wrong place in t+1.
//!
//! The warp uses the normalised depth `Σ z α T / Σ α T`, but the gradient flows through the
//! numerator only, alpha held fixed: through alpha the loss could lower the normalised depth
//! by making a surface transparent, and in training it did (the near road was pruned away).

use nalgebra::{Matrix3, Vector3};

use crate::geom::{CameraToWorld, PinholeCamera};

/// An image as linear floats in [0, 1], 3 per pixel, row-major.
pub struct FloatImage<'a> {
    pub width: u32,
    pub height: u32,
    pub data: &'a [f32],
}

impl FloatImage<'_> {
    /// Bilinear sample at continuous pixel coordinates (pixel centres at +0.5) and its
    /// derivatives by u and v; `None` outside the centres' hull.
    fn sample(&self, u: f64, v: f64) -> Option<([f64; 3], [f64; 3], [f64; 3])> {
        let (x, y) = (u - 0.5, v - 0.5);
        if x < 0.0 || y < 0.0 || x >= (self.width - 1) as f64 || y >= (self.height - 1) as f64 {
            return None;
        }
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let w = self.width as usize;
        let at = |xx: usize, yy: usize, c: usize| self.data[3 * (yy * w + xx) + c] as f64;
        let (mut val, mut du, mut dv) = ([0.0; 3], [0.0; 3], [0.0; 3]);
        for c in 0..3 {
            let (a, b) = (at(x0, y0, c), at(x0 + 1, y0, c));
            let (d, e) = (at(x0, y0 + 1, c), at(x0 + 1, y0 + 1, c));
            let top = a + fx * (b - a);
            let bottom = d + fx * (e - d);
            val[c] = top + fy * (bottom - top);
            du[c] = (1.0 - fy) * (b - a) + fy * (e - d);
            dv[c] = bottom - top;
        }
        Some((val, du, dv))
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReprojValue {
    pub loss: f64,
    /// Pixels that landed in the other frame and were compared.
    pub pixels: usize,
}

/// Rendered depths with less alpha than this carry no surface to warp.
pub const MIN_ALPHA: f32 = 0.5;

/// The loss of warping `image_t` (seen at `pose_t`, rendered `depth`/`alpha` there, the
/// depth un-normalised as the renderer writes it: Σ z α T) into `image_next` at
/// `pose_next`. Adds its gradient, times `weight`, to `d_depth` (alpha held fixed).
#[allow(clippy::too_many_arguments)]
pub fn reprojection_loss(
    cam: &PinholeCamera,
    depth: &[f32],
    alpha: &[f32],
    image_t: &FloatImage,
    mask_t: &[bool],
    pose_t: &CameraToWorld,
    image_next: &FloatImage,
    mask_next: &[bool],
    pose_next: &CameraToWorld,
    weight: f64,
    d_depth: &mut [f32],
) -> ReprojValue {
    let rel = pose_next.inverse().0.compose(&pose_t.0);
    let (r, t): (Matrix3<f64>, Vector3<f64>) = (rel.rotation(), rel.translation());
    let w = cam.width as usize;
    // Pass 1: which pixels compare (for the mean's normaliser); pass 2: the gradient.
    let mut hits = Vec::new();
    for k in 0..depth.len() {
        if !mask_t[k] || alpha[k] < MIN_ALPHA {
            continue;
        }
        let z = (depth[k] / alpha[k]) as f64;
        if z <= 0.0 {
            continue;
        }
        let (x, y) = ((k % w) as u32, (k / w) as u32);
        let ray = cam.unproject(&PinholeCamera::pixel_centre(x, y), 1.0);
        let dir = r * ray;
        let q = dir * z + t;
        if q.z <= 0.1 {
            continue;
        }
        let (u, v) = (cam.fx * q.x / q.z + cam.cx, cam.fy * q.y / q.z + cam.cy);
        let Some((val, du, dv)) = image_next.sample(u, v) else {
            continue;
        };
        let (ui, vi) = (u as usize, v as usize);
        if !mask_next[vi * w + ui] {
            continue;
        }
        // d(u, v)/dz through q = dir z + t.
        let du_dz = cam.fx * (dir.x * q.z - q.x * dir.z) / (q.z * q.z);
        let dv_dz = cam.fy * (dir.y * q.z - q.y * dir.z) / (q.z * q.z);
        let mut residual_sign_grad = 0.0;
        let mut sum = 0.0;
        for c in 0..3 {
            let diff = val[c] - image_t.data[3 * k + c] as f64;
            sum += diff.abs();
            residual_sign_grad += diff.signum() * (du[c] * du_dz + dv[c] * dv_dz);
        }
        hits.push((k, sum, residual_sign_grad));
    }
    if hits.is_empty() {
        return ReprojValue {
            loss: 0.0,
            pixels: 0,
        };
    }
    let norm = 1.0 / (3.0 * hits.len() as f64);
    let mut loss = 0.0;
    for &(k, sum, g) in &hits {
        loss += sum * norm;
        // z = depth / alpha, alpha held fixed.
        let g_z = weight * g * norm;
        d_depth[k] += (g_z / alpha[k] as f64) as f32;
    }
    ReprojValue {
        loss,
        pixels: hits.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Se3;
    use nalgebra::Vector6;

    /// A smooth texture on a plane 6 m ahead, seen from two poses 0.3 m apart.
    fn scene() -> (
        PinholeCamera,
        Vec<f32>,
        Vec<f32>,
        CameraToWorld,
        CameraToWorld,
    ) {
        let cam = PinholeCamera {
            fx: 40.0,
            fy: 40.0,
            cx: 24.0,
            cy: 16.0,
            width: 48,
            height: 32,
        };
        let pose_t = CameraToWorld(Se3::identity());
        let pose_next = CameraToWorld(Se3::exp(&Vector6::new(0.3, 0.05, 0.1, 0.01, 0.02, 0.0)));
        let texture = |p: &Vector3<f64>| {
            [
                0.5 + 0.4 * (1.3 * p.x).sin(),
                0.5 + 0.4 * (0.9 * p.y + 0.5).cos(),
                0.5 + 0.3 * (p.x + p.y).sin(),
            ]
        };
        let render = |pose: &CameraToWorld| {
            let mut img = vec![0.0f32; 3 * 48 * 32];
            for y in 0..32u32 {
                for x in 0..48u32 {
                    let ray =
                        pose.0.rotation() * cam.unproject(&PinholeCamera::pixel_centre(x, y), 1.0);
                    let c = pose.centre();
                    let s = (6.0 - c.z) / ray.z;
                    let col = texture(&(c + ray * s));
                    for k in 0..3 {
                        img[3 * (y * 48 + x) as usize + k] = col[k] as f32;
                    }
                }
            }
            img
        };
        (cam, render(&pose_t), render(&pose_next), pose_t, pose_next)
    }

    fn image(data: &[f32]) -> FloatImage<'_> {
        FloatImage {
            width: 48,
            height: 32,
            data,
        }
    }

    #[test]
    fn true_depth_scores_near_zero_and_a_wrong_one_does_not() {
        let (cam, it, inext, pt, pn) = scene();
        let n = 48 * 32;
        let mask = vec![true; n];
        let (a, b) = (image(&it), image(&inext));
        let alpha = vec![0.9f32; n];
        let score = |z: f32| {
            let depth = vec![z * 0.9; n];
            let mut dd = vec![0.0; n];
            reprojection_loss(
                &cam, &depth, &alpha, &a, &mask, &pt, &b, &mask, &pn, 1.0, &mut dd,
            )
        };
        let right = score(6.0);
        let wrong = score(4.5);
        assert!(right.pixels > n / 2, "{right:?}");
        assert!(right.loss < 0.01, "{right:?}");
        assert!(wrong.loss > 5.0 * right.loss, "{right:?} {wrong:?}");
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let (cam, it, inext, pt, pn) = scene();
        let n = 48 * 32;
        let mask = vec![true; n];
        let (a, b) = (image(&it), image(&inext));
        let depth: Vec<f32> = (0..n).map(|k| 0.8 * (5.0 + (k % 7) as f32 * 0.1)).collect();
        let alpha: Vec<f32> = (0..n).map(|k| 0.8 + (k % 5) as f32 * 0.02).collect();
        let eval = |d: &[f32]| {
            let mut dd = vec![0.0; n];
            let v = reprojection_loss(
                &cam, d, &alpha, &a, &mask, &pt, &b, &mask, &pn, 1.0, &mut dd,
            );
            (v, dd)
        };
        let (base, dd) = eval(&depth);
        assert!(base.pixels > n / 2);
        let mut checked = 0;
        for k in (0..n).step_by(37) {
            if dd[k] == 0.0 {
                continue;
            }
            let h = 1e-3f32;
            let (mut dp, mut dm) = (depth.clone(), depth.clone());
            dp[k] += h;
            dm[k] -= h;
            let (lp, lm) = (eval(&dp).0, eval(&dm).0);
            if lp.pixels != base.pixels || lm.pixels != base.pixels {
                continue; // the step moved a pixel across the image border
            }
            let numeric = (lp.loss - lm.loss) / (2.0 * h as f64);
            let analytic = dd[k] as f64;
            let err = (numeric - analytic).abs() / numeric.abs().max(analytic.abs()).max(1e-7);
            assert!(
                err < 5e-2,
                "pixel {k}: analytic {analytic} numeric {numeric}"
            );
            checked += 1;
        }
        assert!(checked > 20, "only {checked} checks");
    }
}
