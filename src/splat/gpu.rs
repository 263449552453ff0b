//! The GPU renderer: project, radix sort the Gaussians by depth, bin their tile
//! intersections by tile in that order (a counting sort, `splat_bin.glsl`), rasterise; and
//! the backward pass (rasterise backward, project backward). It renders a batch of views in
//! one go (the NCC search renders many poses per query).
//!
//! Every buffer is carved from the arena at creation for fixed capacities (Gaussians,
//! views, image size, intersections). A frame that would exceed the intersection capacity
//! drops its farthest intersections (by a depth histogram) and says how many.

use std::sync::Arc;

use ash::vk;

use crate::geom::{PinholeCamera, WorldToCamera};
use crate::gpu::{
    Arena, Binding, BoundKernel, Buffer, DispatchTiming, Gpu, GpuError, GpuResult, Kernel,
    MemoryKind, Resource, Stream, TexelView,
};

use super::blocks::{block_bounds, visible_blocks, BlockBound, BLOCK};
use super::cpu::{NEAR, TILE};
use super::gaussian::{Gaussian, GAUSSIAN_BYTES, PARAMS};

/// Mirrors `View` in `shaders-glsl/splat_types.glsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GpuView {
    pub rows: [[f32; 4]; 3],
}

/// Mirrors `Projected` in `shaders-glsl/splat_types.glsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GpuProjected {
    pub mean2d: [f32; 2],
    pub depth: f32,
    pub opacity: f32,
    pub conic_radius: [f32; 4],
    pub colour: [f32; 4],
    pub tiles: [u32; 4],
}

/// Mirrors `RenderParams` in `shaders-glsl/splat_types.glsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RenderParams {
    pub gaussian_count: u32,
    pub view_count: u32,
    pub width: u32,
    pub height: u32,
    pub tiles_x: u32,
    pub tiles_y: u32,
    pub intersection_capacity: u32,
    pub pass_count: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub max_depth: f32,
    /// The first Gaussian of the half being rendered (double-buffered submaps; else 0).
    pub gaussian_base: u32,
    /// The binning's chunks of the depth order, and the intersections it bins.
    pub bin_chunks: u32,
    pub bin_kept: u32,
    /// The binning walk's pass: 0 counts, 1 places.
    pub bin_pass: u32,
    /// Words per view in the projection's list of blocks (its count, then the blocks).
    pub block_stride: u32,
    /// The projection's workgroups per view (the compaction finds its flags' slots).
    pub project_groups: u32,
    pub pad: u32,
}

/// Mirrors `RadixParams` in `shaders-glsl/radix_types.glsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RadixParams {
    pub count: u32,
    pub shift: u32,
    pub blocks: u32,
    pub pad: u32,
}

const _: () = assert!(std::mem::size_of::<RadixParams>() == 16);
const _: () = assert!(std::mem::size_of::<GpuView>() == 48);
const _: () = assert!(std::mem::size_of::<GpuProjected>() == 64);
const _: () = assert!(std::mem::size_of::<RenderParams>() == 80);

const PUSH: u32 = std::mem::size_of::<RenderParams>() as u32;
const PROJ_GRAD: u64 = 10;
const HIST_BUCKETS: usize = 1024;
/// The depth range of the overflow histogram, metres.
const HIST_FAR: f32 = 1000.0;

/// Where the projection's sums come back in the read-back buffer (bytes; each a pair of
/// words, `Scan::record_with_total`): the intersections, and the slots that emit a tile.
const READBACK_TOTAL: u64 = 0;
const READBACK_VISIBLE: u64 = 8;

/// llvmpipe stops an invocation after this many loop iterations, all its loops together
/// (and says nothing).
const LOOP_LIMIT: u32 = 65535;
/// At least this many binning chunks (8 workgroups of 8), so that every core has several.
const BIN_MIN_CHUNKS: u32 = 64;
/// The binning's (tile, chunk) counters, at most (64 MiB, within the 128 MiB one storage
/// buffer may span on lavapipe).
const BIN_MAX_COUNTERS: u64 = 16 << 20;

/// The binning's chunks of the depth order for `intersections` (`splat_bin.glsl`): enough
/// for every core, and none past `LOOP_LIMIT`. A chunk walks its share of the
/// intersections, each at most 3 iterations (its slot's, its row's, its own), after two
/// binary searches of at most 32 each. llvmpipe runs a workgroup's 8 chunks as one vector
/// and counts the vector's iterations: lanes in a loop together count once, but a lane in
/// a loop the others have left counts alone, so up to 8 lanes' iterations add up. Sized
/// for one lane's (21,691 intersections a chunk), a chunk of near, large Gaussians passed
/// the cap and lost the rest of its share without a word: a batch of two copies of one
/// view binned 865,203 of the 1,115,406 intersections at 1/8 size (docs/results.md).
pub fn bin_chunks(intersections: u32) -> u32 {
    let share = (LOOP_LIMIT - 64) / (3 * BIN_LANES);
    intersections.div_ceil(share).max(BIN_MIN_CHUNKS)
}

/// Chunks to a workgroup of the binning's walk (`splat_bin_walk.comp`).
const BIN_LANES: u32 = 8;

/// The fixed capacities of a renderer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SplatCapacities {
    pub max_gaussians: u32,
    pub max_views: u32,
    /// The largest image; smaller ones render too (the search renders at reduced size).
    pub width: u32,
    pub height: u32,
    /// Tile intersections in one batch, all views together.
    pub max_intersections: u32,
}

impl SplatCapacities {
    fn tiles_per_view(&self) -> u32 {
        self.width.div_ceil(TILE) * self.height.div_ceil(TILE)
    }

    /// One view of up to `width x height` over `gaussians`, with room for about 30 tiles per
    /// Gaussian (at most 30 M, within the 128 MiB one storage buffer may span on lavapipe).
    pub fn single_view(gaussians: usize, width: u32, height: u32) -> SplatCapacities {
        let n = gaussians.max(1) as u32;
        SplatCapacities {
            max_gaussians: n,
            max_views: 1,
            width,
            height,
            max_intersections: n.saturating_mul(30).clamp(1 << 20, 30 << 20),
        }
    }

    /// An arena that holds these capacities plus `extra_device` bytes (Adam's moments, say).
    pub fn arena(&self, extra_device: u64) -> crate::gpu::ArenaCapacities {
        let host = self.upload_bytes() + self.readback_bytes();
        crate::gpu::ArenaCapacities {
            device_local: self.device_bytes() + extra_device + (64 << 20),
            host_visible: host + host / 4 + (16 << 20),
        }
    }

    fn pixels(&self) -> u64 {
        self.width as u64 * self.height as u64 * self.max_views as u64
    }

    /// Words per view in the projection's list of blocks: a count, then a block each.
    fn block_stride(&self) -> u32 {
        self.max_gaussians.div_ceil(BLOCK) + 1
    }

    /// The projection's emit flags at most: a whole block for every block of every view.
    fn flag_capacity(&self) -> u64 {
        self.max_views as u64 * self.max_gaussians.div_ceil(BLOCK) as u64 * BLOCK as u64
    }

