//! Zero-normalised cross-correlation (NCC) of one query image against a batch of candidate
//! images: the score the relocalization search ranks rendered poses by.
//!
//! `ncc_cpu` is the specification; `GpuNcc` runs `shaders-glsl/ncc.comp` and is tested
//! against it.

use crate::gpu::{
    Arena, BoundKernel, Buffer, DispatchTiming, Gpu, GpuError, GpuResult, Kernel, MemoryKind,
    Stream,
};

/// Below this per-pixel variance (intensity in [0, 1], so a standard deviation of 1e-4, far
/// under one 8-bit step) an image is flat and its NCC is defined as 0 rather than NaN.
pub const MIN_VARIANCE: f32 = 1e-8;

/// Mirrors `NccParams` in `shaders-glsl/ncc_types.glsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub struct NccParams {
    pub pixel_count: u32,
    pub candidate_count: u32,
    pub min_variance: f32,
    pub pad0: u32,
}

/// NCC of `query` against one `candidate` of the same length, in f64: the reference.
pub fn ncc_one(query: &[f32], candidate: &[f32]) -> f32 {
    assert_eq!(
        query.len(),
        candidate.len(),
        "NCC of images of different sizes"
    );
    let n = query.len() as f64;
    if query.is_empty() {
        return 0.0;
    }
    let mean_q = query.iter().map(|&v| v as f64).sum::<f64>() / n;
    let mean_r = candidate.iter().map(|&v| v as f64).sum::<f64>() / n;
    let (mut qr, mut qq, mut rr) = (0.0f64, 0.0f64, 0.0f64);
    for (&q, &r) in query.iter().zip(candidate) {
        let dq = q as f64 - mean_q;
        let dr = r as f64 - mean_r;
        qr += dq * dr;
        qq += dq * dq;
        rr += dr * dr;
    }
    let min = MIN_VARIANCE as f64;
    if qq / n < min || rr / n < min {
        return 0.0;
    }
    (qr / (qq * rr).sqrt()).clamp(-1.0, 1.0) as f32
}

/// NCC of `query` against each of the `batch.len() / query.len()` images in `batch`.
pub fn ncc_cpu(query: &[f32], batch: &[f32], scores: &mut [f32]) {
    let n = query.len();
    for (k, score) in scores.iter_mut().enumerate() {
        *score = ncc_one(query, &batch[k * n..(k + 1) * n]);
    }
}

/// `count` seeded grayscale images in [0, 1] with structure at several scales plus noise, so
/// that NCC scores spread over (-1, 1): test and benchmark data.
pub fn structured_images(seed: u64, width: u32, height: u32, count: u32) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let n = (width * height) as usize;
    let mut out = vec![0.0f32; n * count as usize];
    for img in out.chunks_mut(n) {
        let fx = rng.random_range(0.02..0.3f32);
        let fy = rng.random_range(0.02..0.3f32);
        let phase = rng.random_range(0.0..std::f32::consts::TAU);
        for (i, v) in img.iter_mut().enumerate() {
            let (x, y) = ((i as u32 % width) as f32, (i as u32 / width) as f32);
            let wave = 0.5 + 0.3 * (fx * x + phase).sin() * (fy * y).cos();
            *v = (wave + rng.random_range(-0.2..0.2f32)).clamp(0.0, 1.0);
        }
    }
    out
}

/// The NCC kernel with its buffers, sized once for `width x height` and `max_candidates`.
pub struct GpuNcc {
    width: u32,
    height: u32,
    max_candidates: u32,
    bound: BoundKernel,
    query: Buffer,
    batch: Buffer,
    scores: Buffer,
    upload: Buffer,
    readback: Buffer,
    stream: Stream,
}

