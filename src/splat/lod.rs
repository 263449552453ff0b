//! A coarser stand-in for a submap, for renders at reduced size: the pose search scores
//! candidates at 1/8 of the image size, where a pixel 30 m away spans half a metre, yet a
//! render's cost is set by its Gaussians, not its pixels (docs/results.md). Gaussians
//! smaller than a cell whose side is what one pixel spans at their distance are merged,
//! cell by cell, into one Gaussian each that keeps their weighted mean, spread and colour
//! (the moment matching of hierarchical 3DGS, Kerbl et al. 2024); larger ones stay as they
//! are.

use std::collections::HashMap;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use super::cpu::DILATION;
use super::Gaussian;

/// How fine the stand-in must be, seen from around `centre` (horizontal distance): a cell
/// is what one pixel (`radians_per_px`) spans at the distance less `slack_m` (the renders'
/// cameras may stand that much nearer than the centre), and never less than at `near_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detail {
    pub centre: [f64; 2],
    pub radians_per_px: f64,
    pub slack_m: f64,
    pub near_m: f64,
}

impl Detail {
    /// The side of a cell at `distance`: the nearest cell's, `near_m` pixels' worth, times
    /// the largest power of two that keeps it within a pixel there (so that a cell's key is
    /// its level and its integer position).
    fn side(&self, distance: f64) -> f64 {
        let nearest = self.near_m * self.radians_per_px;
        let want = (distance - self.slack_m).max(self.near_m) * self.radians_per_px;
        nearest * 2f64.powi((want / nearest).log2().floor() as i32)
    }
}

/// The largest opacity a merged Gaussian is given (the renderer clamps alpha to 0.99).
const MAX_MERGED_OPACITY: f64 = 0.99;

/// A Gaussian's moments (metres), colour and opacity.
struct Moments {
    mean: Vector3<f64>,
    cov: Matrix3<f64>,
    colour: Vector3<f64>,
    opacity: f64,
    /// A stand-in for its area seen from anywhere, as the renderer draws it at the cell's
    /// size: the sum of its axes' pairwise products, each axis widened by the renderer's
    /// dilation of a pixel of that size.
    area: f64,
}

/// The area stand-in of axes `s` (metres), each widened by `dilation` (metres^2).
fn area_of(s: [f64; 3], dilation: f64) -> f64 {
    let s = s.map(|v| (v * v + dilation).sqrt());
    s[0] * s[1] + s[1] * s[2] + s[0] * s[2]
}

fn moments(g: &Gaussian, dilation: f64) -> Moments {
    let [w, x, y, z] = g.rotation.map(f64::from);
    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    let r = q.to_rotation_matrix().into_inner();
    let s = g.scale().map(f64::from);
    let cov = r
        * Matrix3::from_diagonal(&Vector3::new(s[0] * s[0], s[1] * s[1], s[2] * s[2]))
        * r.transpose();
    Moments {
        mean: Vector3::from(g.mean.map(f64::from)),
        cov,
        colour: Vector3::from(g.colour.map(f64::from)),
        opacity: g.opacity() as f64,
        area: area_of(s, dilation),
    }
}

/// One Gaussian for `members`: weighted by opacity times area, their mean, their spread
/// (each one's covariance plus its offset from the mean) and colour. Its opacity treats
/// each member as covering its share of the merged area: the transmittance is the product
/// of (1 - opacity_i) to the power area_i / area, so one member is itself and two side by
/// side, each half the area, keep their opacity.
fn merge(members: &[Moments], dilation: f64) -> Gaussian {
    // Positive: every opacity is, and the dilation keeps every area so.
    let weight: f64 = members
        .iter()
        .map(|m| m.opacity * m.area)
        .sum::<f64>()
        .max(1e-30);
    let w = |m: &Moments| m.opacity * m.area / weight;
    let mean: Vector3<f64> = members.iter().map(|m| m.mean * w(m)).sum();
    let colour: Vector3<f64> = members.iter().map(|m| m.colour * w(m)).sum();
    let cov: Matrix3<f64> = members
        .iter()
        .map(|m| {
            let d = m.mean - mean;
            (m.cov + d * d.transpose()) * w(m)
        })
        .sum();
    let eig = cov.symmetric_eigen();
    let scales = eig.eigenvalues.map(|l| l.max(1e-12).sqrt());
    let mut axes = eig.eigenvectors;
    if axes.determinant() < 0.0 {
        axes.set_column(2, &-axes.column(2));
    }
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(axes));
    let area = area_of([scales[0], scales[1], scales[2]], dilation);
    let log_t: f64 = members
        .iter()
        .map(|m| (1.0 - m.opacity).max(1e-6).ln() * m.area / area)
        .sum();
    let opacity = (1.0 - log_t.exp()).clamp(1e-4, MAX_MERGED_OPACITY);
    Gaussian {
        mean: [mean.x as f32, mean.y as f32, mean.z as f32],
        log_scale: [0, 1, 2].map(|i| scales[i].ln() as f32),
        rotation: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
        colour: [colour.x as f32, colour.y as f32, colour.z as f32],
        opacity_logit: (opacity / (1.0 - opacity)).ln() as f32,
    }
}

/// What goes out in a place of the stand-in: one Gaussian as it is, or a cell's merge.
enum Out {
    Kept(usize),
    Cell(usize),
}