    /// Bytes of the projection's lists of blocks, one a view.
    fn block_list_bytes(&self) -> u64 {
        self.max_views as u64 * self.block_stride() as u64 * 4
    }

    /// Where the block lists go in the staging buffer, after the view matrices.
    fn block_list_staged_at(&self) -> u64 {
        (self.max_views as u64 * 48).next_multiple_of(16)
    }

    /// The staging buffer for uploads: Gaussians, pixel gradients, or view matrices and
    /// the projection's block lists.
    fn upload_bytes(&self) -> u64 {
        (self.max_gaussians as u64 * GAUSSIAN_BYTES)
            .max(self.pixels() * 20)
            .max(self.block_list_staged_at() + self.block_list_bytes())
    }

    /// The staging buffer for read-backs: images, gradients or the depth histogram.
    fn readback_bytes(&self) -> u64 {
        (self.pixels() * 20)
            .max(self.max_gaussians as u64 * PARAMS as u64 * 4 + self.max_views as u64 * 24)
            .max(HIST_BUCKETS as u64 * 4)
    }

    /// Device-local bytes these capacities take (the arena must hold them).
    pub fn device_bytes(&self) -> u64 {
        let nv = self.max_gaussians as u64 * self.max_views as u64;
        let i = self.max_intersections as u64;
        let t = self.tiles_per_view() as u64 * self.max_views as u64;
        let px = self.width as u64 * self.height as u64 * self.max_views as u64;
        self.max_gaussians as u64 * (2 * GAUSSIAN_BYTES)
            + nv * (64 + 4 + 4 + 4 + 40)
            + self.flag_capacity() * 4
            + self.block_list_bytes()
            + nv * 16
            + nv.div_ceil(SORT_BLOCK as u64) * RADIX * 4 * 2
            + i * 4
            + self.bin_counters() * 4
            + self.bin_counters().div_ceil(SCAN_BLOCK as u64) * 8
            + t * 8
            + px * (7 + 5) * 4
            + 64 * 1024
    }

    /// The binning's (tile, chunk) counters (and one for the total): enough for a render of
    /// every view at full size with every intersection, within `BIN_MAX_COUNTERS`.
    fn bin_counters(&self) -> u64 {
        let t = self.tiles_per_view() as u64 * self.max_views as u64;
        let chunks = bin_chunks(self.max_intersections);
        (t * chunks as u64 + 1).min(BIN_MAX_COUNTERS)
    }
}

/// What one batch render did.
#[derive(Debug, Clone, Default)]
pub struct RenderStats {
    /// Intersections rendered: (Gaussian, tile) pairs where the Gaussian reaches the tile.
    pub intersections: u32,
    /// Intersections dropped to stay within capacity (farthest first), counted over the
    /// Gaussians' bounding boxes of tiles, as the capacity is.
    pub dropped: u32,
    /// Gaussians at or beyond this depth were dropped (infinite when none).
    pub max_depth: f32,
    /// The (view, Gaussian) slots that emit a tile: those the depth sort orders.
    pub visible_slots: u32,
    /// Blocks of Gaussians projected, over all views (`splat::blocks`: the others cannot
    /// reach the image), and blocks in all.
    pub projected_blocks: u32,
    pub blocks: u32,
    pub timings: Vec<DispatchTiming>,
}

/// Per-Gaussian gradients (field order) and per-view pose gradients (twist `[v; w]`).
#[derive(Debug, Clone)]
pub struct GpuGradients {
    pub gaussians: Vec<[f32; PARAMS]>,
    pub poses: Vec<[f32; 6]>,
}

/// A colour/depth/alpha image of one view, f32, row-major.
#[derive(Debug, Clone)]
pub struct GpuImage {
    pub width: u32,
    pub height: u32,
    pub colour: Vec<[f32; 3]>,
    pub depth: Vec<f32>,
    pub alpha: Vec<f32>,
}

impl GpuImage {
    /// Luma (Rec. 601, as `RgbImage::to_gray_f32`) of the colour composited on `background`,
    /// which shows through where the Gaussians leave transmittance `1 - alpha`.
    pub fn luma_over(&self, background: [f32; 3]) -> Vec<f32> {
        self.colour
            .iter()
            .zip(&self.alpha)
            .map(|(c, a)| {
                crate::data::image::luma([0, 1, 2].map(|k| c[k] + (1.0 - a) * background[k]))
            })
            .collect()
    }

    /// The colour composited on `background` as an 8-bit RGB image (what a camera would
    /// have seen, for frames rendered from a map).
    pub fn rgb_over(&self, background: [f32; 3]) -> crate::data::image::RgbImage {
        crate::data::image::RgbImage {
            width: self.width,
            height: self.height,
            data: self
                .colour
                .iter()
                .zip(&self.alpha)
                .flat_map(|(c, a)| {
                    [0, 1, 2].map(|k| {
                        ((c[k] + (1.0 - a) * background[k]).clamp(0.0, 1.0) * 255.0 + 0.5) as u8
                    })
                })
                .collect(),
        }
    }

