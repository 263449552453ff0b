//! The memory arena: two blocks of device memory allocated once at start-up (device-local for
//! kernels, host-visible for uploads and read-back), from which buffers are carved by a bump
//! pointer. Running out is a typed error that names the capacity, never a new allocation.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use ash::vk;

use super::context::{DeviceShared, Gpu};
use super::error::{vk_err, GpuError, GpuResult};

/// Where a buffer lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MemoryKind {
    /// Fast for kernels; filled by copies from host-visible buffers.
    DeviceLocal,
    /// Mapped for the whole run: uploads, read-back, small parameters.
    HostVisible,
}

impl MemoryKind {
    pub fn name(self) -> &'static str {
        match self {
            MemoryKind::DeviceLocal => "device-local",
            MemoryKind::HostVisible => "host-visible",
        }
    }
}

/// The arena's two capacities in bytes, fixed at creation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct ArenaCapacities {
    pub device_local: u64,
    pub host_visible: u64,
}

impl Default for ArenaCapacities {
    fn default() -> Self {
        Self {
            device_local: 256 << 20,
            host_visible: 64 << 20,
        }
    }
}

struct Block {
    shared: Arc<DeviceShared>,
    memory: vk::DeviceMemory,
    kind: MemoryKind,
    capacity: u64,
    used: AtomicU64,
    mapped: *mut u8,
}

// SAFETY: `mapped` is a persistent mapping owned by the block; buffers write disjoint ranges.
unsafe impl Send for Block {}
// SAFETY: the mapping is only read or written through buffers that own disjoint ranges of it,
// and the block's other fields are immutable handles, so sharing it between threads is sound.
unsafe impl Sync for Block {}

impl Drop for Block {
    fn drop(&mut self) {
        // SAFETY: every buffer in the block holds an Arc to it, so none is left.
        unsafe {
            if !self.mapped.is_null() {
                self.shared.device.unmap_memory(self.memory);
            }
            self.shared.device.free_memory(self.memory, None);
        }
    }
}

/// Owns the two memory blocks; hands out [`Buffer`]s until a capacity is reached.
pub struct Arena {
    device_local: Arc<Block>,
    host_visible: Arc<Block>,
}

const ALL_USAGE: vk::BufferUsageFlags = vk::BufferUsageFlags::from_raw(
    vk::BufferUsageFlags::STORAGE_BUFFER.as_raw()
        | vk::BufferUsageFlags::UNIFORM_TEXEL_BUFFER.as_raw()
        | vk::BufferUsageFlags::STORAGE_TEXEL_BUFFER.as_raw()
        | vk::BufferUsageFlags::TRANSFER_SRC.as_raw()
        | vk::BufferUsageFlags::TRANSFER_DST.as_raw(),
);

impl Arena {
    /// Allocates both blocks now; nothing else in the engine calls vkAllocateMemory.
    pub fn new(gpu: &Gpu, capacities: ArenaCapacities) -> GpuResult<Arena> {
        let type_bits = probe_memory_type_bits(&gpu.shared)?;
        let device_local = Block::allocate(
            gpu,
            MemoryKind::DeviceLocal,
            capacities.device_local,
            type_bits,
        )?;
        let host_visible = Block::allocate(
            gpu,
            MemoryKind::HostVisible,
            capacities.host_visible,
            type_bits,
        )?;
        Ok(Arena {
            device_local: Arc::new(device_local),
            host_visible: Arc::new(host_visible),
        })
    }

    fn block(&self, kind: MemoryKind) -> &Arc<Block> {
        match kind {
            MemoryKind::DeviceLocal => &self.device_local,
            MemoryKind::HostVisible => &self.host_visible,
        }
    }

    pub fn capacity(&self, kind: MemoryKind) -> u64 {
        self.block(kind).capacity
    }

    pub fn used(&self, kind: MemoryKind) -> u64 {
        self.block(kind).used.load(Ordering::SeqCst)
    }