impl GpuNcc {
    pub fn new(
        gpu: &Gpu,
        arena: &Arena,
        width: u32,
        height: u32,
        max_candidates: u32,
    ) -> GpuResult<GpuNcc> {
        let pixels = width as u64 * height as u64;
        if pixels == 0 || max_candidates == 0 {
            return Err(GpuError::InvalidUse {
                what: "GpuNcc::new",
                detail: format!(
                    "{width}x{height} images and {max_candidates} candidates: all must be positive"
                ),
            });
        }
        let image_bytes = pixels * 4;
        let batch_bytes = image_bytes * max_candidates as u64;
        let max_range = gpu.info().max_storage_buffer_range as u64;
        if batch_bytes > max_range {
            return Err(GpuError::InvalidUse {
                what: "GpuNcc::new",
                detail: format!(
                    "a batch of {max_candidates} images of {width}x{height} is {batch_bytes} bytes, over the \
                     device's storage-buffer range of {max_range} bytes"
                ),
            });
        }
        let kernel = Kernel::embedded(gpu, "ncc", 3, std::mem::size_of::<NccParams>() as u32)?;
        let query = arena.buffer(MemoryKind::DeviceLocal, image_bytes)?;
        let batch = arena.buffer(MemoryKind::DeviceLocal, batch_bytes)?;
        let scores = arena.buffer(MemoryKind::DeviceLocal, max_candidates as u64 * 4)?;
        let upload = arena.buffer(MemoryKind::HostVisible, image_bytes + batch_bytes)?;
        let readback = arena.buffer(MemoryKind::HostVisible, max_candidates as u64 * 4)?;
        let bound = kernel.bind(&[&query, &batch, &scores])?;
        let stream = Stream::new(gpu, 4)?;
        Ok(GpuNcc {
            width,
            height,
            max_candidates,
            bound,
            query,
            batch,
            scores,
            upload,
            readback,
            stream,
        })
    }

    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    pub fn max_candidates(&self) -> u32 {
        self.max_candidates
    }

    /// The device-local batch buffer, `max_candidates` images back to back (the renderer
    /// writes its candidate views here).
    pub fn batch_buffer(&self) -> &Buffer {
        &self.batch
    }

    fn check_sizes(&self, query: &[f32], batch: &[f32], scores: &[f32]) -> GpuResult<u32> {
        let n = self.pixel_count();
        let bad = |detail: String| GpuError::InvalidUse {
            what: "GpuNcc::score",
            detail,
        };
        if query.len() != n {
            return Err(bad(format!(
                "the query has {} pixels, the kernel was made for {}x{} = {n}",
                query.len(),
                self.width,
                self.height
            )));
        }
        if batch.len() % n != 0 {
            return Err(bad(format!(
                "the batch of {} values is not a whole number of {n}-pixel images",
                batch.len()
            )));
        }
        let k = batch.len() / n;
        if k > self.max_candidates as usize {
            return Err(bad(format!(
                "{k} candidates exceed the capacity of {}",
                self.max_candidates
            )));
        }
        if scores.len() != k {
            return Err(bad(format!(
                "{} score slots for {k} candidates",
                scores.len()
            )));
        }
        Ok(k as u32)
    }

    /// Uploads `query` and `batch`, scores every candidate into `scores`, and returns the
    /// kernel's GPU time.
    pub fn score(
        &mut self,
        query: &[f32],
        batch: &[f32],
        scores: &mut [f32],
    ) -> GpuResult<Option<DispatchTiming>> {
        let k = self.check_sizes(query, batch, scores)?;
        if k == 0 {
            return Ok(None);
        }
        let image_bytes = (query.len() * 4) as u64;
        let batch_bytes = (batch.len() * 4) as u64;
        // The upload buffer holds the query, then the batch.
        self.upload.write_at(0, query)?;
        self.upload.write_at(image_bytes as usize, batch)?;
        self.stream.begin()?;
        self.stream.copy(&self.upload, &self.query, image_bytes)?;
        self.stream
            .copy_region(&self.upload, image_bytes, &self.batch, 0, batch_bytes)?;
        self.record_scoring(k)?;
        let timing = self.stream.submit_and_wait()?.first().copied();
        self.readback.read(scores)?;
        Ok(timing)
    }

    /// Scores the first `k` images already in the batch buffer against the query already
    /// uploaded: the path the search takes after rendering into `batch_buffer`.
    pub fn score_resident(
        &mut self,
        k: u32,
        scores: &mut [f32],
    ) -> GpuResult<Option<DispatchTiming>> {
        if k > self.max_candidates || scores.len() != k as usize {
            return Err(GpuError::InvalidUse {
                what: "GpuNcc::score_resident",
                detail: format!(
                    "{k} candidates with {} score slots and a capacity of {}",
                    scores.len(),
                    self.max_candidates
                ),
            });
        }
        self.stream.begin()?;
        self.record_scoring(k)?;
        let timing = self.stream.submit_and_wait()?.first().copied();
        self.readback.read(scores)?;
        Ok(timing)
    }

    fn record_scoring(&mut self, k: u32) -> GpuResult<()> {
        let params = NccParams {
            pixel_count: self.pixel_count() as u32,
            candidate_count: k,
            min_variance: MIN_VARIANCE,
            pad0: 0,
        };
        self.stream
            .dispatch(&self.bound, bytemuck::bytes_of(&params), [k, 1, 1], "ncc")?;
        self.stream.copy(&self.scores, &self.readback, k as u64 * 4)
    }
}
