//! `gsreloc bench map`: what a tile set costs a vehicle. Opening it (the manifest and the
//! region index), the resident memory after the open, and a submap's gather (the regions
//! within its radius, their voxel records and Gaussians, CRC-checked) with the bytes it
//! reads. `--synthetic-km N` writes a city of N km of road by copying the map's regions
//! over a grid, and measures both side by side, each in a process of its own, so that the
//! growth with the city's size shows.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use gsreloc::map::tileset::{write_replicated, REGION_M};
use gsreloc::map::TileSet;

#[derive(clap::Args, Debug)]
pub struct MapBenchArgs {
    /// The tile set.
    #[arg(long)]
    pub map: PathBuf,
    #[arg(long, default_value_t = 20)]
    pub repeats: u32,
    /// Radius of the submap gathered after opening, metres.
    #[arg(long, default_value_t = 150.0)]
    pub radius: f64,
    /// Write a city of this many kilometres of road (copies of `--map`) to `--out` and
    /// measure it beside `--map`.
    #[arg(long, requires_all = ["out", "km_per_copy"])]
    pub synthetic_km: Option<f64>,
    /// The kilometres of road one copy of `--map` holds: its drive's length (the demo map's
    /// is 0.329 km, frames 0-349 of the synthetic town's map drive).
    #[arg(long)]
    pub km_per_copy: Option<f64>,
    /// Where the synthetic city goes (a new folder, or one this bench wrote).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Where the submap is gathered, `x,y` metres (default: the centre of the set's bounds;
    /// a synthetic city and its map are both gathered at the map's).
    #[arg(long, value_parser = parse_xy)]
    pub at: Option<[f64; 2]>,
}

fn parse_xy(s: &str) -> Result<[f64; 2], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|p| p.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| format!("{s:?}: {e}"))?;
    match v[..] {
        [x, y] if x.is_finite() && y.is_finite() => Ok([x, y]),
        _ => Err(format!("{s:?}: expected x,y in metres")),
    }
}

/// The centre of a set's bounds, x and y.
fn centre_of(set: &TileSet) -> [f64; 2] {
    let m = &set.manifest;
    [
        (m.bounds_min[0] + m.bounds_max[0]) / 2.0,
        (m.bounds_min[1] + m.bounds_max[1]) / 2.0,
    ]
}

pub fn run(a: &MapBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.repeats > 0, "--repeats must be positive");
    let (Some(km), Some(per_copy), Some(out)) = (a.synthetic_km, a.km_per_copy, &a.out) else {
        return measure(&a.map, a.at, a.radius, a.repeats);
    };
    anyhow::ensure!(
        km > 0.0 && per_copy > 0.0,
        "--synthetic-km {km} and --km-per-copy {per_copy}: expected positive lengths"
    );
    // A folder not made by this bench is not replaced.
    if out.exists() {
        let ours =
            TileSet::open(out).is_ok_and(|s| s.manifest.source.dataset.contains(" copies of "));
        anyhow::ensure!(
            ours,
            "{} exists and is not a synthetic city this bench wrote: left as it is",
            out.display()
        );
    }
    let base = TileSet::open(&a.map)?;
    // The map's centre lies in the city's first copy: the same gather in both.
    let at = a.at.unwrap_or_else(|| centre_of(&base));
    let copies = (km / per_copy).ceil() as usize;
    let step = region_aligned_extent(&base);
    // Copies on a square grid, as a city's streets lie, not on one 1,000 km line (whose
    // far end would lose centimetres in a 32-bit float coordinate).
    let columns = (copies as f64).sqrt().ceil() as usize;
    let bytes =
        copies as u64 * (base.manifest.voxel_file.bytes + base.manifest.gaussian_file.bytes);
    println!(
        "writing {} ({copies} copies of {}, {km} km of road at {per_copy} km a copy, {columns} a row, {:.1} x {:.1} km; {:.1} GB)",
        out.display(),
        a.map.display(),
        columns as f64 * step[0] / 1e3,
        copies.div_ceil(columns) as f64 * step[1] / 1e3,
        bytes as f64 / 1e9
    );
    let bar = gsreloc::progress::Progress::new("writing the city", copies as u64);
    let t0 = Instant::now();
    write_replicated(out, &base, (copies, columns), step, &|done| {
        bar.report("copies", done as u64, copies as u64)
    })?;
    bar.finish();
    drop(base);
    println!("written in {:.0} s", t0.elapsed().as_secs_f64());
    // Each set measured by a process of its own: what it holds after the open is the set's.
    for dir in [&a.map, out] {
        let exe = std::env::current_exe().context("finding this binary")?;
        let run = Command::new(exe)
            .args([
                "bench",
                "map",
                "--repeats",
                &a.repeats.to_string(),
                "--radius",
                &a.radius.to_string(),
                &format!("--at={},{}", at[0], at[1]),
                "--map",
            ])
            .arg(dir)
            .output()?;
        anyhow::ensure!(
            run.status.success(),
            "measuring {}: {}",
            dir.display(),
            String::from_utf8_lossy(&run.stderr)
        );
        print!("{}", String::from_utf8_lossy(&run.stdout));
    }
    Ok(())
}