    pub fn capacities(&self) -> ArenaCapacities {
        ArenaCapacities {
            device_local: self.device_local.capacity,
            host_visible: self.host_visible.capacity,
        }
    }

    /// A storage buffer of `bytes` (usable as copy source and destination too).
    pub fn buffer(&self, kind: MemoryKind, bytes: u64) -> GpuResult<Buffer> {
        let block = self.block(kind);
        if bytes == 0 {
            return Err(GpuError::InvalidUse {
                what: "Arena::buffer",
                detail: "a buffer of 0 bytes was requested".into(),
            });
        }
        let device = &block.shared.device;
        let info = vk::BufferCreateInfo::default()
            .size(bytes)
            .usage(ALL_USAGE)
            .sharing_mode(vk::SharingMode::EXCLUSIVE);
        // SAFETY: valid create info; the buffer is destroyed on every error path below.
        let handle =
            unsafe { device.create_buffer(&info, None) }.map_err(vk_err("vkCreateBuffer"))?;
        // SAFETY: `handle` is a live buffer of this device.
        let req = unsafe { device.get_buffer_memory_requirements(handle) };
        let offset = match block.reserve(req.size, req.alignment) {
            Ok(o) => o,
            Err(e) => {
                // SAFETY: `handle` was created above on this device, is bound to nothing and used
                // nowhere else.
                unsafe { device.destroy_buffer(handle, None) };
                return Err(e);
            }
        };
        // SAFETY: `handle` and `block.memory` belong to this device; `offset` was reserved for
        // this buffer's size and alignment.
        if let Err(e) = unsafe { device.bind_buffer_memory(handle, block.memory, offset) } {
            // SAFETY: binding failed, so `handle` is unused and can be destroyed.
            unsafe { device.destroy_buffer(handle, None) };
            return Err(GpuError::from_vk("vkBindBufferMemory", e));
        }
        Ok(Buffer {
            inner: Arc::new(BufferInner {
                block: block.clone(),
                handle,
                offset,
                size: bytes,
            }),
        })
    }
}

impl Block {
    fn allocate(gpu: &Gpu, kind: MemoryKind, capacity: u64, type_bits: u32) -> GpuResult<Block> {
        let max = gpu.info().max_memory_allocation_size;
        if max > 0 && capacity > max {
            return Err(GpuError::ArenaTooLarge {
                arena: kind.name(),
                capacity,
                max,
            });
        }
        let type_index = choose_memory_type(&gpu.shared.memory_properties, type_bits, kind)
            .ok_or(GpuError::NoMemoryType(kind.name()))?;
        let device = &gpu.shared.device;
        let info = vk::MemoryAllocateInfo::default()
            .allocation_size(capacity.max(1))
            .memory_type_index(type_index);
        // SAFETY: valid allocate info; freed in Drop.
        let memory =
            unsafe { device.allocate_memory(&info, None) }.map_err(vk_err("vkAllocateMemory"))?;
        gpu.shared.memory_allocations.fetch_add(1, Ordering::SeqCst);
        let mapped = if kind == MemoryKind::HostVisible {
            // SAFETY: the allocation is host-visible (chosen above) and not mapped yet; it is
            // unmapped in the block's Drop.
            match unsafe {
                device.map_memory(memory, 0, vk::WHOLE_SIZE, vk::MemoryMapFlags::empty())
            } {
                Ok(p) => p as *mut u8,
                Err(e) => {
                    // SAFETY: mapping failed, so `memory` is unused and is freed here, once.
                    unsafe { device.free_memory(memory, None) };
                    return Err(GpuError::from_vk("vkMapMemory", e));
                }
            }
        } else {
            std::ptr::null_mut()
        };
        Ok(Block {
            shared: gpu.shared.clone(),
            memory,
            kind,
            capacity,
            used: AtomicU64::new(0),
            mapped,
        })
    }

