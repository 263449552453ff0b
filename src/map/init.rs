//! Initial Gaussians from the coloured cloud: one per point, isotropic, scaled by the mean
//! distance to its three nearest neighbours, as the 3DGS paper initialises from SfM points.

use kiddo::{KdTree, SquaredEuclidean};

use super::cloud::ColouredPoint;
use crate::splat::Gaussian;

/// `opacity` is the initial opacity (the 3DGS paper uses 0.1 before training).
pub fn gaussians_from_points(points: &[ColouredPoint], opacity: f64) -> Vec<Gaussian> {
    let mut tree: KdTree<f32, 3> = KdTree::with_capacity(points.len().max(1));
    for (i, p) in points.iter().enumerate() {
        tree.add(&p.position, i as u64);
    }
    let logit = (opacity / (1.0 - opacity)).ln() as f32;
    points
        .iter()
        .map(|p| {
            // The point itself comes first at distance 0.
            let near = tree.nearest_n::<SquaredEuclidean>(&p.position, 4);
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
            let s = mean.clamp(0.005, 0.3).ln();
            Gaussian {
                mean: p.position,
                log_scale: [s; 3],
                rotation: [1.0, 0.0, 0.0, 0.0],
                colour: p.colour,
                opacity_logit: logit,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scale_is_the_mean_distance_to_three_neighbours() {
        let grid: Vec<ColouredPoint> = (0..10)
            .flat_map(|i| {
                (0..10).map(move |j| ColouredPoint {
                    position: [i as f32 * 0.1, j as f32 * 0.1, 0.0],
                    colour: [0.5; 3],
                })
            })
            .collect();
        let g = gaussians_from_points(&grid, 0.1);
        // An interior point of a 10 cm grid has its 3 nearest neighbours at 10 cm.
        let interior = &g[5 * 10 + 5];
        assert!(
            (interior.log_scale[0].exp() - 0.1).abs() < 1e-4,
            "{}",
            interior.log_scale[0].exp()
        );
        assert!((interior.opacity() - 0.1).abs() < 1e-5);
        assert_eq!(interior.mean, grid[55].position);
    }
}