/// The base's width and height in whole regions (plus one), metres: a copy that far on
/// shares no region with it.
fn region_aligned_extent(set: &TileSet) -> [f64; 2] {
    let m = &set.manifest;
    let size = if m.region_size > 0.0 {
        m.region_size
    } else {
        REGION_M
    };
    let cells = |lo: f64, hi: f64| ((hi / size).floor() - (lo / size).floor() + 1.0) * size;
    [
        cells(m.bounds_min[0], m.bounds_max[0]),
        cells(m.bounds_min[1], m.bounds_max[1]),
    ]
}

/// One set: its open, the memory after it, and a submap's gather at `at` (default: the
/// centre of its bounds), each the mean of `repeats`.
fn measure(map: &Path, at: Option<[f64; 2]>, radius: f64, repeats: u32) -> anyhow::Result<()> {
    let before = gsreloc::daemon::metrics::resident_kib();
    let t = Instant::now();
    let set = TileSet::open(map)?;
    let first_open = t.elapsed().as_secs_f64();
    let after = gsreloc::daemon::metrics::resident_kib();
    let m = set.manifest.clone();
    let centre = at.unwrap_or_else(|| centre_of(&set));
    println!(
        "map {}: {} Gaussians in {} voxels and {} regions ({:.0} MB)",
        map.display(),
        m.gaussians,
        m.voxels,
        m.regions,
        (m.voxel_file.bytes + m.gaussian_file.bytes) as f64 / 1e6
    );
    println!(
        "  resident after the open: {:.1} MB (the process before it: {:.1} MB); first open {:.2} ms",
        after as f64 / 1024.0,
        before as f64 / 1024.0,
        1e3 * first_open
    );
    drop(set);
    let t = Instant::now();
    for _ in 0..repeats {
        TileSet::open(map)?;
    }
    let open_s = t.elapsed().as_secs_f64() / repeats as f64;
    println!(
        "  open (manifest, region index, file headers): {:.2} ms",
        1e3 * open_s
    );
    // A fresh open each time, so every gather checks its regions' voxel records first.
    let (mut gather_s, mut touched) = (0.0, Touched::default());
    for _ in 0..repeats {
        let set = TileSet::open(map)?;
        let t = Instant::now();
        touched = gather(&set, centre, radius)?;
        gather_s += t.elapsed().as_secs_f64();
    }
    println!(
        "  gather within {radius} m of ({:.0}, {:.0}): {:.2} ms; {} Gaussians of {} voxels in {} regions, {:.1} MB read",
        centre[0],
        centre[1],
        1e3 * gather_s / repeats as f64,
        touched.gaussians,
        touched.voxels,
        touched.regions,
        touched.bytes as f64 / 1e6
    );
    Ok(())
}

#[derive(Default)]
struct Touched {
    regions: usize,
    voxels: usize,
    gaussians: usize,
    /// Voxel records of the regions touched and the Gaussians taken.
    bytes: u64,
}

fn gather(set: &TileSet, centre: [f64; 2], radius: f64) -> anyhow::Result<Touched> {
    let hits = set.within(centre[0], centre[1], radius)?;
    let voxels: Vec<usize> = hits.iter().map(|&(v, _)| v).collect();
    let gaussians: usize = set
        .gaussians_of_each(&voxels)?
        .iter()
        .map(|g| g.len())
        .sum();
    let regions = set.regions_within(centre[0], centre[1], radius);
    let records: u64 = regions
        .iter()
        .map(|&r| set.regions()[r].voxels as u64)
        .sum();
    Ok(Touched {
        regions: regions.len(),
        voxels: voxels.len(),
        gaussians,
        bytes: records * 32 + gaussians as u64 * gsreloc::splat::gaussian::GAUSSIAN_BYTES,
    })
}
