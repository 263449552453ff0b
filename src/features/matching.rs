//! Descriptor matching: mutual nearest neighbours by dot product, kept above a similarity.
//! `match_mutual_cpu` is the specification; `GpuMatcher` runs the nearest-neighbour search
//! as a kernel (both directions) and applies the same mutual test.

use crate::gpu::{
    Arena, BoundKernel, Buffer, Gpu, GpuError, GpuResult, Kernel, MemoryKind, Stream,
};

use super::Features;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// Index into the first set, into the second, and their similarity.
    pub a: u32,
    pub b: u32,
    pub similarity: f32,
}

/// Rows of B one workgroup scores (`MATCH_CHUNK_ROWS` in `shaders-glsl/match_types.glsl`).
pub const CHUNK_ROWS: u32 = 256;
/// Invocations a workgroup (`MATCH_GROUP`).
pub const GROUP: u32 = 64;
/// The descriptor lengths with an unrolled kernel (`shaders-glsl/match_nn_d*.comp`): XFeat's
/// 64 and SIFT's 128 floats, each with the rows of A an invocation holds (`MATCH_ROWS`).
/// Other lengths (ORB's 256 bits as floats) take [`ANY_DIM`].
pub const DIMS: [(usize, &str, u32); 2] = [(64, "match_nn_d64", 8), (128, "match_nn_d128", 4)];
/// The kernel for any length that is a multiple of 4, one row of A an invocation.
pub const ANY_DIM: (&str, u32) = ("match_nn_any", 1);

/// Mirrors `MatchParams` in `shaders-glsl/match_types.glsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
pub struct MatchParams {
    pub count_a: u32,
    pub count_b: u32,
    pub dim: u32,
    pub pad0: u32,
}

/// The nearest row of `b` for each row of `a` (ties to the lower index).
pub fn nearest_cpu(a: &[f32], b: &[f32], dim: usize) -> Vec<(u32, f32)> {
    a.chunks_exact(dim)
        .map(|ra| {
            let mut best = (u32::MAX, f32::NEG_INFINITY);
            for (j, rb) in b.chunks_exact(dim).enumerate() {
                let s: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
                if s > best.1 {
                    best = (j as u32, s);
                }
            }
            best
        })
        .collect()
}

/// Pairs that are each other's nearest neighbour with similarity at least `min_similarity`.
pub fn mutual(ab: &[(u32, f32)], ba: &[(u32, f32)], min_similarity: f32) -> Vec<Match> {
    ab.iter()
        .enumerate()
        .filter_map(|(i, &(j, s))| {
            let back = ba.get(j as usize)?;
            (back.0 == i as u32 && s >= min_similarity).then_some(Match {
                a: i as u32,
                b: j,
                similarity: s,
            })
        })
        .collect()
}

pub fn match_mutual_cpu(a: &Features, b: &Features, min_similarity: f32) -> Vec<Match> {
    if a.is_empty() || b.is_empty() || a.dim != b.dim {
        return Vec::new();
    }
    let ab = nearest_cpu(&a.descriptors, &b.descriptors, a.dim);
    let ba = nearest_cpu(&b.descriptors, &a.descriptors, a.dim);
    mutual(&ab, &ba, min_similarity)
}

/// The matcher on the GPU, sized for `max_keypoints` rows of up to `max_dim` floats.
pub struct GpuMatcher {
    gpu: Gpu,
    max_keypoints: u32,
    max_dim: u32,
    /// The kernel of each descriptor length met so far, bound both ways (built on first use:
    /// a kernel for 256 floats takes llvmpipe seconds to compile).
    kernels: Vec<(usize, u32, BoundKernel, BoundKernel)>,
    a: Buffer,
    b: Buffer,
    best_ab: Buffer,
    best_ba: Buffer,
    upload: Buffer,
    readback: Buffer,
    stream: Stream,
}