    /// The same as an 8-bit image (the input of the OpenCV features).
    pub fn gray_over(&self, background: [f32; 3]) -> crate::data::image::GrayImage {
        crate::data::image::GrayImage {
            width: self.width,
            height: self.height,
            data: self
                .luma_over(background)
                .iter()
                .map(|l| (l.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
                .collect(),
        }
    }
}

/// A prefix sum's block: the values one workgroup of `scan_reduce` and `scan_down` covers
/// (mirrors SCAN_BLOCK in splat_types.glsl).
const SCAN_BLOCK: u32 = 1024;
/// The workgroups a dispatch may have along x on any Vulkan device (the spec's minimum of
/// maxComputeWorkGroupCount[0]).
const MIN_GROUPS_X: u32 = 65535;

/// An exclusive prefix sum bound to one buffer, with its preallocated per-level sums: each
/// level's blocks of [`SCAN_BLOCK`] summed (`scan_reduce`), the sums scanned by the level
/// above, then each block scanned from its offset (`scan_down`).
struct Scan {
    levels: Vec<(BoundKernel, BoundKernel)>,
}

impl Scan {
    fn new(
        arena: &Arena,
        reduce: &Arc<Kernel>,
        down: &Arc<Kernel>,
        data: &Buffer,
        max_len: u32,
    ) -> GpuResult<Scan> {
        let mut levels = Vec::new();
        let mut target = data.clone();
        let mut len = max_len.max(1);
        loop {
            let n_blocks = len.div_ceil(SCAN_BLOCK);
            let sums = arena.buffer(MemoryKind::DeviceLocal, n_blocks as u64 * 4)?;
            levels.push((
                reduce.bind(&[&target, &sums])?,
                down.bind(&[&target, &sums])?,
            ));
            if n_blocks <= 1 {
                break;
            }
            target = sums;
            len = n_blocks;
        }
        Ok(Scan { levels })
    }

    fn record(&self, stream: &mut Stream, len: u32) -> GpuResult<()> {
        self.record_level(stream, 0, len)
    }

    /// Records the scan of the first `len` values of `data` (the buffer it is bound to)
    /// with the copies that give their total: the last value before the scan and its prefix
    /// after it, at `readback` bytes `at + 4` and `at` (summed by `GpuSplatter::read_sum`).
    fn record_with_total(
        &self,
        stream: &mut Stream,
        data: &Buffer,
        len: u32,
        readback: &Buffer,
        at: u64,
    ) -> GpuResult<()> {
        let last = (len as u64 - 1) * 4;
        stream.copy_region(data, last, readback, at + 4, 4)?;
        self.record(stream, len)?;
        stream.copy_region(data, last, readback, at, 4)
    }

    fn record_level(&self, stream: &mut Stream, level: usize, len: u32) -> GpuResult<()> {
        let Some((reduce, down)) = self.levels.get(level) else {
            return Err(GpuError::InvalidUse {
                what: "Scan",
                detail: format!("{len} elements exceed the scan's capacity"),
            });
        };
        let n_blocks = len.div_ceil(SCAN_BLOCK).max(1);
        let p = RenderParams {
            pass_count: len,
            ..Default::default()
        };
        if n_blocks > 1 {
            stream.dispatch(reduce, bytemuck::bytes_of(&p), [n_blocks, 1, 1], "scan")?;
            self.record_level(stream, level + 1, n_blocks)?;
        }
        // One block takes no offset (scan_down.comp reads none when it is dispatched alone).
        stream.dispatch(down, bytemuck::bytes_of(&p), [n_blocks, 1, 1], "scan")
    }
}

/// A stable LSD radix sort of keys with a value, RADIX_BITS a pass: a render sorts its
/// (view, Gaussian) slots by their 16-bit depth code with it. (The intersections are then
/// binned by tile in that order without a sort: `splat_bin.glsl`. Sorting them by tile with
/// this, 3 passes, took 91 of a render's 350 ms at 704x188; docs/results.md.)
struct RadixSort {
    /// Histogram of the keys in set A, of set B.
    hist: [BoundKernel; 2],
    /// Scatter A to B, B to A.
    scatter: [BoundKernel; 2],
    scan: Scan,
    /// The values of set A (where the sorted slots are read) and of set B.
    values: [Buffer; 2],
}

/// The dispatch labels of the depth sort's histogram and scatter passes.
pub const DEPTH_SORT: [&str; 2] = ["depth sort histogram", "depth sort scatter"];
/// The dispatch labels of the binning's count, ranges and place kernels.
pub const BINNING: [&str; 3] = ["bin count", "bin ranges", "bin place"];

/// The radix sort's digit (mirrors RADIX_BITS in radix_types.glsl): 8 bits, 2 passes over
/// the depth code, where 4-bit digits took 4 (20-24 ms of a render at 704x188 against 15-17).
const RADIX_BITS: u32 = 8;
const RADIX: u64 = 1 << RADIX_BITS;
/// The keys a radix sort workgroup counts and moves (mirrors BLOCK in radix_types.glsl).
const SORT_BLOCK: u32 = 4096;

/// The depth code's bits (`depth_code` in splat_math.glsl).
const DEPTH_CODE_BITS: u32 = 16;

impl RadixSort {
    #[allow(clippy::too_many_arguments)]
    fn new(
        gpu: &Gpu,
        arena: &Arena,
        reduce: &Arc<Kernel>,
        down: &Arc<Kernel>,
        a: &[Buffer; 2],
        b: &[Buffer; 2],
        max_keys: u32,
    ) -> GpuResult<RadixSort> {
        let max_blocks = max_keys.div_ceil(SORT_BLOCK).max(1);
        let hist_buf = arena.buffer(MemoryKind::DeviceLocal, RADIX * max_blocks as u64 * 4)?;
        let push = std::mem::size_of::<RadixParams>() as u32;
        use Binding::{Storage, Texels};
        // The keys and values are read as texels (radix_hist.comp says why).
        let hist = Kernel::embedded_with(gpu, "radix_hist", &[Texels, Storage], push)?;
        let scatter = Kernel::embedded_with(
            gpu,
            "radix_scatter",
            &[Texels, Texels, Storage, Storage, Storage],
            push,
        )?;
        let texels = |b: &Buffer| b.texel_view(vk::Format::R32_UINT, 4);
        let (ta, tb) = (
            [texels(&a[0])?, texels(&a[1])?],
            [texels(&b[0])?, texels(&b[1])?],
        );
        let scatter_from = |from: &[Arc<TexelView>; 2], to: &[Buffer; 2]| {
            scatter.bind_resources(&[
                Resource::Texels(&from[0]),
                Resource::Texels(&from[1]),
                Resource::Storage(&hist_buf),
                Resource::Storage(&to[0]),
                Resource::Storage(&to[1]),
            ])
        };
        let hist_of = |keys: &Arc<TexelView>| {
            hist.bind_resources(&[Resource::Texels(keys), Resource::Storage(&hist_buf)])
        };
        Ok(RadixSort {
            hist: [hist_of(&ta[0])?, hist_of(&tb[0])?],
            scatter: [scatter_from(&ta, b)?, scatter_from(&tb, a)?],
            scan: Scan::new(arena, reduce, down, &hist_buf, RADIX as u32 * max_blocks)?,
            values: [a[1].clone(), b[1].clone()],
        })
    }

    /// Where a sort leaves its values (set A's).
    fn sorted_values(&self) -> &Buffer {
        &self.values[0]
    }

    /// Sorts `count` keys by their low `bits`; the sorted values end in set A.
    fn record(
        &self,
        stream: &mut Stream,
        count: u32,
        bits: u32,
        labels: [&'static str; 2],
    ) -> GpuResult<()> {
        if count < 2 {
            return Ok(());
        }
        let blocks = count.div_ceil(SORT_BLOCK);
        let passes = bits.div_ceil(RADIX_BITS);
        for i in 0..passes {
            let r = RadixParams {
                count,
                shift: RADIX_BITS * i,
                blocks,
                pad: 0,
            };
            stream.dispatch(
                &self.hist[i as usize % 2],
                bytemuck::bytes_of(&r),
                [blocks, 1, 1],
                labels[0],
            )?;
            self.scan.record(stream, RADIX as u32 * blocks)?;
            stream.dispatch(
                &self.scatter[i as usize % 2],
                bytemuck::bytes_of(&r),
                [blocks, 1, 1],
                labels[1],
            )?;
        }
        // After an odd number of passes the result is in set B: only its values are read
        // (the rasteriser reads the sorted slots), and copying them is a small part of a pass.
        if passes % 2 == 1 {
            stream.copy(&self.values[1], &self.values[0], count as u64 * 4)?;
        }
        Ok(())
    }
}

struct Kernels {
    project: BoundKernel,
    compact: BoundKernel,
    gather: BoundKernel,
    hist: BoundKernel,
    sort: RadixSort,
    bin_walk: BoundKernel,
    bin_ranges: BoundKernel,
    raster: BoundKernel,
    raster_bwd: BoundKernel,
    project_bwd: BoundKernel,
    scan_visible: Scan,
    scan_offsets: Scan,
    scan_bins: Scan,
}

struct Buffers {
    gaussians: Buffer,
    views: Buffer,
    projected: Buffer,
    counts: Buffer,
    /// Whether each slot the projection projected emits a tile (in its dispatch order:
    /// view, list position, lane), then (scanned) its place among those that do.
    visible_at: Buffer,
    /// Per view, the blocks the projection projects: their count, then their indices.
    block_list: Buffer,
    offsets: Buffer,
    /// The (view, Gaussian) slots that emit a tile, in depth order, nearest first.
    order: Buffer,
    hist: Buffer,
    /// The binning's (tile, chunk) counters, and one past them (`splat_bin.glsl`).
    bins: Buffer,
    tile_counts: Buffer,
    tile_start: Buffer,
    /// Each tile's intersections in depth order: their slots.
    sorted_slot: Buffer,
    out_colour: Buffer,
    out_depth: Buffer,
    out_alpha: Buffer,
    grad_colour: Buffer,
    grad_depth: Buffer,
    grad_alpha: Buffer,
    proj_grad: Buffer,
    gauss_grad: Buffer,
    pose_grad: Buffer,
    upload: Buffer,
    readback: Buffer,
}

pub struct GpuSplatter {
    caps: SplatCapacities,
    b: Buffers,
    k: Kernels,
    stream: Stream,
    gaussian_count: u32,
    /// Halves of the Gaussian buffer (2: a submap is staged in one while the other renders),
    /// the half rendered, and the count each half holds.
    halves: u32,
    active: u32,
    half_counts: [u32; 2],
    /// The slots the last projection found emitting a tile (sorted, then binned).
    visible_slots: u32,
    /// Each half's blocks of Gaussians (`splat::blocks`).
    bounds: [Vec<BlockBound>; 2],
    /// Whether some view of the render skips a block (whose slots are then zeroed).
    skips_blocks: bool,
    /// The batch last rendered: camera and view count.
    last: Option<(PinholeCamera, u32)>,
}

fn kernel(gpu: &Gpu, name: &'static str, buffers: u32) -> GpuResult<Arc<Kernel>> {
    Kernel::embedded(gpu, name, buffers, PUSH)
}

/// The projection: the Gaussians as texels (`splat_project.comp` says why), the rest
/// storage buffers.
fn project_kernel(gpu: &Gpu) -> GpuResult<Arc<Kernel>> {
    use Binding::{Storage, Texels};
    let bindings = [Texels, Storage, Storage, Storage, Storage, Storage, Storage];
    Kernel::embedded_with(gpu, "splat_project", &bindings, PUSH)
}

/// The rasteriser: the projections and the sorted slots as texels (`splat_raster.comp` says
/// why), the rest storage buffers.
fn raster_kernel(gpu: &Gpu) -> GpuResult<Arc<Kernel>> {
    use Binding::{Storage, Texels};
    let bindings = [
        Texels, Storage, Storage, Texels, Storage, Storage, Storage, Storage, Storage,
    ];
    Kernel::embedded_with(gpu, "splat_raster", &bindings, PUSH)
}

/// The rasteriser's backward pass: as the rasteriser, the projections and the sorted slots
/// as texels, the rest storage buffers.
fn raster_bwd_kernel(gpu: &Gpu) -> GpuResult<Arc<Kernel>> {
    use Binding::{Storage, Texels};
    let mut bindings = [Storage; 10];
    bindings[0] = Texels;
    bindings[3] = Texels;
    Kernel::embedded_with(gpu, "splat_raster_bwd", &bindings, PUSH)
}

/// The binning's walk: the projections and the depth order as texels, the rest storage.
fn bin_walk_kernel(gpu: &Gpu) -> GpuResult<Arc<Kernel>> {
    use Binding::{Storage, StorageTexels, Texels};
    let bindings = [Texels, Texels, Storage, StorageTexels, StorageTexels];
    Kernel::embedded_with(gpu, "splat_bin_walk", &bindings, PUSH)
}

impl GpuSplatter {
    pub fn new(gpu: &Gpu, arena: &Arena, caps: SplatCapacities) -> GpuResult<GpuSplatter> {
        Self::with_halves(gpu, arena, caps, 1)
    }

    /// A renderer whose Gaussian buffer has two halves: [`stage_gaussians`] fills the one not
    /// rendered, [`swap_halves`] makes it the rendered one, so a submap is never rendered
    /// half uploaded and a failed upload leaves the current one in place. The arena needs
    /// `max_gaussians * 56` more device-local bytes than [`SplatCapacities::device_bytes`].
    ///
    /// [`stage_gaussians`]: GpuSplatter::stage_gaussians
    /// [`swap_halves`]: GpuSplatter::swap_halves
    pub fn double_buffered(
        gpu: &Gpu,
        arena: &Arena,
        caps: SplatCapacities,
    ) -> GpuResult<GpuSplatter> {
        Self::with_halves(gpu, arena, caps, 2)
    }

    fn with_halves(
        gpu: &Gpu,
        arena: &Arena,
        caps: SplatCapacities,
        halves: u32,
    ) -> GpuResult<GpuSplatter> {
        // The rasteriser (a tile's TILE lanes ask whether any pixel is live) and the scan
        // (its 8 runs' totals) use subgroup operations over their workgroups, which must each
        // be within one subgroup.
        if gpu.info().subgroup_size < TILE {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::new",
                detail: format!(
                    "subgroups of {} lanes; the rasteriser needs at least {TILE}",
                    gpu.info().subgroup_size
                ),
            });
        }
        if caps.max_gaussians == 0
            || caps.max_views == 0
            || caps.width == 0
            || caps.height == 0
            || caps.max_intersections == 0
        {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::new",
                detail: format!("every capacity must be positive: {caps:?}"),
            });
        }
        let dl = |bytes: u64| arena.buffer(MemoryKind::DeviceLocal, bytes.max(4));
        let nv = caps.max_gaussians as u64 * caps.max_views as u64;
        let i = caps.max_intersections as u64;
        let t = caps.tiles_per_view() as u64 * caps.max_views as u64;
        let px = caps.width as u64 * caps.height as u64 * caps.max_views as u64;
        let b = Buffers {
            gaussians: dl(caps.max_gaussians as u64 * GAUSSIAN_BYTES * halves as u64)?,
            views: dl(caps.max_views as u64 * 48)?,
            projected: dl(nv * 64)?,
            counts: dl(nv * 4)?,
            visible_at: dl(caps.flag_capacity() * 4)?,
            block_list: dl(caps.block_list_bytes())?,
            offsets: dl(nv * 4)?,
            order: dl(nv * 4)?,
            hist: dl(HIST_BUCKETS as u64 * 4)?,
            bins: dl(caps.bin_counters() * 4)?,
            tile_counts: dl(t * 4)?,
            tile_start: dl(t * 4)?,
            sorted_slot: dl(i * 4)?,
            out_colour: dl(px * 12)?,
            out_depth: dl(px * 4)?,
            out_alpha: dl(px * 4)?,
            grad_colour: dl(px * 12)?,
            grad_depth: dl(px * 4)?,
            grad_alpha: dl(px * 4)?,
            proj_grad: dl(nv * PROJ_GRAD * 4)?,
            gauss_grad: dl(caps.max_gaussians as u64 * PARAMS as u64 * 4)?,
            pose_grad: dl(caps.max_views as u64 * 24)?,
            upload: arena.buffer(MemoryKind::HostVisible, caps.upload_bytes())?,
            readback: arena.buffer(MemoryKind::HostVisible, caps.readback_bytes())?,
        };
        // The slots' prefix sum dispatches one workgroup a block along x.
        let max_slots = MIN_GROUPS_X as u64 * SCAN_BLOCK as u64;
        if nv > max_slots {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::new",
                detail: format!("{nv} (view, Gaussian) slots exceed the prefix sums' {max_slots}"),
            });
        }
        // The slots' depth codes and slots, sorted back and forth between two sets (the
        // result in the first).
        let keys_a = [dl(nv * 4)?, dl(nv * 4)?];
        let keys_b = [dl(nv * 4)?, dl(nv * 4)?];
        // The projection writes every slot's depth code into set B, which the sort only
        // writes; the compaction packs the slots that emit into set A.
        let depth_codes = keys_b[0].clone();
        let sorted_slot = b.sorted_slot.clone();
        // The projections and the depth order as texels, for the walks of the raster and the
        // binning (splat_raster.comp says why).
        let projected_texels = b.projected.texel_view(vk::Format::R32G32B32A32_UINT, 16)?;
        // One view of the sorted slots: the binning writes them through it, the rasteriser
        // and its backward pass read them.
        let sorted_slot_texels = sorted_slot.texel_view(vk::Format::R32_UINT, 4)?;
        let out_t = dl(px * 4)?;
        let out_last = dl(px * 4)?;
        let (reduce, down) = (kernel(gpu, "scan_reduce", 2)?, kernel(gpu, "scan_down", 2)?);
        let k = Kernels {
            project: project_kernel(gpu)?.bind_resources(&[
                Resource::Texels(&b.gaussians.texel_view(vk::Format::R32G32_UINT, 8)?),
                Resource::Storage(&b.views),
                Resource::Storage(&b.projected),
                Resource::Storage(&b.counts),
                Resource::Storage(&depth_codes),
                Resource::Storage(&b.visible_at),
                Resource::Storage(&b.block_list),
            ])?,
            compact: kernel(gpu, "splat_compact", 6)?.bind(&[
                &b.counts,
                &b.visible_at,
                &depth_codes,
                &keys_a[0],
                &keys_a[1],
                &b.block_list,
            ])?,
            gather: kernel(gpu, "splat_gather_counts", 3)?
                .bind(&[&b.order, &b.counts, &b.offsets])?,
            hist: kernel(gpu, "splat_depth_hist", 3)?.bind(&[&b.projected, &b.counts, &b.hist])?,
            sort: RadixSort::new(gpu, arena, &reduce, &down, &keys_a, &keys_b, nv as u32)?,
            bin_walk: bin_walk_kernel(gpu)?.bind_resources(&[
                Resource::Texels(&projected_texels),
                Resource::Texels(&b.order.texel_view(vk::Format::R32_UINT, 4)?),
                Resource::Storage(&b.offsets),
                Resource::StorageTexels(&b.bins.texel_view(vk::Format::R32_UINT, 4)?),
                Resource::StorageTexels(&sorted_slot_texels),
            ])?,
            bin_ranges: kernel(gpu, "splat_bin_ranges", 3)?.bind(&[
                &b.bins,
                &b.tile_start,
                &b.tile_counts,
            ])?,
            raster: raster_kernel(gpu)?.bind_resources(&[
                Resource::Texels(&projected_texels),
                Resource::Storage(&b.tile_start),
                Resource::Storage(&b.tile_counts),
                Resource::Texels(&sorted_slot_texels),
                Resource::Storage(&b.out_colour),
                Resource::Storage(&b.out_depth),
                Resource::Storage(&b.out_alpha),
                Resource::Storage(&out_t),
                Resource::Storage(&out_last),
            ])?,
            raster_bwd: raster_bwd_kernel(gpu)?.bind_resources(&[
                Resource::Texels(&projected_texels),
                Resource::Storage(&b.tile_start),
                Resource::Storage(&b.tile_counts),
                Resource::Texels(&sorted_slot_texels),
                Resource::Storage(&out_t),
                Resource::Storage(&out_last),
                Resource::Storage(&b.grad_colour),
                Resource::Storage(&b.grad_depth),
                Resource::Storage(&b.grad_alpha),
                Resource::Storage(&b.proj_grad),
            ])?,
            project_bwd: kernel(gpu, "splat_project_bwd", 7)?.bind(&[
                &b.gaussians,
                &b.views,
                &b.projected,
                &b.proj_grad,
                &b.gauss_grad,
                &b.pose_grad,
                &b.counts,
            ])?,
            scan_visible: Scan::new(
                arena,
                &reduce,
                &down,
                &b.visible_at,
                caps.flag_capacity() as u32,
            )?,
            scan_offsets: Scan::new(arena, &reduce, &down, &b.offsets, nv as u32)?,
            scan_bins: Scan::new(arena, &reduce, &down, &b.bins, caps.bin_counters() as u32)?,
        };
        let stream = Stream::new(gpu, 64)?;
        Ok(GpuSplatter {
            caps,
            b,
            k,
            stream,
            gaussian_count: 0,
            halves,
            active: 0,
            half_counts: [0; 2],
            visible_slots: 0,
            bounds: [Vec::new(), Vec::new()],
            skips_blocks: false,
            last: None,
        })
    }

    pub fn capacities(&self) -> SplatCapacities {
        self.caps
    }

    /// Uploads the scene into the half being rendered (at set-up, not per frame).
    pub fn upload_gaussians(&mut self, gaussians: &[Gaussian]) -> GpuResult<()> {
        self.upload_into(self.active, gaussians)?;
        self.gaussian_count = gaussians.len() as u32;
        Ok(())
    }

    /// Uploads a scene into the half not being rendered; renders go on from the other half
    /// until [`GpuSplatter::swap_halves`].
    pub fn stage_gaussians(&mut self, gaussians: &[Gaussian]) -> GpuResult<()> {
        if self.halves < 2 {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::stage_gaussians",
                detail: "this renderer has one Gaussian buffer (use GpuSplatter::double_buffered)"
                    .into(),
            });
        }
        self.upload_into(1 - self.active, gaussians)
    }

    /// Renders from the staged half from now on.
    pub fn swap_halves(&mut self) -> GpuResult<()> {
        if self.halves < 2 {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::swap_halves",
                detail: "this renderer has one Gaussian buffer".into(),
            });
        }
        self.active = 1 - self.active;
        self.gaussian_count = self.half_counts[self.active as usize];
        Ok(())
    }

    fn upload_into(&mut self, half: u32, gaussians: &[Gaussian]) -> GpuResult<()> {
        if gaussians.len() > self.caps.max_gaussians as usize {
            return Err(GpuError::CapacityExceeded {
                arena: "splat Gaussian",
                capacity: self.caps.max_gaussians as u64,
                used: 0,
                requested: gaussians.len() as u64,
            });
        }
        self.half_counts[half as usize] = gaussians.len() as u32;
        self.bounds[half as usize] = block_bounds(gaussians);
        if gaussians.is_empty() {
            return Ok(());
        }
        self.b.upload.write(gaussians)?;
        self.stream.begin()?;
        self.stream.copy_region(
            &self.b.upload,
            0,
            &self.b.gaussians,
            half as u64 * self.caps.max_gaussians as u64 * GAUSSIAN_BYTES,
            gaussians.len() as u64 * GAUSSIAN_BYTES,
        )?;
        self.stream.submit_and_wait()?;
        Ok(())
    }

    fn params(&self, cam: &PinholeCamera, views: u32, max_depth: f32) -> RenderParams {
        RenderParams {
            gaussian_count: self.gaussian_count,
            view_count: views,
            width: cam.width,
            height: cam.height,
            tiles_x: cam.width.div_ceil(TILE),
            tiles_y: cam.height.div_ceil(TILE),
            intersection_capacity: self.caps.max_intersections,
            pass_count: 0,
            fx: cam.fx as f32,
            fy: cam.fy as f32,
            cx: cam.cx as f32,
            cy: cam.cy as f32,
            max_depth,
            gaussian_base: self.active * self.caps.max_gaussians,
            bin_chunks: 0,
            bin_kept: 0,
            bin_pass: 0,
            block_stride: self.caps.block_stride(),
            project_groups: 1,
            pad: 0,
        }
    }

    fn groups(&self, views: u32) -> [u32; 3] {
        [self.gaussian_count.div_ceil(256).max(1), views, 1]
    }

    /// Each view's list of the blocks it projects (its count, then the blocks), `stride`
    /// words a view; sets the projection's workgroups in `p` to the longest.
    fn block_lists(
        &mut self,
        cam: &PinholeCamera,
        poses: &[WorldToCamera],
        p: &mut RenderParams,
    ) -> Vec<u32> {
        let stride = p.block_stride as usize;
        let bounds = &self.bounds[self.active as usize];
        let mut lists = vec![0u32; poses.len() * stride];
        let (mut longest, mut skips) = (0, false);
        for (v, pose) in poses.iter().enumerate() {
            let blocks = visible_blocks(bounds, cam, pose, (p.tiles_x, p.tiles_y));
            let list = &mut lists[v * stride..(v + 1) * stride];
            list[0] = blocks.len() as u32;
            list[1..=blocks.len()].copy_from_slice(&blocks);
            longest = longest.max(blocks.len() as u32);
            skips |= blocks.len() < bounds.len();
        }
        p.project_groups = longest.max(1);
        self.skips_blocks = skips;
        lists
    }

    /// Projects, packs the slots that emit a tile, sorts them by depth and counts; returns
    /// the total number of intersections, with the slots sorted in `self.visible_slots`
    /// and the dispatches' timings added to `timings`.
    fn project_and_count(
        &mut self,
        p: &RenderParams,
        timings: &mut Vec<DispatchTiming>,
    ) -> GpuResult<u64> {
        let n = p.gaussian_count * p.view_count;
        self.stream.begin()?;
        if self.skips_blocks {
            // The slots of the blocks not projected emit nothing: the depth histogram, the
            // backward pass and the densification's statistics read their counts.
            self.stream.fill_range(&self.b.counts, n as u64 * 4, 0)?;
        }
        let groups = p.project_groups;
        self.stream.dispatch(
            &self.k.project,
            bytemuck::bytes_of(p),
            [groups, p.view_count, 1],
            "project",
        )?;
        // One flag for each slot projected, in the projection's dispatch order.
        let flags = groups * BLOCK * p.view_count;
        let visible = READBACK_VISIBLE;
        let (vis, readback) = (&self.b.visible_at, &self.b.readback);
        self.k
            .scan_visible
            .record_with_total(&mut self.stream, vis, flags, readback, visible)?;
        let all = RenderParams {
            pass_count: flags,
            ..*p
        };
        self.stream.dispatch(
            &self.k.compact,
            bytemuck::bytes_of(&all),
            [flags.div_ceil(BLOCK), 1, 1],
            "compact",
        )?;
        self.stream.submit_and_wait()?;
        timings.extend_from_slice(self.stream_timings());
        let m = self.read_sum(visible)?;
        self.visible_slots = m;
        if m == 0 {
            return Ok(0);
        }
        self.stream.begin()?;
        self.k
            .sort
            .record(&mut self.stream, m, DEPTH_CODE_BITS, DEPTH_SORT)?;
        self.stream
            .copy(self.k.sort.sorted_values(), &self.b.order, m as u64 * 4)?;
        let gp = RenderParams {
            pass_count: m,
            ..*p
        };
        self.stream.dispatch(
            &self.k.gather,
            bytemuck::bytes_of(&gp),
            [m.div_ceil(256), 1, 1],
            "gather",
        )?;
        let total = READBACK_TOTAL;
        let (offsets, readback) = (&self.b.offsets, &self.b.readback);
        self.k
            .scan_offsets
            .record_with_total(&mut self.stream, offsets, m, readback, total)?;
        self.stream.submit_and_wait()?;
        timings.extend_from_slice(self.stream_timings());
        Ok(self.read_sum(total)? as u64)
    }

    /// The total that [`Scan::record_with_total`] left at `readback` byte `at`.
    fn read_sum(&self, at: u64) -> GpuResult<u32> {
        let mut words = [0u32; 4];
        self.b.readback.read(&mut words)?;
        let i = at as usize / 4;
        Ok(words[i] + words[i + 1])
    }

    /// The depth beyond which dropping keeps the intersections within capacity.
    fn overflow_cutoff(&mut self, p: &RenderParams) -> GpuResult<f32> {
        let hp = RenderParams {
            max_depth: HIST_FAR,
            ..*p
        };
        self.stream.begin()?;
        self.stream.fill(&self.b.hist, 0)?;
        self.stream.dispatch(
            &self.k.hist,
            bytemuck::bytes_of(&hp),
            self.groups(p.view_count),
            "depth histogram",
        )?;
        self.stream
            .copy(&self.b.hist, &self.b.readback, HIST_BUCKETS as u64 * 4)?;
        self.stream.submit_and_wait()?;
        let mut hist = [0u32; HIST_BUCKETS];
        self.b.readback.read(&mut hist)?;
        let mut kept = 0u64;
        let mut cutoff = 0;
        for (bucket, &c) in hist.iter().enumerate() {
            if kept + c as u64 > self.caps.max_intersections as u64 {
                break;
            }
            kept += c as u64;
            cutoff = bucket + 1;
        }
        let edge = NEAR as f32 * (HIST_FAR / NEAR as f32).powf(cutoff as f32 / HIST_BUCKETS as f32);
        Ok(edge)
    }

    /// Renders `poses` (one view each, all with `cam`) into the image buffers.
    pub fn render(
        &mut self,
        cam: &PinholeCamera,
        poses: &[WorldToCamera],
    ) -> GpuResult<RenderStats> {
        let views = poses.len() as u32;
        if views == 0
            || views > self.caps.max_views
            || cam.width == 0
            || cam.height == 0
            || cam.width > self.caps.width
            || cam.height > self.caps.height
        {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::render",
                detail: format!(
                    "{views} views of {}x{}; the renderer holds 1..={} views of up to {}x{}",
                    cam.width, cam.height, self.caps.max_views, self.caps.width, self.caps.height
                ),
            });
        }
        if self.gaussian_count == 0 {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::render",
                detail: "no Gaussians uploaded".into(),
            });
        }
        let gpu_views: Vec<GpuView> = poses.iter().map(to_gpu_view).collect();
        self.b.upload.write(&gpu_views)?;
        let mut p = self.params(cam, views, f32::INFINITY);
        let lists = self.block_lists(cam, poses, &mut p);
        let at = self.caps.block_list_staged_at();
        self.b.upload.write_at(at as usize, &lists)?;
        self.stream.begin()?;
        self.stream
            .copy(&self.b.upload, &self.b.views, (gpu_views.len() * 48) as u64)?;
        let list_bytes = lists.len() as u64 * 4;
        self.stream
            .copy_region(&self.b.upload, at, &self.b.block_list, 0, list_bytes)?;
        self.stream.submit_and_wait()?;

        let mut timings = Vec::new();
        let total = self.project_and_count(&p, &mut timings)?;
        let mut stats = RenderStats {
            max_depth: f32::INFINITY,
            ..Default::default()
        };
        let mut kept = total;
        if total > self.caps.max_intersections as u64 {
            p.max_depth = self.overflow_cutoff(&p)?;
            kept = self
                .project_and_count(&p, &mut Vec::new())?
                .min(self.caps.max_intersections as u64);
            stats.max_depth = p.max_depth;
        }
        stats.dropped = (total - kept) as u32;
        stats.visible_slots = self.visible_slots;
        stats.blocks = self.bounds[self.active as usize].len() as u32 * views;
        stats.projected_blocks = (0..views as usize)
            .map(|v| lists[v * p.block_stride as usize])
            .sum();

        // The binning and the raster are submitted apart: the device has one queue, and a
        // keyframe rendered on the worker's thread holds it for a submission at a time, so
        // the live path's own work waits behind the longer of the two, not both.
        self.stream.begin()?;
        self.record_binning(&p, views, kept as u32)?;
        self.stream.submit_and_wait()?;
        timings.extend_from_slice(self.stream_timings());
        self.stream.begin()?;
        self.stream.dispatch(
            &self.k.raster,
            bytemuck::bytes_of(&p),
            [p.tiles_x, p.tiles_y, views],
            "rasterise",
        )?;
        self.stream.submit_and_wait()?;
        let mut binned = [0u32];
        self.b.readback.read(&mut binned)?;
        stats.intersections = binned[0].min(kept as u32);
        timings.extend_from_slice(self.stream_timings());
        stats.timings = timings;
        self.last = Some((*cam, views));
        Ok(stats)
    }

    /// Records the binning of the `kept` intersections by tile, in depth order
    /// (`splat_bin.glsl`): each tile's range and the slots of its intersections.
    fn record_binning(&mut self, p: &RenderParams, views: u32, kept: u32) -> GpuResult<()> {
        let tiles = p.tiles_x * p.tiles_y * views;
        let chunks = bin_chunks(kept);
        if tiles as u64 * chunks as u64 + 1 > self.caps.bin_counters() {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::render",
                detail: format!(
                    "{kept} intersections over {tiles} tiles need more binning counters than \
                     the renderer's {}",
                    self.caps.bin_counters()
                ),
            });
        }
        let counters = tiles * chunks + 1;
        let slots = RenderParams {
            pass_count: self.visible_slots,
            bin_chunks: chunks,
            bin_kept: kept,
            ..*p
        };
        let walk = [chunks.div_ceil(BIN_LANES), 1, 1];
        self.stream.fill(&self.b.bins, 0)?;
        self.stream.dispatch(
            &self.k.bin_walk,
            bytemuck::bytes_of(&slots),
            walk,
            BINNING[0],
        )?;
        self.k.scan_bins.record(&mut self.stream, counters)?;
        // The total binned (the last counter, after the scan), for the render's stats.
        let total_at = (counters as u64 - 1) * 4;
        self.stream
            .copy_region(&self.b.bins, total_at, &self.b.readback, 0, 4)?;
        let per_tile = RenderParams {
            pass_count: tiles,
            ..slots
        };
        self.stream.dispatch(
            &self.k.bin_ranges,
            bytemuck::bytes_of(&per_tile),
            [tiles.div_ceil(256), 1, 1],
            BINNING[1],
        )?;
        let place = RenderParams {
            bin_pass: 1,
            ..slots
        };
        self.stream.dispatch(
            &self.k.bin_walk,
            bytemuck::bytes_of(&place),
            walk,
            BINNING[2],
        )?;
        Ok(())
    }

    fn stream_timings(&self) -> &[DispatchTiming] {
        self.stream.last_timings()
    }

    /// Reads back the colour, depth and alpha of view `v` of the last render.
    pub fn read_view(&mut self, v: u32) -> GpuResult<GpuImage> {
        let Some((cam, views)) = self.last else {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::read_view",
                detail: "nothing rendered yet".into(),
            });
        };
        if v >= views {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::read_view",
                detail: format!("view {v} of a batch of {views}"),
            });
        }
        let px = (cam.width * cam.height) as u64;
        let base = v as u64 * px;
        self.stream.begin()?;
        self.stream
            .copy_region(&self.b.out_colour, base * 12, &self.b.readback, 0, px * 12)?;
        self.stream.copy_region(
            &self.b.out_depth,
            base * 4,
            &self.b.readback,
            px * 12,
            px * 4,
        )?;
        self.stream.copy_region(
            &self.b.out_alpha,
            base * 4,
            &self.b.readback,
            px * 16,
            px * 4,
        )?;
        self.stream.submit_and_wait()?;
        let mut all = vec![0f32; px as usize * 5];
        self.b.readback.read(&mut all)?;
        let n = px as usize;
        Ok(GpuImage {
            width: cam.width,
            height: cam.height,
            colour: all[..3 * n]
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect(),
            depth: all[3 * n..4 * n].to_vec(),
            alpha: all[4 * n..5 * n].to_vec(),
        })
    }

    /// Begins a submission that runs the backward pass of the last render, given the loss
    /// gradients of every view's colour (3 per pixel), depth and alpha, views back to back.
    /// Returns the Gaussian and view counts.
    fn record_backward(
        &mut self,
        d_colour: &[f32],
        d_depth: &[f32],
        d_alpha: &[f32],
    ) -> GpuResult<(u64, u32)> {
        let Some((cam, views)) = self.last else {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::backward",
                detail: "nothing rendered yet".into(),
            });
        };
        let px = (cam.width * cam.height * views) as usize;
        if d_colour.len() != 3 * px || d_depth.len() != px || d_alpha.len() != px {
            return Err(GpuError::InvalidUse {
                what: "GpuSplatter::backward",
                detail: format!("gradients of {} colour, {} depth, {} alpha values for {views} views of {} pixels", d_colour.len(), d_depth.len(), d_alpha.len(), cam.width * cam.height),
            });
        }
        self.b.upload.write_at(0, d_colour)?;
        self.b.upload.write_at(px * 12, d_depth)?;
        self.b.upload.write_at(px * 16, d_alpha)?;
        let p = self.params(&cam, views, f32::INFINITY);
        let n = self.gaussian_count as u64;
        self.stream.begin()?;
        self.stream
            .copy_region(&self.b.upload, 0, &self.b.grad_colour, 0, px as u64 * 12)?;
        self.stream.copy_region(
            &self.b.upload,
            px as u64 * 12,
            &self.b.grad_depth,
            0,
            px as u64 * 4,
        )?;
        self.stream.copy_region(
            &self.b.upload,
            px as u64 * 16,
            &self.b.grad_alpha,
            0,
            px as u64 * 4,
        )?;
        self.stream.fill(&self.b.proj_grad, 0)?;
        self.stream.fill(&self.b.gauss_grad, 0)?;
        self.stream.fill(&self.b.pose_grad, 0)?;
        self.stream.dispatch(
            &self.k.raster_bwd,
            bytemuck::bytes_of(&p),
            [p.tiles_x, p.tiles_y, views],
            "rasterise backward",
        )?;
        self.stream.dispatch(
            &self.k.project_bwd,
            bytemuck::bytes_of(&p),
            self.groups(views),
            "project backward",
        )?;
        Ok((n, views))
    }

    /// The backward pass, leaving the Gaussians' gradients on the device (for Adam).
    /// Returns the timed dispatches.
    pub fn backward_on_device(
        &mut self,
        d_colour: &[f32],
        d_depth: &[f32],
        d_alpha: &[f32],
    ) -> GpuResult<&[DispatchTiming]> {
        self.record_backward(d_colour, d_depth, d_alpha)?;
        self.stream.submit_and_wait()
    }

    /// The backward pass, with the gradients read back.
    pub fn backward(
        &mut self,
        d_colour: &[f32],
        d_depth: &[f32],
        d_alpha: &[f32],
    ) -> GpuResult<GpuGradients> {
        let (n, views) = self.record_backward(d_colour, d_depth, d_alpha)?;
        self.stream
            .copy(&self.b.gauss_grad, &self.b.readback, n * PARAMS as u64 * 4)?;
        self.stream.copy_region(
            &self.b.pose_grad,
            0,
            &self.b.readback,
            n * PARAMS as u64 * 4,
            views as u64 * 24,
        )?;
        self.stream.submit_and_wait()?;
        let mut all = vec![0f32; n as usize * PARAMS + views as usize * 6];
        self.b.readback.read(&mut all)?;
        let (g, poses) = all.split_at(n as usize * PARAMS);
        Ok(GpuGradients {
            gaussians: g
                .chunks_exact(PARAMS)
                .map(|c| c.try_into().expect("chunks of PARAMS"))
                .collect(),
            poses: poses
                .chunks_exact(6)
                .map(|c| c.try_into().expect("chunks of 6"))
                .collect(),
        })
    }
}

