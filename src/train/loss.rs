//! The photometric loss of training, `L = (1 - λ) L1 + λ (1 - SSIM)` over the pixels of a
//! mask (not sky, not movable), and its gradient with respect to the rendered colour.
//! SSIM uses the 11x11 Gaussian window of sigma 1.5 with zero padding, as the 3DGS paper.

use crate::data::image::RgbImage;

pub const SSIM_C1: f64 = 0.01 * 0.01;
pub const SSIM_C2: f64 = 0.03 * 0.03;
const RADIUS: i64 = 5;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossValue {
    pub total: f64,
    pub l1: f64,
    pub ssim: f64,
    /// Pixels the mask kept.
    pub pixels: usize,
}

fn window() -> [f64; 11] {
    let mut w = [0.0; 11];
    for (i, v) in w.iter_mut().enumerate() {
        let d = i as f64 - RADIUS as f64;
        *v = (-d * d / (2.0 * 1.5 * 1.5)).exp();
    }
    let s: f64 = w.iter().sum();
    w.map(|v| v / s)
}

/// Separable Gaussian blur with zero padding (its own adjoint).
fn blur(img: &[f64], width: usize, height: usize, w: &[f64; 11]) -> Vec<f64> {
    let mut rows = vec![0.0; img.len()];
    for y in 0..height {
        for x in 0..width {
            let mut acc = 0.0;
            for (k, wk) in w.iter().enumerate() {
                let xx = x as i64 + k as i64 - RADIUS;
                if xx >= 0 && xx < width as i64 {
                    acc += wk * img[y * width + xx as usize];
                }
            }
            rows[y * width + x] = acc;
        }
    }
    let mut out = vec![0.0; img.len()];
    for y in 0..height {
        for x in 0..width {
            let mut acc = 0.0;
            for (k, wk) in w.iter().enumerate() {
                let yy = y as i64 + k as i64 - RADIUS;
                if yy >= 0 && yy < height as i64 {
                    acc += wk * rows[yy as usize * width + x];
                }
            }
            out[y * width + x] = acc;
        }
    }
    out
}

/// The loss of `rendered` against `target` over `mask`, with its gradient written to
/// `d_colour` (3 per pixel, zero outside what affects the masked pixels).
pub fn photometric_loss(
    rendered: &[[f32; 3]],
    target: &RgbImage,
    mask: &[bool],
    lambda: f64,
    d_colour: &mut [f32],
) -> LossValue {
    let (w, h) = (target.width as usize, target.height as usize);
    let n = w * h;
    let m = mask.iter().filter(|&&k| k).count();
    d_colour.iter_mut().for_each(|v| *v = 0.0);
    if m == 0 {
        return LossValue {
            total: 0.0,
            l1: 0.0,
            ssim: 1.0,
            pixels: 0,
        };
    }
    let win = window();
    let (mut l1, mut ssim) = (0.0, 0.0);
    let norm = 1.0 / (3.0 * m as f64);
    for c in 0..3 {
        let x: Vec<f64> = rendered.iter().map(|p| p[c] as f64).collect();
        let y: Vec<f64> = (0..n)
            .map(|k| target.data[3 * k + c] as f64 / 255.0)
            .collect();
        let sq = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(p, q)| p * q).collect::<Vec<f64>>();
        let mu_x = blur(&x, w, h, &win);
        let mu_y = blur(&y, w, h, &win);
        let exx = blur(&sq(&x, &x), w, h, &win);
        let eyy = blur(&sq(&y, &y), w, h, &win);
        let exy = blur(&sq(&x, &y), w, h, &win);
        // Partial derivatives of each masked pixel's SSIM by the window moments of x.
        let (mut a, mut b, mut cc) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for q in 0..n {
            if !mask[q] {
                continue;
            }
            let (mx, my) = (mu_x[q], mu_y[q]);
            let (vx, vy, cxy) = (exx[q] - mx * mx, eyy[q] - my * my, exy[q] - mx * my);
            let (n1, n2) = (2.0 * mx * my + SSIM_C1, 2.0 * cxy + SSIM_C2);
            let (d1, d2) = (mx * mx + my * my + SSIM_C1, vx + vy + SSIM_C2);
            let s = n1 * n2 / (d1 * d2);
            ssim += s * norm;
            let ds_dmx = 2.0 * my * n2 / (d1 * d2) - s * 2.0 * mx / d1;
            let ds_dvx = -s / d2;
            let ds_dcxy = 2.0 * n1 / (d1 * d2);
            a[q] = (ds_dmx + ds_dvx * -2.0 * mx + ds_dcxy * -my) * norm;
            b[q] = ds_dvx * norm;
            cc[q] = ds_dcxy * norm;
        }
        let (ba, bb, bc) = (
            blur(&a, w, h, &win),
            blur(&b, w, h, &win),
            blur(&cc, w, h, &win),
        );
        for k in 0..n {
            let d_ssim = ba[k] + 2.0 * x[k] * bb[k] + y[k] * bc[k];
            let mut g = -lambda * d_ssim;
            if mask[k] {
                let diff = x[k] - y[k];
                l1 += diff.abs() * norm;
                if diff != 0.0 {
                    g += (1.0 - lambda) * diff.signum() * norm;
                }
            }
            d_colour[3 * k + c] = g as f32;
        }
    }
    LossValue {
        total: (1.0 - lambda) * l1 + lambda * (1.0 - ssim),
        l1,
        ssim,
        pixels: m,
    }
}

