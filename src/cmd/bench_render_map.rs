//! `gsreloc bench render --map M --dataset ROOT --frame N`: the map's submap rendered at a
//! frame's true pose, as the tracker renders it. Per kernel: its device time (timestamps),
//! the bytes it moves and the flops it does (a stated model of each kernel, below), the
//! bound those give at this device's measured bandwidth and FMA rate, and time over bound.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use gsreloc::geom::PinholeCamera;
use gsreloc::gpu::rates::{self, DeviceRates};
use gsreloc::map::{submap, TileSet};
use gsreloc::splat::blocks::BLOCK;
use gsreloc::splat::cpu::{NEAR, TILE};
use gsreloc::splat::gaussian::GAUSSIAN_BYTES;
use gsreloc::splat::gpu::{bin_chunks, GpuSplatter, SplatCapacities, BINNING, DEPTH_SORT};
use gsreloc::splat::Gaussian;
use nalgebra::Vector3;

use super::bench::{parse_size, RenderBenchArgs};

/// Bytes of one projected Gaussian (`GpuProjected`, `splat_types.glsl`).
const PROJECTED_BYTES: f64 = 64.0;
/// Flops to project one Gaussian: the covariance from scale and rotation, J W Σ Wᵀ Jᵀ, the
/// conic, the radius and the tile box (counted from `splat_project.comp`, roughly).
const PROJECT_FLOPS: f64 = 200.0;
/// Flops to find one Gaussian's tiles in its rows (`bin_row_span`, 2 rows on average).
const SPAN_FLOPS: f64 = 80.0;
/// Flops to blend one intersection at one pixel: the falloff (a row's step of its column's
/// chain, `splat_falloff.glsl`), alpha and the colour, depth and transmittance updates.
const BLEND_FLOPS: f64 = 20.0;

/// What one render had to work with.
struct Counts {
    gaussians: f64,
    /// The slots projected (the blocks kept, `splat::blocks`), and those that emit a tile:
    /// those the depth sort orders.
    projected: f64,
    sorted: f64,
    in_view: f64,
    intersections: f64,
    pixels: f64,
    tiles: f64,
}

/// Bytes moved and flops done by the kernel of `label` in one render (`dispatches` of it),
/// in a model that counts each buffer read or written once and each pixel of a tile for
/// each intersection (the raster's worst case: it stops early where pixels saturate).
fn kernel_cost(label: &str, dispatches: f64, c: &Counts) -> (f64, f64) {
    let per_pass = |(b, f): (f64, f64)| (b * dispatches, f * dispatches);
    match label {
        // Every Gaussian of the blocks kept read, its projection and tile count written.
        "project" => (
            c.projected * (GAUSSIAN_BYTES as f64 + PROJECTED_BYTES + 4.0),
            c.projected * PROJECT_FLOPS,
        ),
        "depth histogram" => (c.gaussians * PROJECTED_BYTES, c.gaussians * 4.0),
        // Every projected slot's place and count read; the sorted ones' depth code read and
        // their key and value written.
        "compact" => (c.projected * 8.0 + c.sorted * 12.0, 0.0),
        // The prefix sums over the projected slots' flags, the sorted slots' counts and the
        // binning's (tile, chunk) counters, whatever their dispatches: each read twice
        // (the blocks' sums, then the scan from their offsets) and written once.
        "scan" => {
            let chunks = bin_chunks(c.intersections as u32);
            let values = c.projected + c.sorted + c.tiles * chunks as f64;
            (values * 12.0, 2.0 * values)
        }
        // Each sorted slot's depth-order index and count read, its count written in order.
        "gather" => (c.sorted * 12.0, 0.0),
        // One radix pass over the sorted slots: keys read (histogram); keys and values
        // read and written (scatter).
        l if l == DEPTH_SORT[0] => per_pass((c.sorted * 4.0, c.sorted * 2.0)),
        l if l == DEPTH_SORT[1] => per_pass((c.sorted * 16.0, c.sorted * 4.0)),
        // Each sorted slot's place in depth order, projection and tile box read, and its
        // rows' spans found; each intersection's counter read and written; placing also
        // writes each intersection's slot.
        l if l == BINNING[0] => (
            c.sorted * (4.0 + PROJECTED_BYTES) + c.intersections * 8.0,
            c.sorted * SPAN_FLOPS + c.intersections,
        ),
        l if l == BINNING[2] => (
            c.sorted * (4.0 + PROJECTED_BYTES) + c.intersections * 12.0,
            c.sorted * SPAN_FLOPS + c.intersections,
        ),
        // Two counters read and a range written per tile.
        l if l == BINNING[1] => (c.tiles * 16.0, c.tiles),
        // Each intersection's value and projection read, each pixel's colour, depth and
        // alpha written; every intersection blended over its tile's pixels.
        "rasterise" => (
            c.intersections * (4.0 + PROJECTED_BYTES) + c.pixels * 20.0,
            c.intersections * (TILE * TILE) as f64 * BLEND_FLOPS,
        ),
        _ => (0.0, 0.0),
    }
}

