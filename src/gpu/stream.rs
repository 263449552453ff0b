//! Command recording, fenced submission and per-dispatch timestamps.
//!
//! A stream owns one command buffer, one fence and one timestamp query pool, all made at
//! creation: recording and submitting a frame creates no Vulkan object and allocates nothing.

use std::sync::Arc;

use ash::vk;

use super::arena::Buffer;
use super::context::{DeviceShared, Gpu};
use super::error::{vk_err, GpuError, GpuResult};
use super::kernel::BoundKernel;

/// The GPU time of one dispatch, from its timestamps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DispatchTiming {
    pub label: &'static str,
    pub nanoseconds: f64,
}

pub struct Stream {
    shared: Arc<DeviceShared>,
    pool: vk::CommandPool,
    cmd: vk::CommandBuffer,
    fence: vk::Fence,
    queries: Option<vk::QueryPool>,
    max_timed: u32,
    labels: Vec<&'static str>,
    raw: Vec<u64>,
    timings: Vec<DispatchTiming>,
    recording: bool,
}

impl Drop for Stream {
    fn drop(&mut self) {
        // SAFETY: wait for our own work before destroying what it uses.
        unsafe {
            let d = &self.shared.device;
            let _ = d.wait_for_fences(&[self.fence], true, u64::MAX);
            if let Some(q) = self.queries {
                d.destroy_query_pool(q, None);
            }
            d.destroy_fence(self.fence, None);
            d.destroy_command_pool(self.pool, None);
        }
    }
}

/// A barrier that makes every earlier compute or transfer write visible to later ones.
fn full_barrier(d: &ash::Device, cmd: vk::CommandBuffer) {
    let stages = vk::PipelineStageFlags::COMPUTE_SHADER | vk::PipelineStageFlags::TRANSFER;
    let barrier = vk::MemoryBarrier::default()
        .src_access_mask(vk::AccessFlags::SHADER_WRITE | vk::AccessFlags::TRANSFER_WRITE)
        .dst_access_mask(
            vk::AccessFlags::SHADER_READ
                | vk::AccessFlags::SHADER_WRITE
                | vk::AccessFlags::TRANSFER_READ
                | vk::AccessFlags::TRANSFER_WRITE,
        );
    // SAFETY: `cmd` is in the recording state (callers check `ensure_recording`); the barrier
    // lives on this stack frame.
    unsafe {
        d.cmd_pipeline_barrier(
            cmd,
            stages,
            stages | vk::PipelineStageFlags::HOST,
            vk::DependencyFlags::empty(),
            &[barrier],
            &[],
            &[],
        )
    };
}

impl Stream {
    /// A stream that can time up to `max_timed_dispatches` dispatches per submission (later
    /// ones in the same submission run untimed).
    pub fn new(gpu: &Gpu, max_timed_dispatches: u32) -> GpuResult<Stream> {
        let shared = gpu.shared.clone();
        let d = &shared.device;
        let mut s = Stream {
            shared: shared.clone(),
            pool: vk::CommandPool::null(),
            cmd: vk::CommandBuffer::null(),
            fence: vk::Fence::null(),
            queries: None,
            max_timed: max_timed_dispatches,
            labels: Vec::with_capacity(max_timed_dispatches as usize),
            raw: vec![0; 2 * max_timed_dispatches as usize],
            timings: Vec::with_capacity(max_timed_dispatches as usize),
            recording: false,
        };
        let pool_info = vk::CommandPoolCreateInfo::default()
            .flags(vk::CommandPoolCreateFlags::RESET_COMMAND_BUFFER)
            .queue_family_index(shared.queue_family);
        // SAFETY: `pool_info` names the device's compute queue family; the pool is destroyed in
        // Drop.
        s.pool = unsafe { d.create_command_pool(&pool_info, None) }
            .map_err(vk_err("vkCreateCommandPool"))?;
        let alloc = vk::CommandBufferAllocateInfo::default()
            .command_pool(s.pool)
            .level(vk::CommandBufferLevel::PRIMARY)
            .command_buffer_count(1);
        // SAFETY: `alloc` names the pool created above; the buffer is freed with the pool.
        s.cmd = unsafe { d.allocate_command_buffers(&alloc) }
            .map_err(vk_err("vkAllocateCommandBuffers"))?[0];
        // Created signalled so that Drop's wait returns at once on an unused stream.
        let fence_info = vk::FenceCreateInfo::default().flags(vk::FenceCreateFlags::SIGNALED);
        // SAFETY: a valid fence create info; the fence is destroyed in Drop after a wait.
        s.fence = unsafe { d.create_fence(&fence_info, None) }.map_err(vk_err("vkCreateFence"))?;
        if shared.info.timestamps && max_timed_dispatches > 0 {
            let q_info = vk::QueryPoolCreateInfo::default()
                .query_type(vk::QueryType::TIMESTAMP)
                .query_count(2 * max_timed_dispatches);
            s.queries = Some(
                // SAFETY: a valid timestamp query pool create info; the pool is destroyed in
                // Drop.
                unsafe { d.create_query_pool(&q_info, None) }
                    .map_err(vk_err("vkCreateQueryPool"))?,
            );
        }
        Ok(s)
    }

