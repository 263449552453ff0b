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

/// Appends to `out` the columns `[max_shift - shift, width - max_shift - shift)` of the
/// row-major `image`: the candidate's content moved `shift` pixels to the right, cut to the
/// `width - 2 max_shift` columns every shift in `±max_shift` shares.
pub fn push_shifted_crop(
    image: &[f32],
    width: usize,
    max_shift: usize,
    shift: i32,
    out: &mut Vec<f32>,
) {
    let start = (max_shift as i32 - shift) as usize;
    let cols = width - 2 * max_shift;
    for row in image.chunks_exact(width) {
        out.extend_from_slice(&row[start..start + cols]);
    }
}

/// NCC tolerant to a horizontal shift, the reference: the best over `s` in `±max_shift` of
/// the query's centre columns against the candidate moved `s` pixels to the right, with that
/// `s` (the first of equal scores). A camera turned about its vertical axis sees the same
/// view moved sideways, so a candidate scored this way stands for every yaw within
/// `max_shift / f` of its own, and the shift says which.
pub fn ncc_shifted(query: &[f32], candidate: &[f32], width: usize, max_shift: usize) -> (f32, i32) {
    let mut centre = Vec::new();
    push_shifted_crop(query, width, max_shift, 0, &mut centre);
    let mut best = (f32::NEG_INFINITY, 0);
    let mut moved = Vec::with_capacity(centre.len());
    for s in -(max_shift as i32)..=max_shift as i32 {
        moved.clear();
        push_shifted_crop(candidate, width, max_shift, s, &mut moved);
        let score = ncc_one(&centre, &moved);
        if score > best.0 {
            best = (score, s);
        }
    }
    best
}

/// Each pixel of the row-major `data` less the mean of the window of `radius` around it,
/// over the window's spread (clipped to the image; a floor on the spread keeps flat windows
/// flat): the image with its local brightness and contrast taken out, so that a surface lit
/// by another sun, brighter or darker as a whole, looks as it did.
pub fn locally_normalised(data: &[f32], w: usize, h: usize, radius: usize) -> Vec<f32> {
    // Integral images of the values and their squares, one row and column of zeros first.
    let mut s1 = vec![0.0f64; (w + 1) * (h + 1)];
    let mut s2 = vec![0.0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        for x in 0..w {
            let v = data[y * w + x] as f64;
            let k = (y + 1) * (w + 1) + x + 1;
            s1[k] = v + s1[k - 1] + s1[k - w - 1] - s1[k - w - 2];
            s2[k] = v * v + s2[k - 1] + s2[k - w - 1] - s2[k - w - 2];
        }
    }
    let r = radius;
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
            let sum = |s: &[f64]| {
                s[y1 * (w + 1) + x1] - s[y0 * (w + 1) + x1] - s[y1 * (w + 1) + x0]
                    + s[y0 * (w + 1) + x0]
            };
            let n = ((y1 - y0) * (x1 - x0)) as f64;
            let mean = sum(&s1) / n;
            let var = (sum(&s2) / n - mean * mean).max(0.0);
            out.push(((data[y * w + x] as f64 - mean) / (var.sqrt() + 0.02)) as f32);
        }
    }
    out
}

/// The search's image of a luma image: with its local contrast taken out in windows of
/// `radius` (`locally_normalised`), or the luma itself for 0.
pub fn search_image(luma: Vec<f32>, w: usize, h: usize, radius: usize) -> Vec<f32> {
    match radius {
        0 => luma,
        r => locally_normalised(&luma, w, h, r),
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

/// `ncc_shifted` on the GPU for a batch of candidates: the NCC kernel scores the query's
/// centre columns against every candidate's `2 max_shift + 1` shifted crops in one dispatch.
pub struct ShiftedNcc {
    ncc: GpuNcc,
    width: usize,
    height: usize,
    max_shift: usize,
    centre: Vec<f32>,
    crops: Vec<f32>,
    scores: Vec<f32>,
}

impl ShiftedNcc {
    /// The kernel's image size and capacity for `max_candidates` images of
    /// `width x height` shifted by up to `max_shift`.
    fn kernel_shape(
        width: u32,
        height: u32,
        max_shift: u32,
        max_candidates: u32,
    ) -> GpuResult<(u32, u32, u32)> {
        if width <= 2 * max_shift {
            return Err(GpuError::InvalidUse {
                what: "ShiftedNcc::new",
                detail: format!(
                    "images {width} pixels wide cannot be shifted by ±{max_shift}: the crops \
                     would be empty"
                ),
            });
        }
        Ok((
            width - 2 * max_shift,
            height,
            max_candidates * (2 * max_shift + 1),
        ))
    }

    /// Device-local bytes the kernel's buffers take (its host-visible staging takes as much).
    pub fn bytes(width: u32, height: u32, max_shift: u32, max_candidates: u32) -> u64 {
        let (w, h, k) = Self::kernel_shape(width, height, max_shift, max_candidates).unwrap_or((
            width,
            height,
            max_candidates,
        ));
        (w as u64 * h as u64 * (k as u64 + 1) + k as u64) * 4
    }

    pub fn new(
        gpu: &Gpu,
        arena: &Arena,
        width: u32,
        height: u32,
        max_shift: u32,
        max_candidates: u32,
    ) -> GpuResult<ShiftedNcc> {
        let (w, h, k) = Self::kernel_shape(width, height, max_shift, max_candidates)?;
        Ok(ShiftedNcc {
            ncc: GpuNcc::new(gpu, arena, w, h, k)?,
            width: width as usize,
            height: height as usize,
            max_shift: max_shift as usize,
            centre: Vec::with_capacity((w * h) as usize),
            crops: Vec::with_capacity((w * h * k) as usize),
            scores: Vec::with_capacity(k as usize),
        })
    }

    pub fn max_shift(&self) -> usize {
        self.max_shift
    }

    /// The best score and its shift for each image of `candidates` against `query`, as
    /// `ncc_shifted` gives them.
    pub fn score(
        &mut self,
        query: &[f32],
        candidates: &[f32],
        out: &mut Vec<(f32, i32)>,
    ) -> GpuResult<()> {
        let n = self.width * self.height;
        if query.len() != n || candidates.len() % n != 0 {
            return Err(GpuError::InvalidUse {
                what: "ShiftedNcc::score",
                detail: format!(
                    "a query of {} and candidates of {} values for {}x{} images",
                    query.len(),
                    candidates.len(),
                    self.width,
                    self.height
                ),
            });
        }
        let s = self.max_shift as i32;
        self.centre.clear();
        push_shifted_crop(query, self.width, self.max_shift, 0, &mut self.centre);
        self.crops.clear();
        for image in candidates.chunks_exact(n) {
            for shift in -s..=s {
                push_shifted_crop(image, self.width, self.max_shift, shift, &mut self.crops);
            }
        }
        self.scores.clear();
        self.scores
            .resize(self.crops.len() / self.centre.len(), 0.0);
        self.ncc
            .score(&self.centre, &self.crops, &mut self.scores)?;
        out.clear();
        for per_image in self.scores.chunks_exact(2 * self.max_shift + 1) {
            let mut best = (f32::NEG_INFINITY, 0);
            for (i, &score) in per_image.iter().enumerate() {
                if score > best.0 {
                    best = (score, i as i32 - s);
                }
            }
            out.push(best);
        }
        Ok(())
    }
}
