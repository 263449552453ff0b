//! Initial Gaussians from the coloured cloud: one per point, scaled by the mean distance to
//! its three nearest neighbours, as the 3DGS paper initialises from SfM points.
//!
//! A LiDAR cloud is mostly surfaces seen at grazing angles (the road, facades along the
//! street), and an isotropic Gaussian there pokes out of its surface by its scale: a ray
//! at a few degrees to the road crosses that layer for metres before it reaches the road,
//! and the blend of what it crosses renders the road short (about 5% at 7 m). So where the
//! neighbourhood is planar the Gaussian is flattened into a disc in the plane: its scale
//! along the normal is `flatness` times the in-plane scale. `flatness` 1 is the paper's
//! isotropic initialisation.

use kiddo::{KdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use super::cloud::ColouredPoint;
use crate::splat::Gaussian;

/// Neighbours that decide whether a point lies on a plane, and which.
const PLANE_NEIGHBOURS: usize = 12;
/// Planar when the variance along the normal is below this fraction of the next one.
const PLANARITY: f64 = 0.1;

/// How the initial Gaussians are shaped.
#[derive(Debug, Clone, Copy)]
pub struct InitConfig {
    /// The initial opacity (the 3DGS paper uses 0.1 before training).
    pub opacity: f64,
    /// Scale along a planar neighbourhood's normal over the in-plane scale (1: isotropic).
    pub flatness: f64,
}

impl Default for InitConfig {
    fn default() -> Self {
        InitConfig {
            opacity: 0.1,
            flatness: 1.0,
        }
    }
}

pub fn gaussians_from_points(points: &[ColouredPoint], cfg: &InitConfig) -> Vec<Gaussian> {
    let mut tree: KdTree<f32, 3> = KdTree::with_capacity(points.len().max(1));
    for (i, p) in points.iter().enumerate() {
        tree.add(&p.position, i as u64);
    }
    let opacity = cfg.opacity.clamp(1e-4, 1.0 - 1e-4);
    let logit = (opacity / (1.0 - opacity)).ln() as f32;
    let flatten = cfg.flatness < 1.0;
    points
        .iter()
        .map(|p| {
            // The point itself comes first at distance 0.
            let k = if flatten { PLANE_NEIGHBOURS + 1 } else { 4 };
            let near = tree.nearest_n::<SquaredEuclidean>(&p.position, k);
            let others: Vec<f32> = near
                .iter()
                .filter(|n| n.distance > 0.0)
                .map(|n| n.distance.sqrt())
                .take(3)
                .collect();
            let mean = if others.is_empty() {
                0.05
            } else {
                others.iter().sum::<f32>() / others.len() as f32
            };
            // Isolated points would otherwise grow into blobs that veil whole views.
            let s = mean.clamp(0.005, 0.3);
            let plane = if flatten {
                let neighbours: Vec<[f32; 3]> = near
                    .iter()
                    .map(|n| points[n.item as usize].position)
                    .collect();
                plane_frame(&neighbours)
            } else {
                None
            };
            let (log_scale, rotation) = match plane {
                Some(q) => {
                    let n = (s as f64 * cfg.flatness.max(0.01)) as f32;
                    (
                        [n.ln(), s.ln(), s.ln()],
                        [q.w, q.i, q.j, q.k].map(|v| v as f32),
                    )
                }
                None => ([s.ln(); 3], [1.0, 0.0, 0.0, 0.0]),
            };
            Gaussian {
                mean: p.position,
                log_scale,
                rotation,
                colour: p.colour,
                opacity_logit: logit,
            }
        })
        .collect()
}

/// The rotation whose first axis is the normal of a planar neighbourhood, or `None` when the
/// points are too few or not planar.
fn plane_frame(points: &[[f32; 3]]) -> Option<UnitQuaternion<f64>> {
    if points.len() < 4 {
        return None;
    }
    let v: Vec<Vector3<f64>> = points
        .iter()
        .map(|p| Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect();
    let centre = v.iter().sum::<Vector3<f64>>() / v.len() as f64;
    let cov = v
        .iter()
        .map(|p| (p - centre) * (p - centre).transpose())
        .sum::<Matrix3<f64>>()
        / v.len() as f64;
    let eig = cov.symmetric_eigen();
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let (l0, l1) = (eig.eigenvalues[order[0]], eig.eigenvalues[order[1]]);
    if !(l1 > 0.0 && l0 < PLANARITY * l1) {
        return None;
    }
    let normal = eig.eigenvectors.column(order[0]).into_owned();
    let t1 = eig.eigenvectors.column(order[1]).into_owned();
    // A right-handed frame: normal, t1, normal x t1.
    let t2 = normal.cross(&t1);
    let m = Matrix3::from_columns(&[normal, t1, t2]);
    Some(UnitQuaternion::from_rotation_matrix(
        &Rotation3::from_matrix_unchecked(m),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(tilt: f32) -> Vec<ColouredPoint> {
        // A 10 cm grid in a plane through the x axis, turned `tilt` radians about it.
        (0..10)
            .flat_map(|i| {
                (0..10).map(move |j| ColouredPoint {
                    position: [
                        i as f32 * 0.1,
                        j as f32 * 0.1 * tilt.cos(),
                        j as f32 * 0.1 * tilt.sin(),
                    ],
                    colour: [0.5; 3],
                })
            })
            .collect()
    }

    #[test]
    fn scale_is_the_mean_distance_to_three_neighbours() {
        let grid = grid(0.0);
        let g = gaussians_from_points(&grid, &InitConfig::default());
        // An interior point of a 10 cm grid has its 3 nearest neighbours at 10 cm.
        let interior = &g[5 * 10 + 5];
        for s in interior.log_scale {
            assert!((s.exp() - 0.1).abs() < 1e-4, "{}", s.exp());
        }
        assert!((interior.opacity() - 0.1).abs() < 1e-5);
        assert_eq!(interior.mean, grid[55].position);
    }

    #[test]
    fn a_planar_neighbourhood_gives_a_disc_in_its_plane() {
        let tilt = 0.5f32;
        let grid = grid(tilt);
        let cfg = InitConfig {
            opacity: 0.1,
            flatness: 0.1,
        };
        let g = gaussians_from_points(&grid, &cfg);
        let interior = &g[5 * 10 + 5];
        let scale = interior.log_scale.map(|s| s.exp());
        assert!((scale[0] - 0.01).abs() < 1e-4, "{scale:?}");
        assert!((scale[1] - 0.1).abs() < 1e-4 && (scale[2] - 0.1).abs() < 1e-4);
        // The disc's first axis is the plane's normal (0, -sin, cos).
        let [w, x, y, z] = interior.rotation.map(|v| v as f64);
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
        let axis = q * Vector3::x();
        let normal = Vector3::new(0.0, -(tilt as f64).sin(), (tilt as f64).cos());
        assert!(axis.dot(&normal).abs() > 0.999, "{axis}");
        // A line of points is not a plane: it stays isotropic.
        let line: Vec<ColouredPoint> = (0..20)
            .map(|i| ColouredPoint {
                position: [i as f32 * 0.1, 0.0, 0.0],
                colour: [0.5; 3],
            })
            .collect();
        let g = gaussians_from_points(&line, &cfg);
        assert_eq!(g[10].rotation, [1.0, 0.0, 0.0, 0.0]);
    }
}
