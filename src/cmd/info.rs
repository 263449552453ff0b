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
}

fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64)
}

pub fn run(args: &InfoArgs) -> anyhow::Result<()> {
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