impl GpuSplatter {
    /// The Gaussians on the device (Adam updates them in place).
    pub fn gaussian_buffer(&self) -> &Buffer {
        &self.b.gaussians
    }

    /// The Gaussians' gradients of the last backward pass, 14 floats each.
    pub fn gradient_buffer(&self) -> &Buffer {
        &self.b.gauss_grad
    }

    pub fn gaussian_count(&self) -> u32 {
        self.gaussian_count
    }

    /// The gradient of the last backward pass by each Gaussian's projected 2D mean in view 0
    /// (pixels), and whether the Gaussian was in that view: densification's statistic.
    pub fn read_mean_gradients(
        &mut self,
        grads: &mut Vec<[f32; 2]>,
        visible: &mut Vec<bool>,
    ) -> GpuResult<()> {
        let n = self.gaussian_count as usize;
        grads.clear();
        visible.clear();
        if n == 0 {
            return Ok(());
        }
        let g_bytes = n as u64 * PROJ_GRAD * 4;
        self.stream.begin()?;
        self.stream
            .copy(&self.b.proj_grad, &self.b.readback, g_bytes)?;
        self.stream
            .copy_region(&self.b.counts, 0, &self.b.readback, g_bytes, n as u64 * 4)?;
        self.stream.submit_and_wait()?;
        let mut all = vec![0f32; n * (PROJ_GRAD as usize + 1)];
        self.b.readback.read(&mut all)?;
        let (g, counts) = all.split_at(n * PROJ_GRAD as usize);
        grads.extend(g.chunks_exact(PROJ_GRAD as usize).map(|c| [c[0], c[1]]));
        visible.extend(counts.iter().map(|c| c.to_bits() > 0));
        Ok(())
    }

