//! `gsreloc info`: the device, the limits that matter, the arena and the embedded kernels.

use gsreloc::gpu::{shaders, MemoryKind};

use super::{open_gpu, ArenaArgs};

#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    #[command(flatten)]
    pub arena: ArenaArgs,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Check a tile set (every checksum) and summarise it instead of the device.
    #[arg(long)]
    pub map: Option<std::path::PathBuf>,
}

fn map_info(dir: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let set = gsreloc::map::TileSet::open(dir)?;
    set.verify_all()?;
    let m = &set.manifest;
    let bytes = m.voxel_file.bytes + m.gaussian_file.bytes;
    let per = bytes as f64 / m.gaussians.max(1) as f64;
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({ "map": dir.display().to_string(), "manifest": m, "bytes_per_gaussian": per, "checked": true })
            )?
        );
        return Ok(());
    }
    println!(
        "map:                {} ({} version {}, every checksum checked)",
        dir.display(),
        m.format,
        m.version
    );
    println!("voxels:             {} of {} m", m.voxels, m.voxel_size);
    println!(
        "gaussians:          {} ({per:.1} bytes each with the voxel table)",
        m.gaussians
    );
    println!(
        "bounds:             x {:.1}..{:.1}, y {:.1}..{:.1}, z {:.1}..{:.1} m",
        m.bounds_min[0],
        m.bounds_max[0],
        m.bounds_min[1],
        m.bounds_max[1],
        m.bounds_min[2],
        m.bounds_max[2]
    );
    println!(
        "source:             {} {} frames {}",
        m.source.dataset, m.source.sequence, m.source.frames
    );
    if let Some(c) = &m.source.camera {
        println!(
            "camera:             {}x{}, fx {:.2} fy {:.2} cx {:.2} cy {:.2}",
            c.width, c.height, c.fx, c.fy, c.cx, c.cy
        );
    }
    match set.road() {
        Some(road) => {
            let (_, cell, nx, ny, z) = road.parts();
            let known = z.iter().filter(|v| v.is_finite()).count();
            println!("road:               {nx} x {ny} cells of {cell} m, {known} with a height");
        }
        None => println!("road:               none (the tracker takes it from the Gaussians)"),
    }
    Ok(())
}

fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64)
}

pub fn run(args: &InfoArgs) -> anyhow::Result<()> {
    if let Some(dir) = &args.map {
        return map_info(dir, args.json);
    }
    let devices = gsreloc::gpu::list_devices()?;
    let (gpu, arena) = open_gpu(&args.arena)?;
    let info = gpu.info();
    let kernels: Vec<&str> = shaders::ALL.iter().map(|(n, _)| *n).collect();
    let onnx = onnx_status();
    if args.json {
        let report = serde_json::json!({
            "devices": devices,
            "device": info,
            "arena": arena.capacities(),
            "memory_allocations": gpu.memory_allocations(),
            "pipeline_cache_bytes": gpu.pipeline_cache_bytes(),
            "kernels": kernels,
            "onnx_runtime": onnx,
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!("devices:                  {}", devices.join("; "));
    println!(
        "device:                   {} ({}), Vulkan {}",
        info.name, info.kind, info.api_version
    );
    println!("compute queue family:     {}", info.queue_family);
    println!(
        "shared memory:            {} bytes",
        info.max_shared_memory_bytes
    );
    println!(
        "max storage-buffer range: {} ({} bytes)",
        mib(info.max_storage_buffer_range as u64),
        info.max_storage_buffer_range
    );
    println!(
        "max texel-buffer view:    {} texels",
        info.max_texel_buffer_elements
    );
    println!(
        "max allocation:           {}",
        mib(info.max_memory_allocation_size)
    );
    println!(
        "workgroup:                {} invocations, counts {:?}",
        info.max_workgroup_invocations, info.max_workgroup_count
    );
    println!("subgroup size:            {}", info.subgroup_size);
    println!(
        "float32 atomic add:       {}",
        if info.float32_atomic_add { "yes" } else { "no" }
    );
    println!(
        "timestamps:               {}",
        if info.timestamps {
            format!("yes, {} ns per tick", info.timestamp_period_ns)
        } else {
            "no".into()
        }
    );
    println!(
        "validation layers:        {}",
        if info.validation_enabled { "on" } else { "off" }
    );
    println!(
        "arena:                    device-local {}, host-visible {} ({} allocations)",
        mib(arena.capacity(MemoryKind::DeviceLocal)),
        mib(arena.capacity(MemoryKind::HostVisible)),
        gpu.memory_allocations()
    );
    println!("kernels:                  {}", kernels.join(", "));
    println!("onnx runtime:             {onnx}");
    Ok(())
}

#[cfg(feature = "onnx")]
fn onnx_status() -> String {
    match gsreloc::onnx::runtime_version() {
        Ok(v) => format!("ONNX Runtime {v}"),
        Err(e) => format!("not available: {e}"),
    }
}

#[cfg(not(feature = "onnx"))]
fn onnx_status() -> String {
    "not built in (feature `onnx` off)".into()
}