    /// Bump-allocates `size` bytes at `alignment`; the offset, or the capacity error.
    fn reserve(&self, size: u64, alignment: u64) -> GpuResult<u64> {
        let alignment = alignment.max(1);
        let mut current = self.used.load(Ordering::SeqCst);
        loop {
            let offset = current.div_ceil(alignment) * alignment;
            let end = offset.saturating_add(size);
            if end > self.capacity {
                return Err(GpuError::CapacityExceeded {
                    arena: self.kind.name(),
                    capacity: self.capacity,
                    used: current,
                    requested: size,
                });
            }
            match self
                .used
                .compare_exchange(current, end, Ordering::SeqCst, Ordering::SeqCst)
            {
                Ok(_) => return Ok(offset),
                Err(actual) => current = actual,
            }
        }
    }
}

fn probe_memory_type_bits(shared: &DeviceShared) -> GpuResult<u32> {
    let info = vk::BufferCreateInfo::default()
        .size(256)
        .usage(ALL_USAGE)
        .sharing_mode(vk::SharingMode::EXCLUSIVE);
    // SAFETY: a throwaway buffer with a valid create info, destroyed before the block ends; only
    // its memory requirements are read.
    unsafe {
        let probe = shared
            .device
            .create_buffer(&info, None)
            .map_err(vk_err("vkCreateBuffer"))?;
        let req = shared.device.get_buffer_memory_requirements(probe);
        shared.device.destroy_buffer(probe, None);
        Ok(req.memory_type_bits)
    }
}

fn choose_memory_type(
    props: &vk::PhysicalDeviceMemoryProperties,
    type_bits: u32,
    kind: MemoryKind,
) -> Option<u32> {
    let types = &props.memory_types[..props.memory_type_count as usize];
    let allowed = |i: usize| type_bits & (1 << i) != 0;
    let find = |want: vk::MemoryPropertyFlags| {
        types
            .iter()
            .enumerate()
            .find(|(i, t)| allowed(*i) && t.property_flags.contains(want))
            .map(|(i, _)| i as u32)
    };
    match kind {
        MemoryKind::DeviceLocal => find(vk::MemoryPropertyFlags::DEVICE_LOCAL),
        MemoryKind::HostVisible => find(
            vk::MemoryPropertyFlags::HOST_VISIBLE
                | vk::MemoryPropertyFlags::HOST_COHERENT
                | vk::MemoryPropertyFlags::HOST_CACHED,
        )
        .or_else(|| {
            find(vk::MemoryPropertyFlags::HOST_VISIBLE | vk::MemoryPropertyFlags::HOST_COHERENT)
        }),
    }
}

struct BufferInner {
    block: Arc<Block>,
    handle: vk::Buffer,
    offset: u64,
    size: u64,
}

impl Drop for BufferInner {
    fn drop(&mut self) {
        // SAFETY: the last holder is gone; descriptor sets that name it hold clones.
        unsafe { self.block.shared.device.destroy_buffer(self.handle, None) };
    }
}

/// A buffer seen as texels of one format, bound where a kernel reads it with `texelFetch`
/// (a uniform texel buffer) or reads and writes it with `imageLoad`/`imageStore` (a storage
/// texel buffer). On llvmpipe a storage-buffer load whose address differs between lanes is
/// a loop over the lanes, one per 32-bit word; a texel fetch is a vector gather of all
/// lanes' texels. Holds its buffer; destroyed with its last holder.
pub struct TexelView {
    buffer: Buffer,
    view: vk::BufferView,
}

impl TexelView {
    pub(crate) fn handle(&self) -> vk::BufferView {
        self.view
    }
}

impl Drop for TexelView {
    fn drop(&mut self) {
        // SAFETY: the last holder is gone; descriptor sets that name the view hold an Arc to it.
        unsafe {
            self.buffer
                .inner
                .block
                .shared
                .device
                .destroy_buffer_view(self.view, None)
        };
    }
}