/// A `w` x `h` image of uniformly random bytes: the tests' target.
#[cfg(test)]
pub(crate) fn random_image(rng: &mut impl rand::Rng, w: usize, h: usize) -> RgbImage {
    RgbImage {
        width: w as u32,
        height: h as u32,
        data: (0..3 * w * h)
            .map(|_| rng.random_range(0..=255u8))
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn gradient_matches_finite_differences() {
        let (w, h) = (23usize, 17usize);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let target = random_image(&mut rng, w, h);
        let rendered: Vec<[f32; 3]> = (0..w * h)
            .map(|_| {
                [
                    rng.random_range(0.0..1.0),
                    rng.random_range(0.0..1.0),
                    rng.random_range(0.0..1.0),
                ]
            })
            .collect();
        let mask: Vec<bool> = (0..w * h).map(|k| k % 7 != 0).collect();
        let mut grad = vec![0.0f32; 3 * w * h];
        let base = photometric_loss(&rendered, &target, &mask, 0.2, &mut grad);
        assert!(base.ssim < 0.5 && base.l1 > 0.1, "{base:?}");
        let mut scratch = vec![0.0f32; 3 * w * h];
        let scale = grad.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
        for k in (0..w * h).step_by(11) {
            for c in 0..3 {
                let h_step = 1e-3f32;
                let mut plus = rendered.clone();
                let mut minus = rendered.clone();
                plus[k][c] += h_step;
                minus[k][c] -= h_step;
                let lp = photometric_loss(&plus, &target, &mask, 0.2, &mut scratch).total;
                let lm = photometric_loss(&minus, &target, &mask, 0.2, &mut scratch).total;
                let numeric = (lp - lm) / (2.0 * h_step as f64);
                let analytic = grad[3 * k + c] as f64;
                let err = (numeric - analytic).abs()
                    / numeric.abs().max(analytic.abs()).max(1e-2 * scale);
                assert!(
                    err < 2e-2,
                    "pixel {k} channel {c}: analytic {analytic} numeric {numeric}"
                );
            }
        }
        // A perfect render scores SSIM 1 and loss 0 on the mask.
        let perfect: Vec<[f32; 3]> = (0..w * h)
            .map(|k| [0, 1, 2].map(|c| target.data[3 * k + c] as f32 / 255.0))
            .collect();
        let p = photometric_loss(&perfect, &target, &mask, 0.2, &mut scratch);
        assert!(p.total.abs() < 1e-6 && (p.ssim - 1.0).abs() < 1e-6, "{p:?}");
    }
}