    /// Reads the (trained) Gaussians back.
    pub fn download_gaussians(&mut self) -> GpuResult<Vec<Gaussian>> {
        let n = self.gaussian_count as usize;
        if n == 0 {
            return Ok(Vec::new());
        }
        self.stream.begin()?;
        self.stream.copy_region(
            &self.b.gaussians,
            self.active as u64 * self.caps.max_gaussians as u64 * GAUSSIAN_BYTES,
            &self.b.readback,
            0,
            n as u64 * GAUSSIAN_BYTES,
        )?;
        self.stream.submit_and_wait()?;
        let mut out = vec![Gaussian::from_params(&[0.0; PARAMS]); n];
        self.b.readback.read(&mut out)?;
        Ok(out)
    }
}

fn to_gpu_view(pose: &WorldToCamera) -> GpuView {
    let r = pose.0.rotation();
    let t = pose.0.translation();
    let row = |i: usize| {
        [
            r[(i, 0)] as f32,
            r[(i, 1)] as f32,
            r[(i, 2)] as f32,
            t[i] as f32,
        ]
    };
    GpuView {
        rows: [row(0), row(1), row(2)],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A workgroup's worst walk, in the vector's iterations: each of its lanes' share at 3
    /// iterations an intersection, none of them together, and the binary searches.
    fn worst_walk(intersections: u32) -> u64 {
        let share = intersections.div_ceil(bin_chunks(intersections)) as u64;
        3 * share * BIN_LANES as u64 + 64
    }

    #[test]
    fn no_binning_chunk_walks_past_llvmpipes_loop_limit() {
        // The demo map at both sizes, a 7-Scenes frame, and the capacity's worst.
        for intersections in [1_108_200, 2_148_567, 4_000_000, 30 << 20] {
            let walk = worst_walk(intersections);
            assert!(walk <= LOOP_LIMIT as u64, "{intersections}: {walk}");
        }
        // Few intersections still make enough chunks for every core.
        assert_eq!(bin_chunks(10), BIN_MIN_CHUNKS);
    }
}
