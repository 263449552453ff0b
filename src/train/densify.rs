//! Densification as in the 3DGS paper: Gaussians whose view-space positional gradient stays
//! large are under-fitting a region, so the small ones are cloned and the large ones split
//! in two; the nearly transparent and the huge are pruned; the opacities are reset now and
//! then so that floaters must earn their place again. The set never grows past the
//! renderer's capacity: when it would, the largest gradients are served first.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::splat::gaussian::{sigmoid, Gaussian, PARAMS};

#[derive(Debug, Clone)]
pub struct DensifyConfig {
    /// Densify every `every` iterations from `start` until `stop`.
    pub start: u32,
    pub stop: u32,
    pub every: u32,
    /// Mean norm of the positional gradient in normalised device coordinates (pixels times
    /// half the image size, as 3DGS measures it) above which a Gaussian densifies.
    pub grad_threshold: f32,
    /// A Gaussian larger than this fraction of the scene extent is split, a smaller one cloned.
    pub percent_dense: f32,
    /// Prune below this opacity.
    pub min_opacity: f32,
    /// Prune Gaussians larger than this fraction of the scene extent.
    pub max_scale: f32,
    /// Reset every opacity to at most `reset_opacity` this often (0: never).
    pub reset_every: u32,
    pub reset_opacity: f32,
}

impl Default for DensifyConfig {
    fn default() -> Self {
        DensifyConfig {
            start: 300,
            stop: 15_000,
            every: 100,
            grad_threshold: 2e-4,
            percent_dense: 0.01,
            min_opacity: 0.005,
            max_scale: 0.1,
            reset_every: 3000,
            reset_opacity: 0.01,
        }
    }
}

impl DensifyConfig {
    pub fn densifies_at(&self, it: u32) -> bool {
        it >= self.start && it < self.stop && self.every > 0 && it % self.every == 0
    }

    pub fn resets_at(&self, it: u32) -> bool {
        self.reset_every > 0 && it > 0 && it < self.stop && it % self.reset_every == 0
    }
}

/// The positional gradient accumulated over the views each Gaussian was seen in.
#[derive(Debug, Clone, Default)]
pub struct DensifyStats {
    pub grad_sum: Vec<f32>,
    pub seen: Vec<u32>,
}

impl DensifyStats {
    pub fn new(n: usize) -> DensifyStats {
        DensifyStats {
            grad_sum: vec![0.0; n],
            seen: vec![0; n],
        }
    }

    /// Adds one view: the gradient by each Gaussian's 2D mean in pixels, and whether it was
    /// in view (projected with a footprint).
    pub fn add_view(&mut self, mean_grad: &[[f32; 2]], visible: &[bool], width: u32, height: u32) {
        let (sx, sy) = (0.5 * width as f32, 0.5 * height as f32);
        for (i, (g, &v)) in mean_grad.iter().zip(visible).enumerate() {
            if v {
                self.grad_sum[i] += (g[0] * sx).hypot(g[1] * sy);
                self.seen[i] += 1;
            }
        }
    }

    pub fn mean(&self, i: usize) -> f32 {
        if self.seen[i] == 0 {
            0.0
        } else {
            self.grad_sum[i] / self.seen[i] as f32
        }
    }
}

/// Adam's two moments, laid out like the Gaussians (14 floats each).
pub type Moments = Vec<[f32; PARAMS]>;

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DensifyReport {
    pub cloned: usize,
    pub split: usize,
    pub pruned: usize,
    /// Gaussians that would have densified had the capacity allowed.
    pub refused: usize,
}

fn max_scale(g: &Gaussian) -> f32 {
    g.scale().into_iter().fold(0.0, f32::max)
}