impl GpuMatcher {
    pub fn new(gpu: &Gpu, arena: &Arena, max_keypoints: u32, max_dim: u32) -> GpuResult<Self> {
        let rows = max_keypoints as u64 * max_dim as u64 * 4;
        let best = max_keypoints as u64 * max_keypoints.div_ceil(CHUNK_ROWS) as u64 * 8;
        Ok(GpuMatcher {
            gpu: gpu.clone(),
            max_keypoints,
            max_dim,
            kernels: Vec::new(),
            a: arena.buffer(MemoryKind::DeviceLocal, rows)?,
            b: arena.buffer(MemoryKind::DeviceLocal, rows)?,
            best_ab: arena.buffer(MemoryKind::DeviceLocal, best)?,
            best_ba: arena.buffer(MemoryKind::DeviceLocal, best)?,
            upload: arena.buffer(MemoryKind::HostVisible, 2 * rows)?,
            readback: arena.buffer(MemoryKind::HostVisible, 2 * best)?,
            stream: Stream::new(gpu, 2)?,
        })
    }

    /// The index in `kernels` of the kernel for `dim`-float rows, built if it is new.
    fn kernel_for(&mut self, dim: usize) -> GpuResult<Option<usize>> {
        if let Some(k) = self.kernels.iter().position(|(d, ..)| *d == dim) {
            return Ok(Some(k));
        }
        let (name, rows) = match DIMS.iter().find(|(d, ..)| *d == dim) {
            Some(&(_, name, rows)) => (name, rows),
            None if dim % 4 == 0 => ANY_DIM,
            None => return Ok(None),
        };
        let push = std::mem::size_of::<MatchParams>() as u32;
        let (ab, ba) = if name == ANY_DIM.0 {
            let kernel = Kernel::embedded(&self.gpu, name, 3, push)?;
            (
                kernel.bind(&[&self.a, &self.b, &self.best_ab])?,
                kernel.bind(&[&self.b, &self.a, &self.best_ba])?,
            )
        } else {
            // The unrolled kernels read the rows as texels (match_nn.glsl says why).
            use crate::gpu::{Binding, Resource};
            let bindings = [Binding::Texels, Binding::Texels, Binding::Storage];
            let kernel = Kernel::embedded_with(&self.gpu, name, &bindings, push)?;
            let rows =
                |buf: &crate::gpu::Buffer| buf.texel_view(ash::vk::Format::R32G32B32A32_SFLOAT, 16);
            let (a, b) = (rows(&self.a)?, rows(&self.b)?);
            let bind = |x, y, best| {
                kernel.bind_resources(&[
                    Resource::Texels(x),
                    Resource::Texels(y),
                    Resource::Storage(best),
                ])
            };
            (bind(&a, &b, &self.best_ab)?, bind(&b, &a, &self.best_ba)?)
        };
        self.kernels.push((dim, rows, ab, ba));
        Ok(Some(self.kernels.len() - 1))
    }

    /// Device bytes and host bytes the matcher takes (for sizing the arena).
    pub fn bytes(max_keypoints: u32, max_dim: u32) -> (u64, u64) {
        let rows = max_keypoints as u64 * max_dim as u64 * 4;
        let best = max_keypoints as u64 * max_keypoints.div_ceil(CHUNK_ROWS) as u64 * 8;
        (2 * rows + 2 * best, 2 * rows + 2 * best)
    }

    pub fn match_mutual(
        &mut self,
        fa: &Features,
        fb: &Features,
        min_similarity: f32,
    ) -> GpuResult<Vec<Match>> {
        if fa.is_empty() || fb.is_empty() {
            return Ok(Vec::new());
        }
        let (ab, ba) = self.nearest_both(fa, fb)?;
        Ok(mutual(&ab, &ba, min_similarity))
    }

