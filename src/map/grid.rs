//! The 2D voxel grid: each Gaussian belongs to the cell of its mean's x, y; a KD-tree over
//! the cell centres answers "which cells lie within R of here, nearest first".

use kiddo::{KdTree, SquaredEuclidean};

/// A cell of the grid: integer coordinates `floor(x / size)`, `floor(y / size)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct VoxelKey {
    pub ix: i32,
    pub iy: i32,
}

impl VoxelKey {
    pub fn of(x: f64, y: f64, size: f64) -> VoxelKey {
        VoxelKey {
            ix: (x / size).floor() as i32,
            iy: (y / size).floor() as i32,
        }
    }

    /// A u64 whose order is the keys' (ix, iy) order: the sort key of the voxel table.
    pub fn hash(&self) -> u64 {
        let ux = (self.ix as i64 + (1i64 << 31)) as u64;
        let uy = (self.iy as i64 + (1i64 << 31)) as u64;
        (ux << 32) | uy
    }

    pub fn from_hash(h: u64) -> VoxelKey {
        VoxelKey {
            ix: ((h >> 32) as i64 - (1i64 << 31)) as i32,
            iy: ((h & 0xffff_ffff) as i64 - (1i64 << 31)) as i32,
        }
    }

    pub fn centre(&self, size: f64) -> [f64; 2] {
        [(self.ix as f64 + 0.5) * size, (self.iy as f64 + 0.5) * size]
    }
}

/// The KD-tree over cell centres; items are indices into the voxel table.
pub struct VoxelGrid {
    tree: KdTree<f64, 2>,
    centres: Vec<[f64; 2]>,
}

impl VoxelGrid {
    pub fn new(centres: Vec<[f64; 2]>) -> VoxelGrid {
        let mut tree = KdTree::with_capacity(centres.len().max(1));
        for (i, c) in centres.iter().enumerate() {
            tree.add(c, i as u64);
        }
        VoxelGrid { tree, centres }
    }

    pub fn len(&self) -> usize {
        self.centres.len()
    }

    pub fn is_empty(&self) -> bool {
        self.centres.is_empty()
    }

    /// Voxels whose centre lies within `radius` of `(x, y)`, nearest first (ties by index),
    /// with their distances.
    pub fn within(&self, x: f64, y: f64, radius: f64) -> Vec<(usize, f64)> {
        let mut hits: Vec<(usize, f64)> = self
            .tree
            .within::<SquaredEuclidean>(&[x, y], radius * radius)
            .into_iter()
            .map(|n| (n.item as usize, n.distance.sqrt()))
            .collect();
        hits.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        hits
    }

    /// The same by checking every voxel: the reference `within` is tested against.
    pub fn within_brute_force(&self, x: f64, y: f64, radius: f64) -> Vec<(usize, f64)> {
        let mut hits: Vec<(usize, f64)> = self
            .centres
            .iter()
            .enumerate()
            .map(|(i, c)| (i, ((c[0] - x).powi(2) + (c[1] - y).powi(2)).sqrt()))
            .filter(|(_, d)| *d <= radius)
            .collect();
        hits.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        hits
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn keys_sort_like_coordinates_and_round_trip() {
        let keys = [
            VoxelKey { ix: -5, iy: 3 },
            VoxelKey { ix: -5, iy: -2 },
            VoxelKey { ix: 7, iy: -100 },
            VoxelKey { ix: 0, iy: 0 },
        ];
        for k in keys {
            assert_eq!(VoxelKey::from_hash(k.hash()), k);
        }
        let mut by_key = keys;
        by_key.sort();
        let mut by_hash = keys;
        by_hash.sort_by_key(|k| k.hash());
        assert_eq!(by_key, by_hash);
        assert_eq!(VoxelKey::of(-0.5, 2.3, 1.0), VoxelKey { ix: -1, iy: 2 });
    }

    #[test]
    fn radius_queries_equal_a_brute_force_scan() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        // A street-like set of occupied 1 m cells.
        let mut keys = std::collections::BTreeSet::new();
        for _ in 0..5000 {
            let s: f64 = rng.random_range(0.0..400.0);
            let lateral: f64 = rng.random_range(-20.0..20.0);
            let (x, y) = if s < 250.0 {
                (s, lateral)
            } else {
                (250.0 + lateral, s - 250.0)
            };
            keys.insert(VoxelKey::of(x, y, 1.0));
        }
        let centres: Vec<[f64; 2]> = keys.iter().map(|k| k.centre(1.0)).collect();
        let grid = VoxelGrid::new(centres);
        for _ in 0..200 {
            let (x, y, r) = (
                rng.random_range(-20.0..300.0),
                rng.random_range(-30.0..180.0),
                rng.random_range(0.5..150.0),
            );
            let fast = grid.within(x, y, r);
            let slow = grid.within_brute_force(x, y, r);
            assert_eq!(fast.len(), slow.len(), "query ({x}, {y}) r {r}");
            for (a, b) in fast.iter().zip(&slow) {
                assert_eq!(a.0, b.0);
                assert!((a.1 - b.1).abs() < 1e-9);
            }
        }
    }
}
