//! One file per subcommand; each parses its arguments and calls the library.

pub mod bench;
pub mod demo;
pub mod info;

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

/// The device (by `GSRELOC_DEVICE` or the default ranking) and its arena.
pub fn open_gpu(arena: &ArenaArgs) -> anyhow::Result<(Gpu, Arena)> {
    let gpu = Gpu::new(&GpuConfig::default())?;
    let arena = Arena::new(&gpu, arena.capacities())?;
    Ok((gpu, arena))
}
