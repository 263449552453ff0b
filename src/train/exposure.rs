//! Per-image exposure compensation: each training image sees the map's colour `c` as
//! `gain ⊙ c + bias` (one gain and one offset per channel), learned beside the map and left
//! out when the map is rendered. A camera with auto exposure and white balance (the Kinect
//! of 7-Scenes) changes both from frame to frame; without them the map bakes each frame's
//! exposure into the Gaussians that frame sees most, as floaters and colour casts.

/// Adam's rate for the gains and offsets: a few tens of visits per image move them by tenths.
const LEARNING_RATE: f32 = 5e-3;
/// Pull towards no change (gain 1, offset 0), per unit of loss: the map's own colour and
/// every image's gain are otherwise free to trade against each other.
const PRIOR_WEIGHT: f32 = 1e-2;
const BETA1: f32 = 0.9;
const BETA2: f32 = 0.999;
const EPS: f32 = 1e-8;

/// One training image's colour response and its optimiser state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exposure {
    pub gain: [f32; 3],
    pub bias: [f32; 3],
    moment1: [f32; 6],
    moment2: [f32; 6],
    steps: i32,
}

impl Default for Exposure {
    fn default() -> Self {
        Exposure {
            gain: [1.0; 3],
            bias: [0.0; 3],
            moment1: [0.0; 6],
            moment2: [0.0; 6],
            steps: 0,
        }
    }
}

impl Exposure {
    /// The render as this image's camera would have recorded it.
    pub fn apply(&self, colour: &[[f32; 3]]) -> Vec<[f32; 3]> {
        colour
            .iter()
            .map(|c| [0, 1, 2].map(|k| self.gain[k] * c[k] + self.bias[k]))
            .collect()
    }

    /// Back through [`Exposure::apply`]: `d_colour` holds the loss's gradient with respect
    /// to the exposed colour (3 per pixel) and is turned into the gradient with respect to
    /// the render `colour`; returns the gradient of the gains then the offsets.
    pub fn backward(&self, colour: &[[f32; 3]], d_colour: &mut [f32]) -> [f32; 6] {
        let mut g = [0.0f64; 6];
        for (c, d) in colour.iter().zip(d_colour.chunks_exact_mut(3)) {
            for k in 0..3 {
                g[k] += (d[k] * c[k]) as f64;
                g[3 + k] += d[k] as f64;
                d[k] *= self.gain[k];
            }
        }
        g.map(|v| v as f32)
    }

    /// One Adam step on the gradient of [`Exposure::backward`], with the prior's pull.
    pub fn step(&mut self, grad: [f32; 6]) {
        self.steps += 1;
        let (b1, b2) = (1.0 - BETA1.powi(self.steps), 1.0 - BETA2.powi(self.steps));
        for (k, grad_k) in grad.iter().enumerate() {
            let (value, rest) = if k < 3 {
                (&mut self.gain[k], 1.0)
            } else {
                (&mut self.bias[k - 3], 0.0)
            };
            let g = grad_k + PRIOR_WEIGHT * (*value - rest);
            self.moment1[k] = BETA1 * self.moment1[k] + (1.0 - BETA1) * g;
            self.moment2[k] = BETA2 * self.moment2[k] + (1.0 - BETA2) * g * g;
            *value -=
                LEARNING_RATE * (self.moment1[k] / b1) / ((self.moment2[k] / b2).sqrt() + EPS);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::image::RgbImage;
    use crate::train::loss::{photometric_loss, random_image};
    use rand::{Rng, SeedableRng};

    fn scene(seed: u64, w: usize, h: usize) -> (Vec<[f32; 3]>, RgbImage) {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let colour: Vec<[f32; 3]> = (0..w * h)
            .map(|_| [0; 3].map(|_: i32| rng.random_range(0.1f32..0.8)))
            .collect();
        let target = random_image(&mut rng, w, h);
        (colour, target)
    }

    #[test]
    fn the_gradients_of_gain_offset_and_colour_match_finite_differences() {
        let (w, h) = (13usize, 11usize);
        let (colour, target) = scene(5, w, h);
        let mask = vec![true; w * h];
        // SSIM alone: L1's kinks would make the differences of a shared offset jump.
        let lambda = 1.0;
        let e = Exposure {
            gain: [1.2, 0.9, 1.05],
            bias: [0.03, -0.02, 0.01],
            ..Exposure::default()
        };
        let loss = |e: &Exposure, c: &[[f32; 3]]| {
            let mut scratch = vec![0.0f32; 3 * w * h];
            photometric_loss(&e.apply(c), &target, &mask, lambda, &mut scratch).total
        };
        let mut d = vec![0.0f32; 3 * w * h];
        photometric_loss(&e.apply(&colour), &target, &mask, lambda, &mut d);
        let g = e.backward(&colour, &mut d);
        let step = 1e-3f32;
        for (k, analytic) in g.iter().enumerate() {
            let (mut plus, mut minus) = (e, e);
            if k < 3 {
                plus.gain[k] += step;
                minus.gain[k] -= step;
            } else {
                plus.bias[k - 3] += step;
                minus.bias[k - 3] -= step;
            }
            let numeric = (loss(&plus, &colour) - loss(&minus, &colour)) / (2.0 * step as f64);
            assert!(
                (numeric - *analytic as f64).abs() < 2e-2 * numeric.abs().max(1e-2),
                "parameter {k}: analytic {analytic} numeric {numeric}"
            );
        }
        for px in [0usize, 40, 100] {
            for c in 0..3 {
                let (mut plus, mut minus) = (colour.clone(), colour.clone());
                plus[px][c] += step;
                minus[px][c] -= step;
                let numeric = (loss(&e, &plus) - loss(&e, &minus)) / (2.0 * step as f64);
                let analytic = d[3 * px + c] as f64;
                assert!(
                    (numeric - analytic).abs() < 2e-2 * numeric.abs().max(1e-3),
                    "pixel {px} channel {c}: analytic {analytic} numeric {numeric}"
                );
            }
        }
    }

    #[test]
    fn steps_recover_an_image_taken_at_another_exposure() {
        // The target is the render itself, brighter in red and darker in blue.
        let (w, h) = (24usize, 16usize);
        let (colour, _) = scene(9, w, h);
        let truth = Exposure {
            gain: [1.15, 1.0, 0.85],
            bias: [0.0, 0.02, 0.0],
            ..Exposure::default()
        };
        let seen = truth.apply(&colour);
        let target = RgbImage {
            width: w as u32,
            height: h as u32,
            data: seen
                .iter()
                .flat_map(|c| c.map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8))
                .collect(),
        };
        let mask = vec![true; w * h];
        let mut e = Exposure::default();
        let mut d = vec![0.0f32; 3 * w * h];
        let start = photometric_loss(&e.apply(&colour), &target, &mask, 0.2, &mut d).total;
        for _ in 0..300 {
            photometric_loss(&e.apply(&colour), &target, &mask, 0.2, &mut d);
            let g = e.backward(&colour, &mut d);
            e.step(g);
        }
        let end = photometric_loss(&e.apply(&colour), &target, &mask, 0.2, &mut d).total;
        assert!(end < 0.3 * start, "loss {start} -> {end}");
        assert!(
            (e.gain[0] - 1.15).abs() < 0.05 && (e.gain[2] - 0.85).abs() < 0.05,
            "{e:?}"
        );
    }
}
