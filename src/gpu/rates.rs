//! What the device can do at best, measured on it: the memory bandwidth of a buffer copy
//! and the rate of fused multiply-adds. A kernel's time against these says how far it is
//! from its bound (`gsreloc bench render --map`).

use std::time::Instant;

use super::arena::{Arena, ArenaCapacities, MemoryKind};
use super::context::Gpu;
use super::error::GpuResult;
use super::kernel::Kernel;
use super::stream::Stream;

/// Bytes of each of the two copy buffers.
const COPY_BYTES: u64 = 32 << 20;
/// Invocations and rounds of the FMA kernel (64 flops a round; the rounds stay under
/// lavapipe's 65,535 loop iterations).
const FMA_INVOCATIONS: u32 = 64 * 256;
const FMA_ROUNDS: u32 = 4096;

/// The device's best rates, each the best of a few runs.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct DeviceRates {
    /// Bytes read plus bytes written per second by a device-local buffer copy.
    pub bandwidth_bytes_per_s: f64,
    /// Flops per second of independent vec4 FMAs (an FMA counts two).
    pub flops_per_s: f64,
}

impl DeviceRates {
    /// Device-local bytes [`measure`] needs, beyond what the caller's own arena holds.
    pub fn arena() -> ArenaCapacities {
        ArenaCapacities {
            device_local: 2 * COPY_BYTES + FMA_INVOCATIONS as u64 * 4 + (1 << 20),
            host_visible: 1 << 20,
        }
    }

    /// The time `bytes` moved and `flops` done take at best, seconds: the larger of the two.
    pub fn bound_s(&self, bytes: f64, flops: f64) -> f64 {
        (bytes / self.bandwidth_bytes_per_s).max(flops / self.flops_per_s)
    }
}

/// Measures the rates on `gpu`, in an arena of its own ([`DeviceRates::arena`]).
pub fn measure(gpu: &Gpu) -> GpuResult<DeviceRates> {
    let arena = Arena::new(gpu, DeviceRates::arena())?;
    let src = arena.buffer(MemoryKind::DeviceLocal, COPY_BYTES)?;
    let dst = arena.buffer(MemoryKind::DeviceLocal, COPY_BYTES)?;
    let out = arena.buffer(MemoryKind::DeviceLocal, FMA_INVOCATIONS as u64 * 4)?;
    let fma = Kernel::embedded(gpu, "bench_fma", 1, 8)?.bind(&[&out])?;
    let mut stream = Stream::new(gpu, 4)?;

    let mut best_copy = f64::INFINITY;
    for _ in 0..3 {
        stream.begin()?;
        stream.fill(&src, 0x3f80_0000)?;
        stream.submit_and_wait()?;
        stream.begin()?;
        stream.copy(&src, &dst, COPY_BYTES)?;
        let start = Instant::now();
        stream.submit_and_wait()?;
        best_copy = best_copy.min(start.elapsed().as_secs_f64());
    }

    let mut best_fma = f64::INFINITY;
    let push: [u32; 2] = [FMA_ROUNDS, 1.0f32.to_bits()];
    for _ in 0..3 {
        stream.begin()?;
        stream.dispatch(
            &fma,
            bytemuck::cast_slice(&push),
            [FMA_INVOCATIONS / 64, 1, 1],
            "fma",
        )?;
        let start = Instant::now();
        let timings = stream.submit_and_wait()?;
        // The dispatch's own timestamps where the device has them, else the host's clock.
        let s = timings
            .first()
            .map(|t| t.nanoseconds * 1e-9)
            .filter(|&s| s > 0.0)
            .unwrap_or_else(|| start.elapsed().as_secs_f64());
        best_fma = best_fma.min(s);
    }
    let flops = FMA_INVOCATIONS as f64 * FMA_ROUNDS as f64 * 64.0;
    Ok(DeviceRates {
        bandwidth_bytes_per_s: 2.0 * COPY_BYTES as f64 / best_copy,
        flops_per_s: flops / best_fma,
    })
}