/// A buffer carved from the arena. Clones share it; it is destroyed with its last clone.
/// Its bytes stay reserved in the arena until the arena itself is dropped.
#[derive(Clone)]
pub struct Buffer {
    inner: Arc<BufferInner>,
}

impl Buffer {
    pub fn handle(&self) -> vk::Buffer {
        self.inner.handle
    }

    pub fn size(&self) -> u64 {
        self.inner.size
    }

    pub fn kind(&self) -> MemoryKind {
        self.inner.block.kind
    }

    /// The whole buffer as texels of `format` (`texel_bytes` each; a trailing part of a
    /// texel is left out of the view).
    pub fn texel_view(
        &self,
        format: vk::Format,
        texel_bytes: u64,
    ) -> GpuResult<std::sync::Arc<TexelView>> {
        let range = self.size() / texel_bytes * texel_bytes;
        if range == 0 {
            return Err(GpuError::InvalidUse {
                what: "Buffer::texel_view",
                detail: format!(
                    "a {}-byte buffer holds no {texel_bytes}-byte texel",
                    self.size()
                ),
            });
        }
        let device_info = &self.inner.block.shared.info;
        let texels = range / texel_bytes;
        if texels > device_info.max_texel_buffer_elements as u64 {
            return Err(GpuError::InvalidUse {
                what: "Buffer::texel_view",
                detail: format!(
                    "{texels} texels, more than the {} one view may span on {}",
                    device_info.max_texel_buffer_elements, device_info.name
                ),
            });
        }
        let info = vk::BufferViewCreateInfo::default()
            .buffer(self.handle())
            .format(format)
            .offset(0)
            .range(range);
        let device = &self.inner.block.shared.device;
        // SAFETY: the buffer is live and was made with both texel-buffer usages; the range
        // lies within it; the view is destroyed in TexelView's Drop, before the buffer (it
        // holds a clone).
        let view = unsafe { device.create_buffer_view(&info, None) }
            .map_err(vk_err("vkCreateBufferView"))?;
        Ok(std::sync::Arc::new(TexelView {
            buffer: self.clone(),
            view,
        }))
    }

    fn mapped_range(&self, what: &'static str, offset: usize, bytes: usize) -> GpuResult<*mut u8> {
        if self.kind() != MemoryKind::HostVisible {
            return Err(GpuError::InvalidUse {
                what,
                detail: "the buffer is device-local; copy through a host-visible buffer".into(),
            });
        }
        if (offset as u64).saturating_add(bytes as u64) > self.size() {
            return Err(GpuError::InvalidUse {
                what,
                detail: format!(
                    "{bytes} bytes at offset {offset} do not fit a buffer of {} bytes",
                    self.size()
                ),
            });
        }
        // SAFETY: the range lies inside this buffer, which lies inside the mapped block.
        Ok(unsafe {
            self.inner
                .block
                .mapped
                .add(self.inner.offset as usize + offset)
        })
    }

    /// Copies `data` to the start of a host-visible buffer.
    pub fn write<T: bytemuck::Pod>(&self, data: &[T]) -> GpuResult<()> {
        self.write_at(0, data)
    }

    /// Copies `data` into a host-visible buffer at byte `offset`.
    pub fn write_at<T: bytemuck::Pod>(&self, offset: usize, data: &[T]) -> GpuResult<()> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let dst = self.mapped_range("Buffer::write", offset, bytes.len())?;
        // SAFETY: `dst` has room for `bytes.len()` bytes (checked) and does not overlap `data`.
        unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), dst, bytes.len()) };
        Ok(())
    }

    /// Copies the start of a host-visible buffer into `out`.
    pub fn read<T: bytemuck::Pod>(&self, out: &mut [T]) -> GpuResult<()> {
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(out);
        let src = self.mapped_range("Buffer::read", 0, bytes.len())?;
        // SAFETY: as in `write`, the other way round.
        unsafe { std::ptr::copy_nonoverlapping(src, bytes.as_mut_ptr(), bytes.len()) };
        Ok(())
    }
}