    /// The nearest neighbours both ways, as [`nearest_cpu`] gives them.
    #[allow(clippy::type_complexity)]
    pub fn nearest_both(
        &mut self,
        fa: &Features,
        fb: &Features,
    ) -> GpuResult<(Vec<(u32, f32)>, Vec<(u32, f32)>)> {
        let (na, nb) = (fa.len() as u32, fb.len() as u32);
        let kernel = match fa.dim == fb.dim && fa.dim as u32 <= self.max_dim {
            true => self.kernel_for(fa.dim)?,
            false => None,
        };
        let Some(kernel) = kernel.filter(|_| na <= self.max_keypoints && nb <= self.max_keypoints)
        else {
            return Err(GpuError::InvalidUse {
                what: "GpuMatcher::match_mutual",
                detail: format!(
                    "{na} and {nb} descriptors of {} and {} floats against a capacity of {} of \
                     {} (a multiple of 4)",
                    fa.dim, fb.dim, self.max_keypoints, self.max_dim
                ),
            });
        };
        let (bytes_a, bytes_b) = (
            fa.descriptors.len() as u64 * 4,
            fb.descriptors.len() as u64 * 4,
        );
        self.upload.write_at(0, &fa.descriptors)?;
        self.upload.write_at(bytes_a as usize, &fb.descriptors)?;
        self.stream.begin()?;
        self.stream
            .copy_region(&self.upload, 0, &self.a, 0, bytes_a)?;
        self.stream
            .copy_region(&self.upload, bytes_a, &self.b, 0, bytes_b)?;
        let dim = fa.dim as u32;
        let (_, rows, ab, ba) = &self.kernels[kernel];
        for (bound, count_a, count_b, label) in
            [(ab, na, nb, "match a->b"), (ba, nb, na, "match b->a")]
        {
            let p = MatchParams {
                count_a,
                count_b,
                dim,
                pad0: 0,
            };
            let groups = [
                count_a.div_ceil(GROUP * rows),
                count_b.div_ceil(CHUNK_ROWS),
                1,
            ];
            self.stream
                .dispatch(bound, bytemuck::bytes_of(&p), groups, label)?;
        }
        let (ca, cb) = (nb.div_ceil(CHUNK_ROWS), na.div_ceil(CHUNK_ROWS));
        let (bytes_ab, bytes_ba) = ((na * ca) as u64 * 8, (nb * cb) as u64 * 8);
        self.stream
            .copy_region(&self.best_ab, 0, &self.readback, 0, bytes_ab)?;
        self.stream
            .copy_region(&self.best_ba, 0, &self.readback, bytes_ab, bytes_ba)?;
        self.stream.submit_and_wait()?;
        let mut raw = vec![[0u32; 2]; (na * ca + nb * cb) as usize];
        self.readback.read(&mut raw)?;
        let (rab, rba) = raw.split_at((na * ca) as usize);
        Ok((best_over_chunks(rab, na, ca), best_over_chunks(rba, nb, cb)))
    }
}

impl GpuMatcher {
    /// The device time of the last call's dispatches (empty where the device has no
    /// timestamps).
    pub fn last_timings(&self) -> &[crate::gpu::DispatchTiming] {
        self.stream.last_timings()
    }
}

/// The best of each row over its chunks, earlier chunks winning ties.
fn best_over_chunks(raw: &[[u32; 2]], rows: u32, chunks: u32) -> Vec<(u32, f32)> {
    (0..rows as usize)
        .map(|i| {
            let mut best = (u32::MAX, f32::NEG_INFINITY);
            for c in 0..chunks as usize {
                let r = raw[c * rows as usize + i];
                let s = f32::from_bits(r[1]);
                if s > best.1 {
                    best = (r[0], s);
                }
            }
            best
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutual_keeps_only_pairs_that_choose_each_other_above_the_threshold() {
        let ab = [(1, 0.9), (1, 0.95), (0, 0.5)];
        let ba = [(2, 0.5), (1, 0.95)];
        let m = mutual(&ab, &ba, 0.6);
        assert_eq!(m.len(), 1);
        assert_eq!((m[0].a, m[0].b), (1, 1));
        assert_eq!(mutual(&ab, &ba, 0.4).len(), 2);
    }
}
