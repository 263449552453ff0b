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

/// `rendered` seen through the exposure that fits `real` best over the kept pixels: per
/// channel the gain and offset of least squares (what training learns for each of its
/// images, `train::exposure`, and leaves out of the map). A held-out image's own exposure
/// is unknown to the map; its PSNR after this fit is the map's, not the camera's.
pub fn with_fitted_exposure(
    rendered: &[[f32; 3]],
    real: &RgbImage,
    keep: impl Fn(usize) -> bool,
) -> Vec<[f32; 3]> {
    let mut fit = [(1.0f64, 0.0f64); 3];
    for (ch, f) in fit.iter_mut().enumerate() {
        let (mut n, mut sx, mut sy, mut sxx, mut sxy) = (0.0f64, 0.0, 0.0, 0.0, 0.0);
        for (k, c) in rendered.iter().enumerate() {
            if !keep(k) {
                continue;
            }
            let (x, y) = (c[ch] as f64, real.data[3 * k + ch] as f64 / 255.0);
            n += 1.0;
            sx += x;
            sy += y;
            sxx += x * x;
            sxy += x * y;
        }
        let var = sxx - sx * sx / n.max(1.0);
        if n > 1.0 && var > 1e-12 {
            let gain = (sxy - sx * sy / n) / var;
            *f = (gain, (sy - gain * sx) / n);
        }
    }
    rendered
        .iter()
        .map(|c| std::array::from_fn(|ch| (fit[ch].0 * c[ch] as f64 + fit[ch].1) as f32))
        .collect()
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
    fn the_fitted_exposure_undoes_a_gain_and_an_offset_and_leaves_the_rest() {
        // The real image is the render at gain 0.5 and offset 0.3 in red only, but for pixel
        // 3, which differs in a way no exposure explains.
        let rendered: Vec<[f32; 3]> = (0..6).map(|k| [0.1 * k as f32 + 0.1; 3]).collect();
        let mut data: Vec<u8> = rendered
            .iter()
            .flat_map(|c| {
                [
                    ((0.5 * c[0] + 0.3) * 255.0).round() as u8,
                    (c[1] * 255.0).round() as u8,
                    (c[2] * 255.0).round() as u8,
                ]
            })
            .collect();
        let real = RgbImage {
            width: 6,
            height: 1,
            data: data.clone(),
        };
        let fitted = with_fitted_exposure(&rendered, &real, |_| true);
        assert!(psnr(&fitted, &real, |_| true).unwrap() > 45.0);
        assert!(psnr(&rendered, &real, |_| true).unwrap() < 30.0);
        data[3 * 3 + 1] = 250;
        let real = RgbImage {
            width: 6,
            height: 1,
            data,
        };
        let fitted = with_fitted_exposure(&rendered, &real, |k| k != 3);
        // Green's fit is the identity but for the 8-bit rounding; pixel 3 pulls nothing.
        assert!(
            (fitted[3][1] - rendered[3][1]).abs() < 5e-3,
            "{:?}",
            fitted[3]
        );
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
