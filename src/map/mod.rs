//! The map: the colourised point cloud and the Gaussians initialised from it; on disk and in
//! memory, a 2D voxel grid on x, y grouped into regions, and the memory-mapped tile-set
//! format `tools/pack` writes.

pub mod cloud;
pub mod grid;
pub mod init;
pub mod road;
pub mod signature;
pub mod submap;
pub mod tileset;

pub use grid::VoxelKey;
pub use tileset::{TileSet, TileSetError, VoxelRecord};