/// The stand-in for `gaussians` at `detail`. A Gaussian at least its cell's side in every
/// axis, or alone in its cell, is kept bit for bit. The output keeps the input's order by
/// each cell's first member, so runs of it stay neighbours (the renderer culls runs,
/// `splat::blocks`).
pub fn coarsen(gaussians: &[Gaussian], detail: &Detail) -> Vec<Gaussian> {
    // The cells by (side, position), each cell's side and members, and the output's order.
    let mut cells: HashMap<(u64, [i64; 3]), usize> = HashMap::new();
    let mut groups: Vec<(f64, Vec<usize>)> = Vec::new();
    let mut order: Vec<Out> = Vec::with_capacity(gaussians.len());
    for (i, g) in gaussians.iter().enumerate() {
        let dx = g.mean[0] as f64 - detail.centre[0];
        let dy = g.mean[1] as f64 - detail.centre[1];
        let side = detail.side(dx.hypot(dy));
        let smallest = g.scale().into_iter().fold(f32::INFINITY, f32::min) as f64;
        if smallest >= side {
            order.push(Out::Kept(i));
            continue;
        }
        let key = (
            side.to_bits(),
            g.mean.map(|m| (m as f64 / side).floor() as i64),
        );
        let group = *cells.entry(key).or_insert_with(|| {
            groups.push((side, Vec::new()));
            order.push(Out::Cell(groups.len() - 1));
            groups.len() - 1
        });
        groups[group].1.push(i);
    }
    order
        .into_iter()
        .map(|o| match o {
            Out::Kept(i) => gaussians[i],
            Out::Cell(group) => {
                let (side, members) = &groups[group];
                if let [only] = members[..] {
                    return gaussians[only];
                }
                let dilation = DILATION * side * side;
                let members: Vec<Moments> = members
                    .iter()
                    .map(|&i| moments(&gaussians[i], dilation))
                    .collect();
                merge(&members, dilation)
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gaussian(mean: [f32; 3], scale: f32, opacity: f64, colour: [f32; 3]) -> Gaussian {
        Gaussian {
            mean,
            log_scale: [scale.ln(); 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            colour,
            opacity_logit: (opacity / (1.0 - opacity)).ln() as f32,
        }
    }

    fn detail() -> Detail {
        Detail {
            centre: [0.0, 0.0],
            radians_per_px: 0.01,
            slack_m: 0.0,
            near_m: 10.0,
        }
    }

    #[test]
    fn a_lone_or_large_gaussian_is_kept_bit_for_bit() {
        let lone = gaussian([50.0, 0.0, 1.0], 0.01, 0.5, [0.2, 0.4, 0.6]);
        let large = gaussian([50.1, 0.05, 1.0], 2.0, 0.5, [0.2, 0.4, 0.6]);
        let out = coarsen(&[lone, large], &detail());
        assert_eq!(out, vec![lone, large]);
    }

    #[test]
    fn merging_keeps_the_members_mean_spread_and_colour() {
        // Two equal Gaussians 0.2 m apart in x, 50 m out: cells of 0.4 m hold both.
        let a = gaussian([50.05, 0.1, 1.0], 0.02, 0.6, [1.0, 0.0, 0.0]);
        let b = gaussian([50.25, 0.1, 1.0], 0.02, 0.6, [0.0, 0.0, 1.0]);
        let out = coarsen(&[a, b], &detail());
        assert_eq!(out.len(), 1);
        let m = moments(&out[0], 0.0);
        assert!(
            (m.mean - Vector3::new(50.15, 0.1, 1.0)).norm() < 1e-5,
            "{}",
            m.mean
        );
        // Variance along x: each one's 0.02^2 plus its offset of 0.1 squared.
        let want_x = 0.02f64 * 0.02 + 0.01;
        assert!((m.cov[(0, 0)] - want_x).abs() < 1e-6, "{}", m.cov);
        assert!((m.cov[(1, 1)] - 0.0004).abs() < 1e-6, "{}", m.cov);
        assert!(m.cov[(0, 1)].abs() < 1e-7);
        assert!((m.colour - Vector3::new(0.5, 0.0, 0.5)).norm() < 1e-6);
        // A cell is a pixel: both are drawn dilated to about half a pixel each, so they
        // overlap nearly whole, more opaque than either, less than the two stacked.
        assert!(m.opacity > 0.6 && m.opacity < 0.84, "{}", m.opacity);
    }

    #[test]
    fn two_copies_in_one_place_are_as_opaque_as_both_together() {
        let a = gaussian([50.05, 0.1, 1.0], 0.02, 0.5, [0.3; 3]);
        let out = coarsen(&[a, a], &detail());
        assert_eq!(out.len(), 1);
        assert!(
            (out[0].opacity() - 0.75).abs() < 1e-4,
            "{}",
            out[0].opacity()
        );
    }

    #[test]
    fn cells_grow_with_distance_so_far_gaussians_merge_and_near_ones_do_not() {
        // Pairs 2 cm apart, 80 m out (cells of 0.64 m: every pair merges, and pairs 1.6 m
        // apart stay apart) and 2 m out (cells of 0.02 m: the pair's members fall apart).
        let d = Detail {
            near_m: 2.0,
            ..detail()
        };
        let pairs = |x: f32, spacing: f32| -> Vec<Gaussian> {
            (0..20)
                .flat_map(|k| {
                    let y = k as f32 * spacing;
                    [0.01, 0.03].map(|o| gaussian([x, y + o, 0.0], 0.005, 0.5, [0.5; 3]))
                })
                .collect()
        };
        assert_eq!(coarsen(&pairs(80.1, 1.6), &d).len(), 20);
        assert_eq!(coarsen(&pairs(2.0, 0.1), &d).len(), 40);
    }
}