/// One densification step over `gaussians` and their moments (kept for the survivors, zero
/// for the new) and tags (a new Gaussian inherits its parent's); `extent` is the radius of
/// the training cameras around their centre.
#[allow(clippy::too_many_arguments)]
pub fn densify(
    gaussians: &mut Vec<Gaussian>,
    moments: &mut [&mut Moments; 2],
    tags: &mut Vec<u32>,
    stats: &DensifyStats,
    cfg: &DensifyConfig,
    extent: f32,
    capacity: usize,
    rng: &mut impl Rng,
) -> DensifyReport {
    let mut report = DensifyReport::default();
    let big = cfg.percent_dense * extent;
    // Prune first: what goes frees room for what grows.
    let keep: Vec<bool> = gaussians
        .iter()
        .map(|g| g.opacity() >= cfg.min_opacity && max_scale(g) <= cfg.max_scale * extent)
        .collect();
    let mut order: Vec<usize> = (0..gaussians.len())
        .filter(|&i| keep[i] && stats.mean(i) > cfg.grad_threshold)
        .collect();
    order.sort_by(|&a, &b| stats.mean(b).total_cmp(&stats.mean(a)).then(a.cmp(&b)));
    let mut count = keep.iter().filter(|&&k| k).count();
    report.pruned = gaussians.len() - count;
    // Each clone adds one; each split turns one into two.
    let mut grow = vec![false; gaussians.len()];
    for &i in &order {
        if count < capacity {
            grow[i] = true;
            count += 1;
        } else {
            report.refused += 1;
        }
    }
    let zero = [0.0f32; PARAMS];
    let (mut out, mut m1, mut m2) = (Vec::with_capacity(count), Vec::new(), Vec::new());
    let mut out_tags = Vec::with_capacity(count);
    let mut new = Vec::new();
    for (i, g) in gaussians.iter().enumerate() {
        if !keep[i] {
            continue;
        }
        if !grow[i] || max_scale(g) <= big {
            out.push(*g);
            m1.push(moments[0][i]);
            m2.push(moments[1][i]);
            out_tags.push(tags[i]);
        }
        if !grow[i] {
            continue;
        }
        if max_scale(g) <= big {
            report.cloned += 1;
            new.push((*g, tags[i]));
        } else {
            report.split += 1;
            new.extend(split(g, rng).map(|h| (h, tags[i])));
        }
    }
    for (g, tag) in new {
        out.push(g);
        m1.push(zero);
        m2.push(zero);
        out_tags.push(tag);
    }
    *gaussians = out;
    *moments[0] = m1;
    *moments[1] = m2;
    *tags = out_tags;
    report
}

/// Two Gaussians drawn from `g`'s own distribution, each 1/1.6 its size (the paper's factor).
fn split(g: &Gaussian, rng: &mut impl Rng) -> [Gaussian; 2] {
    let [w, x, y, z] = g.rotation.map(|v| v as f64);
    let q = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
    let s = g.scale().map(|v| v as f64);
    let mean = Vector3::new(g.mean[0] as f64, g.mean[1] as f64, g.mean[2] as f64);
    let shrink = (1.6f32).ln();
    [0, 1].map(|_| {
        let mut normal = || -> f64 { StandardNormal.sample(rng) };
        let local = Vector3::new(s[0] * normal(), s[1] * normal(), s[2] * normal());
        let p = mean + q * local;
        Gaussian {
            mean: [p.x as f32, p.y as f32, p.z as f32],
            log_scale: g.log_scale.map(|v| v - shrink),
            ..*g
        }
    })
}

/// Lowers every opacity above `max` to `max`.
pub fn reset_opacity(gaussians: &mut [Gaussian], max: f32) {
    let logit = (max / (1.0 - max)).ln();
    for g in gaussians {
        if sigmoid(g.opacity_logit as f64) > max as f64 {
            g.opacity_logit = logit;
        }
    }
}