pub fn run(a: &RenderBenchArgs, map: &Path) -> anyhow::Result<()> {
    let dataset = a
        .dataset
        .as_ref()
        .context("bench render --map needs --dataset (the drive whose frame gives the pose)")?;
    let frame = a
        .frame
        .context("bench render --map needs --frame (the frame whose true pose is rendered)")?;
    let set = TileSet::open(map)?;
    let drive =
        gsreloc::data::drive::Drive::open(dataset, a.rgbd, Some(&format!("{frame}-{frame}")))?;
    let truth = drive
        .frames()
        .first()
        .map(|f| f.cam_to_world)
        .with_context(|| format!("{}: no posed frame {frame}", dataset.display()))?;
    let camera = set.camera()?;
    let c = truth.centre();
    let sub = submap::select(&set, c.x, c.y, a.radius, set.manifest.gaussians as usize)?;
    anyhow::ensure!(
        !sub.gaussians.is_empty(),
        "no Gaussians within {} m of frame {frame}",
        a.radius
    );
    let sizes: Vec<(u32, u32)> = a
        .sizes
        .split(',')
        .map(parse_size)
        .collect::<anyhow::Result<_>>()?;
    let (max_w, max_h) = sizes
        .iter()
        .fold((1, 1), |m, s| (m.0.max(s.0), m.1.max(s.1)));

    let caps = SplatCapacities::single_view(sub.gaussians.len(), max_w, max_h);
    let (gpu, arena) = super::open_gpu_with(caps.arena(0))?;
    println!("device: {} ({})", gpu.info().name, gpu.info().kind);
    let rates = rates::measure(&gpu)?;
    println!(
        "device rates: {:.1} GB/s copy bandwidth (read + write), {:.1} GFLOP/s FMA",
        rates.bandwidth_bytes_per_s * 1e-9,
        rates.flops_per_s * 1e-9
    );
    let mut splat = GpuSplatter::new(&gpu, &arena, caps)?;
    splat.upload_gaussians(&sub.gaussians)?;
    println!(
        "map {}: frame {frame}, {} Gaussians within {:.0} m ({} voxels)",
        map.display(),
        sub.gaussians.len(),
        a.radius,
        sub.voxels
    );
    for &(w, h) in &sizes {
        let cam = scaled(&camera, w, h);
        let pose = truth.inverse();
        splat.render(&cam, &[pose])?; // warm-up
        let mut per_label: BTreeMap<&'static str, (f64, u32)> = BTreeMap::new();
        let (mut intersections, mut sorted, mut blocks) = (0u32, 0u32, (0u32, 0u32));
        let start = std::time::Instant::now();
        for _ in 0..a.repeats.max(1) {
            let stats = splat.render(&cam, &[pose])?;
            intersections = stats.intersections;
            sorted = stats.visible_slots;
            blocks = (stats.projected_blocks, stats.blocks);
            for t in &stats.timings {
                let e = per_label.entry(t.label).or_insert((0.0, 0));
                e.0 += t.nanoseconds * 1e-9;
                e.1 += 1;
            }
        }
        let repeats = a.repeats.max(1) as f64;
        let wall = start.elapsed().as_secs_f64() / repeats;
        let counts = Counts {
            gaussians: sub.gaussians.len() as f64,
            projected: (blocks.0 * BLOCK).min(sub.gaussians.len() as u32) as f64,
            sorted: sorted as f64,
            in_view: centres_in_view(&sub.gaussians, &cam, &truth) as f64,
            intersections: intersections as f64,
            pixels: (w * h) as f64,
            tiles: (w.div_ceil(TILE) * h.div_ceil(TILE)) as f64,
        };
        print_table(w, h, &counts, &per_label, repeats, wall, &rates);
        println!(
            "{w}x{h}: {} of {} blocks of {BLOCK} Gaussians projected (the others cannot reach the image)",
            blocks.0, blocks.1
        );
    }
    super::save_pipeline_cache(&gpu);
    Ok(())
}

