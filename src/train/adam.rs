//! Adam, with a learning rate per parameter kind: the CPU reference and the GPU kernel that
//! updates the renderer's Gaussians in place from the gradients of its backward pass.

use crate::gpu::{Arena, BoundKernel, Buffer, Gpu, GpuResult, Kernel, MemoryKind, Stream};
use crate::splat::gaussian::PARAMS;
use crate::splat::gpu::GpuSplatter;

/// Learning rates per parameter kind and the Adam constants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    pub lr_mean: f32,
    pub lr_scale: f32,
    pub lr_rotation: f32,
    pub lr_colour: f32,
    pub lr_opacity: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl Default for AdamConfig {
    /// The 3DGS paper's rates (the mean's for a scene of a few tens of metres).
    fn default() -> Self {
        AdamConfig {
            lr_mean: 1.6e-4 * 20.0,
            lr_scale: 5e-3,
            lr_rotation: 1e-3,
            lr_colour: 2.5e-3,
            lr_opacity: 5e-2,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
        }
    }
}

impl AdamConfig {
    fn rate(&self, k: usize) -> f32 {
        match k {
            0..=2 => self.lr_mean,
            3..=5 => self.lr_scale,
            6..=9 => self.lr_rotation,
            10..=12 => self.lr_colour,
            _ => self.lr_opacity,
        }
    }
}

/// Mirrors `AdamParams` in `shaders-glsl/adam_types.glsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AdamParams {
    pub count: u32,
    pub pad0: u32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    pub bias1: f32,
    pub bias2: f32,
    pub lr_mean: f32,
    pub lr_scale: f32,
    pub lr_rotation: f32,
    pub lr_colour: f32,
    pub lr_opacity: f32,
    pub pad: [f32; 4],
}

const _: () = assert!(std::mem::size_of::<AdamParams>() == 64);

/// The reference: one step `t` (from 1) over flat parameter, gradient and moment arrays.
pub fn adam_cpu(
    cfg: &AdamConfig,
    t: u32,
    params: &mut [f32],
    grads: &[f32],
    m1: &mut [f32],
    m2: &mut [f32],
) {
    let (b1, b2) = (cfg.beta1, cfg.beta2);
    let (bias1, bias2) = (1.0 - b1.powi(t as i32), 1.0 - b2.powi(t as i32));
    for i in 0..params.len() {
        let g = grads[i];
        m1[i] = b1 * m1[i] + (1.0 - b1) * g;
        m2[i] = b2 * m2[i] + (1.0 - b2) * g * g;
        params[i] -= cfg.rate(i % PARAMS) * (m1[i] / bias1) / ((m2[i] / bias2).sqrt() + cfg.eps);
    }
}

/// Adam state on the GPU for one renderer's Gaussians.
pub struct GpuAdam {
    bound: BoundKernel,
    stream: Stream,
    m1: Buffer,
    m2: Buffer,
    /// Host-visible, one moment array large: densification reads and rewrites the moments.
    staging: Buffer,
    step: u32,
}

impl GpuAdam {
    pub fn new(gpu: &Gpu, arena: &Arena, splat: &GpuSplatter) -> GpuResult<GpuAdam> {
        let n = splat.capacities().max_gaussians as u64 * PARAMS as u64 * 4;
        let m1 = arena.buffer(MemoryKind::DeviceLocal, n)?;
        let m2 = arena.buffer(MemoryKind::DeviceLocal, n)?;
        let staging = arena.buffer(MemoryKind::HostVisible, n)?;
        let kernel = Kernel::embedded(gpu, "adam", 4, std::mem::size_of::<AdamParams>() as u32)?;
        let bound = kernel.bind(&[splat.gaussian_buffer(), splat.gradient_buffer(), &m1, &m2])?;
        let mut stream = Stream::new(gpu, 4)?;
        stream.begin()?;
        stream.fill(&m1, 0)?;
        stream.fill(&m2, 0)?;
        stream.submit_and_wait()?;
        Ok(GpuAdam {
            bound,
            stream,
            m1,
            m2,
            staging,
            step: 0,
        })
    }

    /// Host-visible bytes [`GpuAdam::new`] takes for `max_gaussians` (add them to the arena).
    pub fn host_bytes(max_gaussians: u32) -> u64 {
        max_gaussians as u64 * PARAMS as u64 * 4
    }

    /// The two moments of the first `gaussians` Gaussians.
    pub fn download_moments(&mut self, gaussians: u32) -> GpuResult<[Vec<[f32; PARAMS]>; 2]> {
        let bytes = gaussians as u64 * PARAMS as u64 * 4;
        let mut out = [Vec::new(), Vec::new()];
        for (m, dst) in [&self.m1, &self.m2].into_iter().zip(out.iter_mut()) {
            if bytes == 0 {
                continue;
            }
            self.stream.begin()?;
            self.stream.copy(m, &self.staging, bytes)?;
            self.stream.submit_and_wait()?;
            *dst = vec![[0.0; PARAMS]; gaussians as usize];
            self.staging.read(dst)?;
        }
        Ok(out)
    }

    /// Replaces the moments (after densification changed the set of Gaussians).
    pub fn upload_moments(&mut self, moments: [&[[f32; PARAMS]]; 2]) -> GpuResult<()> {
        for (src, m) in moments.into_iter().zip([&self.m1, &self.m2]) {
            if src.is_empty() {
                continue;
            }
            self.staging.write(src)?;
            self.stream.begin()?;
            self.stream
                .copy(&self.staging, m, std::mem::size_of_val(src) as u64)?;
            self.stream.submit_and_wait()?;
        }
        Ok(())
    }

    /// One step over the first `gaussians` Gaussians with the gradients of the last backward pass.
    pub fn step(&mut self, cfg: &AdamConfig, gaussians: u32) -> GpuResult<()> {
        self.step += 1;
        let count = gaussians * PARAMS as u32;
        let p = AdamParams {
            count,
            pad0: 0,
            beta1: cfg.beta1,
            beta2: cfg.beta2,
            eps: cfg.eps,
            bias1: 1.0 - cfg.beta1.powi(self.step as i32),
            bias2: 1.0 - cfg.beta2.powi(self.step as i32),
            lr_mean: cfg.lr_mean,
            lr_scale: cfg.lr_scale,
            lr_rotation: cfg.lr_rotation,
            lr_colour: cfg.lr_colour,
            lr_opacity: cfg.lr_opacity,
            pad: [0.0; 4],
        };
        let groups = count.div_ceil(256).max(1);
        self.stream.begin()?;
        self.stream.dispatch(
            &self.bound,
            bytemuck::bytes_of(&p),
            [groups.min(65535), groups.div_ceil(65535), 1],
            "adam",
        )?;
        self.stream.submit_and_wait()?;
        Ok(())
    }

    /// Forgets the moments (after the set of Gaussians changes).
    pub fn reset(&mut self) -> GpuResult<()> {
        self.step = 0;
        self.stream.begin()?;
        self.stream.fill(&self.m1, 0)?;
        self.stream.fill(&self.m2, 0)?;
        self.stream.submit_and_wait()?;
        Ok(())
    }
}