/// The radius of the camera centres around their mean, times 1.1 (as 3DGS).
pub fn camera_extent(centres: &[Vector3<f64>]) -> f32 {
    if centres.is_empty() {
        return 1.0;
    }
    let c = centres.iter().sum::<Vector3<f64>>() / centres.len() as f64;
    let r = centres.iter().map(|p| (p - c).norm()).fold(0.0, f64::max);
    (1.1 * r).max(1e-3) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn gaussian(x: f32, log_scale: f32, opacity: f32) -> Gaussian {
        Gaussian {
            mean: [x, 0.0, 5.0],
            log_scale: [log_scale; 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            colour: [0.5; 3],
            opacity_logit: (opacity / (1.0 - opacity)).ln(),
        }
    }

    fn run(gs: &mut Vec<Gaussian>, grads: &[f32], capacity: usize) -> DensifyReport {
        let n = gs.len();
        let mut stats = DensifyStats::new(n);
        let g: Vec<[f32; 2]> = grads.iter().map(|&v| [v / 50.0, 0.0]).collect();
        stats.add_view(&g, &vec![true; n], 100, 100);
        let (mut m1, mut m2): (Moments, Moments) = (
            (0..n).map(|i| [i as f32 + 1.0; PARAMS]).collect(),
            vec![[1.0; PARAMS]; n],
        );
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let mut tags: Vec<u32> = (0..n as u32).collect();
        let r = densify(
            gs,
            &mut [&mut m1, &mut m2],
            &mut tags,
            &stats,
            &DensifyConfig::default(),
            10.0,
            capacity,
            &mut rng,
        );
        assert_eq!(m1.len(), gs.len());
        assert_eq!(m2.len(), gs.len());
        // Every Gaussian carries the tag of the one it came from.
        assert_eq!(tags.len(), gs.len());
        for (g, &t) in gs.iter().zip(&tags) {
            assert!((g.mean[0] - t as f32).abs() < 1.0, "{g:?} tagged {t}");
        }
        // Survivors keep their moments, the new start from zero.
        assert_eq!(m1[0][0], 1.0);
        assert!(m1
            .iter()
            .rev()
            .take(r.cloned + 2 * r.split)
            .all(|m| m[0] == 0.0));
        r
    }

    #[test]
    fn clones_small_splits_large_prunes_transparent() {
        // Threshold 2e-4 NDC; extent 10 m, percent_dense 0.01: split above 0.1 m.
        let mut gs = vec![
            gaussian(0.0, (0.05f32).ln(), 0.5), // small, large gradient: cloned
            gaussian(1.0, (0.5f32).ln(), 0.5),  // large, large gradient: split
            gaussian(2.0, (0.05f32).ln(), 0.5), // small gradient: kept as it is
            gaussian(3.0, (0.05f32).ln(), 0.001), // transparent: pruned
            gaussian(4.0, (2.0f32).ln(), 0.5),  // larger than a tenth of the extent: pruned
        ];
        let before = gs[1];
        let r = run(&mut gs, &[1e-3, 1e-3, 1e-5, 1e-3, 1e-3], 100);
        assert_eq!(
            r,
            DensifyReport {
                cloned: 1,
                split: 1,
                pruned: 2,
                refused: 0
            }
        );
        assert_eq!(gs.len(), 5); // 0, 2, clone of 0, two halves of 1
        let halves = &gs[3..];
        for h in halves {
            assert!((h.scale()[0] - before.scale()[0] / 1.6).abs() < 1e-5);
        }
        assert_ne!(halves[0].mean, halves[1].mean);
    }

    #[test]
    fn capacity_serves_the_largest_gradients_first() {
        let mut gs: Vec<Gaussian> = (0..4)
            .map(|i| gaussian(i as f32, (0.05f32).ln(), 0.5))
            .collect();
        let r = run(&mut gs, &[1e-3, 4e-3, 2e-3, 3e-3], 6);
        assert_eq!(r.cloned, 2);
        assert_eq!(r.refused, 2);
        assert_eq!(gs.len(), 6);
        // The clones are of Gaussians 1 and 3 (the two largest gradients).
        assert_eq!(gs[4].mean[0], 1.0);
        assert_eq!(gs[5].mean[0], 3.0);
    }

    #[test]
    fn opacity_reset_lowers_only_the_opaque() {
        let mut gs = vec![gaussian(0.0, -2.0, 0.9), gaussian(0.0, -2.0, 0.004)];
        reset_opacity(&mut gs, 0.01);
        assert!((gs[0].opacity() - 0.01).abs() < 1e-6);
        assert!((gs[1].opacity() - 0.004).abs() < 1e-6);
    }
}