fn print_table(
    w: u32,
    h: u32,
    c: &Counts,
    per_label: &BTreeMap<&'static str, (f64, u32)>,
    repeats: f64,
    wall: f64,
    rates: &DeviceRates,
) {
    println!(
        "{w}x{h}: {:.0} Gaussians in the submap, {:.0} with their centre in the view ({:.0}%), {:.0} emitting a tile (sorted), {:.0} tile intersections",
        c.gaussians,
        c.in_view,
        100.0 * c.in_view / c.gaussians.max(1.0),
        c.sorted,
        c.intersections
    );
    println!("| kernel | dispatches | device ms | MB moved | MFLOP | bound ms | time / bound |");
    println!("| --- | --- | --- | --- | --- | --- | --- |");
    let (mut device, mut bound_total) = (0.0, 0.0);
    for (label, &(seconds, n)) in per_label {
        let dispatches = n as f64 / repeats;
        let (bytes, flops) = kernel_cost(label, dispatches, c);
        let t = seconds / repeats;
        let bound = rates.bound_s(bytes, flops);
        device += t;
        bound_total += bound;
        println!(
            "| {label} | {dispatches:.0} | {:.2} | {:.1} | {:.1} | {:.3} | {:.0}x |",
            1e3 * t,
            bytes * 1e-6,
            flops * 1e-6,
            1e3 * bound,
            t / bound.max(1e-12)
        );
    }
    println!(
        "| all kernels | | {:.2} | | | {:.3} | {:.0}x |",
        1e3 * device,
        1e3 * bound_total,
        device / bound_total.max(1e-12)
    );
    println!(
        "{w}x{h}: render {:.1} ms wall (submits and waits included), {:.1} ms on the device",
        1e3 * wall,
        1e3 * device
    );
}

/// The map camera scaled to `w x h` (pixel centres at +0.5, so the intrinsics scale as
/// the image does).
fn scaled(cam: &PinholeCamera, w: u32, h: u32) -> PinholeCamera {
    let (sx, sy) = (w as f64 / cam.width as f64, h as f64 / cam.height as f64);
    PinholeCamera {
        fx: cam.fx * sx,
        fy: cam.fy * sy,
        cx: cam.cx * sx,
        cy: cam.cy * sy,
        width: w,
        height: h,
    }
}

/// Gaussians whose centre lies in front of the near plane and inside the image: the work a
/// frustum cull would keep (a Gaussian just outside can still reach in; this counts none).
fn centres_in_view(
    gaussians: &[Gaussian],
    cam: &PinholeCamera,
    pose: &gsreloc::geom::CameraToWorld,
) -> usize {
    let w2c = pose.inverse();
    gaussians
        .iter()
        .filter(|g| {
            let p = Vector3::new(g.mean[0] as f64, g.mean[1] as f64, g.mean[2] as f64);
            let pc = w2c.world_to_camera_point(&p);
            pc.z > NEAR
                && cam.project(&pc).is_some_and(|uv| {
                    (0.0..cam.width as f64).contains(&uv.x)
                        && (0.0..cam.height as f64).contains(&uv.y)
                })
        })
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_half_size_camera_keeps_its_view() {
        let cam = PinholeCamera {
            fx: 552.554,
            fy: 552.554,
            cx: 682.05,
            cy: 238.77,
            width: 1408,
            height: 376,
        };
        let half = scaled(&cam, 704, 188);
        // A point projects to the same place relative to the image at either size.
        let p = Vector3::new(1.3, -0.4, 7.0);
        let (a, b) = (cam.project(&p).unwrap(), half.project(&p).unwrap());
        assert!((a.x / 1408.0 - b.x / 704.0).abs() < 1e-12);
        assert!((a.y / 376.0 - b.y / 188.0).abs() < 1e-12);
    }

    #[test]
    fn sort_passes_add_up_and_the_scan_is_counted_once() {
        let c = Counts {
            gaussians: 1000.0,
            projected: 800.0,
            sorted: 600.0,
            in_view: 500.0,
            intersections: 5000.0,
            pixels: 64.0 * 64.0,
            tiles: 64.0,
        };
        let one = kernel_cost(DEPTH_SORT[1], 1.0, &c);
        let four = kernel_cost(DEPTH_SORT[1], 4.0, &c);
        assert_eq!((4.0 * one.0, 4.0 * one.1), four);
        // Placing moves what counting does and writes each intersection's slot besides.
        let count = kernel_cost(BINNING[0], 1.0, &c);
        let place = kernel_cost(BINNING[2], 1.0, &c);
        assert_eq!(place.0 - count.0, 4.0 * c.intersections);
        assert_eq!(kernel_cost("scan", 2.0, &c), kernel_cost("scan", 30.0, &c));
        assert_eq!(kernel_cost("unknown", 1.0, &c), (0.0, 0.0));
        // The sort orders only the slots that emit a tile; the compaction reads every
        // projected one; the projection reads only the blocks kept.
        assert_eq!(kernel_cost(DEPTH_SORT[0], 1.0, &c).0, 4.0 * c.sorted);
        assert_eq!(
            kernel_cost("compact", 1.0, &c).0,
            8.0 * c.projected + 12.0 * c.sorted
        );
        assert_eq!(
            kernel_cost("project", 1.0, &c).1,
            PROJECT_FLOPS * c.projected
        );
    }
}