    fn ensure_recording(&self, what: &'static str) -> GpuResult<()> {
        if self.recording {
            Ok(())
        } else {
            Err(GpuError::InvalidUse {
                what,
                detail: "call Stream::begin first".into(),
            })
        }
    }

    /// Starts a new submission.
    pub fn begin(&mut self) -> GpuResult<()> {
        let d = &self.shared.device;
        // SAFETY: the fence, the command buffer and the query pool belong to this stream; waiting
        // on the fence first means the GPU no longer uses the command buffer when it is reset.
        unsafe {
            d.wait_for_fences(&[self.fence], true, u64::MAX)
                .map_err(vk_err("vkWaitForFences"))?;
            d.reset_command_buffer(self.cmd, vk::CommandBufferResetFlags::empty())
                .map_err(vk_err("vkResetCommandBuffer"))?;
            let info = vk::CommandBufferBeginInfo::default()
                .flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT);
            d.begin_command_buffer(self.cmd, &info)
                .map_err(vk_err("vkBeginCommandBuffer"))?;
            if let Some(q) = self.queries {
                d.cmd_reset_query_pool(self.cmd, q, 0, 2 * self.max_timed);
            }
        }
        self.labels.clear();
        self.recording = true;
        Ok(())
    }

    /// Records a buffer-to-buffer copy of `bytes` from the start of `src` to the start of `dst`.
    pub fn copy(&mut self, src: &Buffer, dst: &Buffer, bytes: u64) -> GpuResult<()> {
        self.copy_region(src, 0, dst, 0, bytes)
    }

    /// Records a copy of `bytes` from `src` at `src_offset` to `dst` at `dst_offset`.
    pub fn copy_region(
        &mut self,
        src: &Buffer,
        src_offset: u64,
        dst: &Buffer,
        dst_offset: u64,
        bytes: u64,
    ) -> GpuResult<()> {
        self.ensure_recording("Stream::copy")?;
        let fits = |offset: u64, buffer: &Buffer| offset.saturating_add(bytes) <= buffer.size();
        if !fits(src_offset, src) || !fits(dst_offset, dst) {
            return Err(GpuError::InvalidUse {
                what: "Stream::copy",
                detail: format!(
                    "{bytes} bytes from offset {src_offset} of a {}-byte source to offset \
                     {dst_offset} of a {}-byte destination",
                    src.size(),
                    dst.size()
                ),
            });
        }
        let region = vk::BufferCopy {
            src_offset,
            dst_offset,
            size: bytes,
        };
        let d = &self.shared.device;
        // SAFETY: recording (checked above); both buffers are live and the region lies within
        // both (checked above).
        unsafe { d.cmd_copy_buffer(self.cmd, src.handle(), dst.handle(), &[region]) };
        full_barrier(d, self.cmd);
        Ok(())
    }

    /// Records filling the whole of `dst` with the 32-bit `value`.
    pub fn fill(&mut self, dst: &Buffer, value: u32) -> GpuResult<()> {
        self.ensure_recording("Stream::fill")?;
        self.record_fill(dst, vk::WHOLE_SIZE, value);
        Ok(())
    }

    /// Fills the first `bytes` of `dst` (a multiple of 4) with `value`.
    pub fn fill_range(&mut self, dst: &Buffer, bytes: u64, value: u32) -> GpuResult<()> {
        self.ensure_recording("Stream::fill_range")?;
        if bytes == 0 || bytes % 4 != 0 || bytes > dst.size() {
            return Err(GpuError::InvalidUse {
                what: "Stream::fill_range",
                detail: format!(
                    "{bytes} bytes of a {}-byte buffer (a positive multiple of 4 within it)",
                    dst.size()
                ),
            });
        }
        self.record_fill(dst, bytes, value);
        Ok(())
    }

    /// Records the fill of `dst`'s first `size` bytes (or `vk::WHOLE_SIZE`); the callers
    /// have checked that the stream records and that the size fits.
    fn record_fill(&mut self, dst: &Buffer, size: vk::DeviceSize, value: u32) {
        let d = &self.shared.device;
        // SAFETY: the stream is recording (checked by the callers); `dst` is a live buffer
        // of this device and `size` is WHOLE_SIZE or a multiple of 4 within it.
        unsafe { d.cmd_fill_buffer(self.cmd, dst.handle(), 0, size, value) };
        full_barrier(d, self.cmd);
    }

    /// Records a dispatch of `groups` workgroups with `push` as its push constants.
    pub fn dispatch(
        &mut self,
        bound: &BoundKernel,
        push: &[u8],
        groups: [u32; 3],
        label: &'static str,
    ) -> GpuResult<()> {
        self.ensure_recording("Stream::dispatch")?;
        let kernel = bound.kernel();
        if push.len() != kernel.push_constant_bytes() as usize {
            return Err(GpuError::InvalidUse {
                what: "Stream::dispatch",
                detail: format!(
                    "kernel `{}` takes {} bytes of push constants, {} were given",
                    kernel.name(),
                    kernel.push_constant_bytes(),
                    push.len()
                ),
            });
        }
        let d = &self.shared.device;
        let timed = match self.queries {
            Some(q) if self.labels.len() < self.max_timed as usize => {
                Some((q, self.labels.len() as u32))
            }
            _ => None,
        };
        // SAFETY: recording (checked above); the pipeline, layout and set are the bound kernel's,
        // alive while `bound` is; the push constants have the kernel's size (checked above); a
        // timed query index is below the pool's count.
        unsafe {
            d.cmd_bind_pipeline(
                self.cmd,
                vk::PipelineBindPoint::COMPUTE,
                bound.kernel.pipeline,
            );
            d.cmd_bind_descriptor_sets(
                self.cmd,
                vk::PipelineBindPoint::COMPUTE,
                bound.kernel.layout,
                0,
                &[bound.set],
                &[],
            );
            if !push.is_empty() {
                d.cmd_push_constants(
                    self.cmd,
                    bound.kernel.layout,
                    vk::ShaderStageFlags::COMPUTE,
                    0,
                    push,
                );
            }
            if let Some((q, i)) = timed {
                d.cmd_write_timestamp(self.cmd, vk::PipelineStageFlags::COMPUTE_SHADER, q, 2 * i);
            }
            d.cmd_dispatch(self.cmd, groups[0], groups[1], groups[2]);
            if let Some((q, i)) = timed {
                d.cmd_write_timestamp(
                    self.cmd,
                    vk::PipelineStageFlags::COMPUTE_SHADER,
                    q,
                    2 * i + 1,
                );
            }
        }
        if timed.is_some() {
            self.labels.push(label);
        }
        full_barrier(d, self.cmd);
        Ok(())
    }

    /// Submits what was recorded, waits for it, and returns the timed dispatches.
    pub fn submit_and_wait(&mut self) -> GpuResult<&[DispatchTiming]> {
        self.ensure_recording("Stream::submit_and_wait")?;
        self.recording = false;
        let d = &self.shared.device;
        // SAFETY: recording (checked above); the queue is used under its lock; the fence is
        // waited on before the command buffer is touched again.
        unsafe {
            d.end_command_buffer(self.cmd)
                .map_err(vk_err("vkEndCommandBuffer"))?;
            d.reset_fences(&[self.fence])
                .map_err(vk_err("vkResetFences"))?;
            let cmds = [self.cmd];
            let submit = vk::SubmitInfo::default().command_buffers(&cmds);
            {
                let queue = self.shared.queue.lock().map_err(|_| GpuError::InvalidUse {
                    what: "Stream::submit_and_wait",
                    detail: "the queue lock was poisoned".into(),
                })?;
                d.queue_submit(*queue, &[submit], self.fence)
                    .map_err(vk_err("vkQueueSubmit"))?;
            }
            d.wait_for_fences(&[self.fence], true, u64::MAX)
                .map_err(vk_err("vkWaitForFences"))?;
        }
        self.read_timings()?;
        Ok(&self.timings)
    }

    /// The timed dispatches of the last submission.
    pub fn last_timings(&self) -> &[DispatchTiming] {
        &self.timings
    }

    fn read_timings(&mut self) -> GpuResult<()> {
        self.timings.clear();
        let (Some(q), n) = (self.queries, self.labels.len()) else {
            return Ok(());
        };
        if n == 0 {
            return Ok(());
        }
        let raw = &mut self.raw[..2 * n];
        // SAFETY: the submission was waited on, so the `2 n` queries written by this stream's
        // dispatches are available; `raw` holds exactly `2 n` u64s.
        unsafe {
            self.shared
                .device
                .get_query_pool_results(
                    q,
                    0,
                    raw,
                    vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WAIT,
                )
                .map_err(vk_err("vkGetQueryPoolResults"))?;
        }
        let period = self.shared.info.timestamp_period_ns as f64;
        for (i, label) in self.labels.iter().enumerate() {
            let ticks = raw[2 * i + 1].wrapping_sub(raw[2 * i]);
            self.timings.push(DispatchTiming {
                label,
                nanoseconds: ticks as f64 * period,
            });
        }
        Ok(())
    }
}
