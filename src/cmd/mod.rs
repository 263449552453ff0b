//! One file per subcommand; each parses its arguments and calls the library.

pub mod bench;
pub mod bench_render_map;
pub mod bench_tiles;
pub mod bench_track;
pub mod demo;
pub mod eval;
pub mod eval_baseline;
pub mod eval_live;
pub mod info;
pub mod keys;
pub mod localize;
pub mod render;
pub mod track;

use gsreloc::gpu::{Arena, ArenaCapacities, Gpu, GpuConfig};

/// Arena capacities on the command line, in MiB.
#[derive(clap::Args, Debug, Clone)]
pub struct ArenaArgs {
    /// Device-local arena, MiB.
    #[arg(long, default_value_t = 256)]
    pub device_local_mib: u64,
    /// Host-visible arena, MiB.
    #[arg(long, default_value_t = 64)]
    pub host_visible_mib: u64,
}

impl ArenaArgs {
    pub fn capacities(&self) -> ArenaCapacities {
        ArenaCapacities {
            device_local: self.device_local_mib << 20,
            host_visible: self.host_visible_mib << 20,
        }
    }
}

/// Where the pipeline cache lives between runs: `GSRELOC_PIPELINE_CACHE`, else
/// `$XDG_CACHE_HOME/gsreloc/pipelines.bin` or `~/.cache/gsreloc/pipelines.bin`.
pub fn pipeline_cache_file() -> Option<std::path::PathBuf> {
    use std::path::PathBuf;
    if let Some(p) = std::env::var_os("GSRELOC_PIPELINE_CACHE") {
        return Some(PathBuf::from(p));
    }
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))?;
    Some(base.join("gsreloc").join("pipelines.bin"))
}

/// The device (by `GSRELOC_DEVICE` or the default ranking) and its arena.
pub fn open_gpu(arena: &ArenaArgs) -> anyhow::Result<(Gpu, Arena)> {
    open_gpu_with(arena.capacities())
}

/// The same with capacities computed by the caller.
pub fn open_gpu_with(capacities: ArenaCapacities) -> anyhow::Result<(Gpu, Arena)> {
    let gpu = open_device()?;
    let arena = Arena::new(&gpu, capacities)?;
    Ok((gpu, arena))
}

/// The device alone, for callers whose parts carve their own arenas.
pub fn open_device() -> anyhow::Result<Gpu> {
    let config = GpuConfig {
        pipeline_cache_file: pipeline_cache_file(),
        ..GpuConfig::default()
    };
    Ok(Gpu::new(&config)?)
}

/// Saves the pipeline cache for the next run; a failure only warns (the cache is an
/// optimisation).
pub fn save_pipeline_cache(gpu: &Gpu) {
    if let Some(path) = pipeline_cache_file() {
        if let Err(e) = gpu.save_pipeline_cache(&path) {
            tracing::warn!("pipeline cache not saved: {e}");
        }
    }
}

/// `dir/queries.csv` (the folder made first) with its `header` line written: the per-query
/// table of the relocalization evaluations (which need OpenCV).
#[cfg(feature = "opencv")]
pub fn queries_csv(dir: &std::path::Path, header: &str) -> anyhow::Result<std::fs::File> {
    use anyhow::Context;
    use std::io::Write;
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let path = dir.join("queries.csv");
    let mut csv = std::fs::File::create(&path)
        .with_context(|| format!("{}: cannot create", path.display()))?;
    writeln!(csv, "{header}").with_context(|| format!("{}: cannot write", path.display()))?;
    Ok(csv)
}
