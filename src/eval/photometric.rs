//! How well a render matches a real frame: PSNR over chosen pixels, and the rendered depth
//! against the range sensor's.

use crate::data::image::RgbImage;

/// PSNR (dB) of `rendered` (linear [0, 1] colour) against the 8-bit `real`, over the pixels
/// for which `keep(pixel index)` holds. `None` when no pixel is kept.
pub fn psnr(rendered: &[[f32; 3]], real: &RgbImage, keep: impl Fn(usize) -> bool) -> Option<f64> {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (k, c) in rendered.iter().enumerate() {
        if !keep(k) {
            continue;
        }
        for (v, &r) in c.iter().zip(&real.data[3 * k..3 * k + 3]) {
            let d = v.clamp(0.0, 1.0) as f64 - r as f64 / 255.0;
            sum += d * d;
        }
        n += 3;
    }
    if n == 0 {
        return None;
    }
    let mse = (sum / n as f64).max(1e-12);
    Some(10.0 * (1.0 / mse).log10())
}

/// Median of |rendered - measured| / measured over `(pixel, measured depth)` pairs, where the
/// render covers the pixel (alpha above one half; depth normalised by alpha).
pub fn median_depth_error(depth: &[f32], alpha: &[f32], measured: &[(usize, f32)]) -> Option<f64> {
    let mut errs: Vec<f64> = measured
        .iter()
        .filter(|(k, z)| *z > 0.0 && alpha[*k] > 0.5)
        .map(|&(k, z)| ((depth[k] / alpha[k]) as f64 - z as f64).abs() / z as f64)
        .collect();
    if errs.is_empty() {
        return None;
    }
    errs.sort_by(f64::total_cmp);
    Some(errs[errs.len() / 2])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn psnr_of_a_known_error() {
        let real = RgbImage {
            width: 2,
            height: 1,
            data: vec![0, 0, 0, 255, 255, 255],
        };
        let rendered = vec![[0.1f32; 3], [1.0; 3]];
        // Error 0.1 on half the samples: MSE 0.005, PSNR 23.01 dB.
        let p = psnr(&rendered, &real, |_| true).unwrap();
        assert!((p - 23.0103).abs() < 1e-3, "{p}");
        assert!(psnr(&rendered, &real, |k| k == 1).unwrap() > 100.0);
        assert!(psnr(&rendered, &real, |_| false).is_none());
    }

    #[test]
    fn median_depth_error_skips_uncovered_pixels() {
        let depth = [2.2f32, 0.0, 4.0];
        let alpha = [1.0f32, 0.0, 1.0];
        let e = median_depth_error(&depth, &alpha, &[(0, 2.0), (1, 3.0), (2, 4.0)]).unwrap();
        // Errors 0.1 and 0.0: the median of two is the upper one.
        assert!((e - 0.1).abs() < 1e-6, "{e}");
    }
}
