//! The range-sensor depth loss of training: the rendered depth against the LiDAR (or RGB-D
//! depth) of the same frame, at the pixels the sensor hit. The photometric losses fit what
//! a view looks like; a surface may drift along its own rays and still look right from the
//! training drive, and then it renders in the wrong place from a lane the drive never took.
//! The sensor's range pins it.
//!
//! The residual is relative, `(D/α - z) / z` with the normalised depth `D/α`, under a Huber
//! penalty (quadratic within `HUBER`, linear beyond, so that a sensor point on a pole's edge
//! that the render puts on the wall behind pulls no harder than one a little off). As in the
//! reprojection loss the gradient flows through the un-normalised depth `D = Σ z α T` only,
//! alpha held fixed: through alpha it could fit the depth by making a surface transparent.

/// Relative depth error at which the penalty turns from quadratic to linear (5%: the demo
/// map's median error before this loss).
pub const HUBER: f64 = 0.05;

// Rendered pixels with less alpha than the reprojection loss's threshold carry no surface
// to score here either.
use super::reproj::MIN_ALPHA;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthLossValue {
    /// Mean Huber penalty over the scored pixels.
    pub loss: f64,
    /// Sensor pixels that fell on rendered surface and were scored.
    pub pixels: usize,
}

fn huber(r: f64) -> (f64, f64) {
    if r.abs() <= HUBER {
        (0.5 * r * r / HUBER, r / HUBER)
    } else {
        (r.abs() - 0.5 * HUBER, r.signum())
    }
}

/// The loss of the rendered `depth` (un-normalised, `Σ z α T`) and `alpha` against the
/// sensor's `measured` depths (pixel index, metres along the camera's z). Adds its
/// gradient with respect to `depth`, times `weight`, to `d_depth`.
pub fn depth_loss(
    depth: &[f32],
    alpha: &[f32],
    measured: &[(usize, f32)],
    weight: f64,
    d_depth: &mut [f32],
) -> DepthLossValue {
    let used: Vec<(usize, f64, f64)> = measured
        .iter()
        .filter(|&&(k, z)| z > 0.0 && k < depth.len() && alpha[k] >= MIN_ALPHA)
        .map(|&(k, z)| (k, z as f64, alpha[k] as f64))
        .collect();
    if used.is_empty() {
        return DepthLossValue {
            loss: 0.0,
            pixels: 0,
        };
    }
    let n = used.len() as f64;
    let mut loss = 0.0;
    for (k, z, a) in used {
        let r = (depth[k] as f64 / a - z) / z;
        let (value, slope) = huber(r);
        loss += value;
        d_depth[k] += (weight * slope / (a * z * n)) as f32;
    }
    DepthLossValue {
        loss: loss / n,
        pixels: n as usize,
    }
}

/// Sensor depths (metres along the camera's z) at their pixels (x, y) of a `width` x
/// `height` image, reduced to one per pixel, the nearest: behind a pole the wall's return
/// falls on the same pixel, and the render shows the pole.
pub fn nearest_per_pixel(
    width: u32,
    points: impl Iterator<Item = (u32, u32, f32)>,
) -> Vec<(usize, f32)> {
    let mut by_pixel: Vec<(usize, f32)> = points
        .filter(|&(x, _, z)| x < width && z > 0.0 && z.is_finite())
        .map(|(x, y, z)| ((y * width + x) as usize, z))
        .collect();
    by_pixel.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
    by_pixel.dedup_by_key(|p| p.0);
    by_pixel
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sensors_depth_scores_zero_and_a_wrong_one_does_not() {
        let alpha = vec![0.8f32; 4];
        let measured = [(0, 5.0f32), (1, 10.0), (3, 20.0)];
        let right: Vec<f32> = [5.0f32, 10.0, 1.0, 20.0].iter().map(|z| z * 0.8).collect();
        let mut g = vec![0.0; 4];
        let v = depth_loss(&right, &alpha, &measured, 1.0, &mut g);
        assert_eq!(v.pixels, 3);
        assert!(v.loss < 1e-9, "{v:?}");
        assert!(g.iter().all(|x| x.abs() < 1e-6), "{g:?}");
        // 10% too far everywhere: linear part of the penalty, 0.1 - 0.025.
        let far: Vec<f32> = right.iter().map(|d| d * 1.1).collect();
        let v = depth_loss(&far, &alpha, &measured, 1.0, &mut g);
        assert!((v.loss - 0.075).abs() < 1e-6, "{v:?}");
        // Too far: the gradient lowers the depth; the unmeasured pixel is left alone.
        assert!(
            g[0] > 0.0 && g[1] > 0.0 && g[3] > 0.0 && g[2] == 0.0,
            "{g:?}"
        );
    }

    #[test]
    fn transparent_pixels_are_not_scored() {
        let mut g = vec![0.0; 2];
        let v = depth_loss(&[1.0, 0.1], &[1.0, 0.1], &[(1, 3.0)], 1.0, &mut g);
        assert_eq!(v.pixels, 0);
        assert_eq!(g, vec![0.0, 0.0]);
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let n = 40;
        let alpha: Vec<f32> = (0..n).map(|k| 0.6 + (k % 5) as f32 * 0.08).collect();
        // Errors from -15% to +15%: both sides of the Huber knee.
        let measured: Vec<(usize, f32)> = (0..n).map(|k| (k, 4.0 + k as f32 * 0.5)).collect();
        let depth: Vec<f32> = (0..n)
            .map(|k| measured[k].1 * alpha[k] * (0.85 + 0.3 * k as f32 / n as f32))
            .collect();
        let eval = |d: &[f32]| {
            let mut g = vec![0.0; n];
            (depth_loss(d, &alpha, &measured, 2.0, &mut g).loss, g)
        };
        let (_, g) = eval(&depth);
        for k in 0..n {
            let h = 1e-3f32;
            let (mut dp, mut dm) = (depth.clone(), depth.clone());
            dp[k] += h;
            dm[k] -= h;
            let numeric = 2.0 * (eval(&dp).0 - eval(&dm).0) / (2.0 * h as f64);
            let analytic = g[k] as f64;
            assert!(
                (numeric - analytic).abs() <= 2e-2 * analytic.abs().max(1e-4),
                "pixel {k}: analytic {analytic}, numeric {numeric}"
            );
        }
    }

    #[test]
    fn one_depth_per_pixel_the_nearest() {
        let pts = [
            (1, 0, 9.0f32),
            (1, 0, 4.0),
            (0, 1, 2.0),
            (5, 0, 1.0),
            (0, 0, -1.0),
        ];
        let d = nearest_per_pixel(3, pts.into_iter());
        assert_eq!(d, vec![(1, 4.0), (3, 2.0)]);
    }
}
