//! Compute pipelines from the embedded SPIR-V, and their descriptor sets bound to buffers.
//!
//! Every kernel takes buffers (set 0, bindings 0..n: storage buffers, or uniform or storage
//! texel buffers where llvmpipe reads or updates scattered words faster) and one
//! push-constant block, which keeps binding a kernel a one-line affair.

use std::sync::Arc;

use ash::vk;

use super::arena::{Buffer, TexelView};
use super::context::{DeviceShared, Gpu};
use super::error::{vk_err, GpuError, GpuResult};
use super::shaders;

/// What one binding of a kernel is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Binding {
    /// `buffer` in GLSL: read and written.
    Storage,
    /// `samplerBuffer` / `usamplerBuffer` in GLSL: read with `texelFetch`.
    Texels,
    /// `imageBuffer` / `uimageBuffer` in GLSL: read and written with `imageLoad` and
    /// `imageStore`.
    StorageTexels,
}

impl Binding {
    fn descriptor_type(self) -> vk::DescriptorType {
        match self {
            Binding::Storage => vk::DescriptorType::STORAGE_BUFFER,
            Binding::Texels => vk::DescriptorType::UNIFORM_TEXEL_BUFFER,
            Binding::StorageTexels => vk::DescriptorType::STORAGE_TEXEL_BUFFER,
        }
    }
}

/// What is bound at one binding.
pub enum Resource<'a> {
    Storage(&'a Buffer),
    Texels(&'a Arc<TexelView>),
    StorageTexels(&'a Arc<TexelView>),
}

impl Resource<'_> {
    fn binding(&self) -> Binding {
        match self {
            Resource::Storage(_) => Binding::Storage,
            Resource::Texels(_) => Binding::Texels,
            Resource::StorageTexels(_) => Binding::StorageTexels,
        }
    }
}

/// A compute pipeline and its layouts.
pub struct Kernel {
    shared: Arc<DeviceShared>,
    name: &'static str,
    module: vk::ShaderModule,
    set_layout: vk::DescriptorSetLayout,
    pub(crate) layout: vk::PipelineLayout,
    pub(crate) pipeline: vk::Pipeline,
    bindings: Vec<Binding>,
    push_constant_bytes: u32,
}

impl Drop for Kernel {
    fn drop(&mut self) {
        // SAFETY: bound sets hold an Arc to the kernel, so nothing records with it any more.
        unsafe {
            let d = &self.shared.device;
            d.destroy_pipeline(self.pipeline, None);
            d.destroy_pipeline_layout(self.layout, None);
            d.destroy_descriptor_set_layout(self.set_layout, None);
            d.destroy_shader_module(self.module, None);
        }
    }
}

impl Kernel {
    /// The kernel compiled from `shaders-glsl/<name>.comp`, whose bindings are all storage
    /// buffers.
    pub fn embedded(
        gpu: &Gpu,
        name: &'static str,
        storage_buffers: u32,
        push_constant_bytes: u32,
    ) -> GpuResult<Arc<Kernel>> {
        let bindings = vec![Binding::Storage; storage_buffers as usize];
        Self::embedded_with(gpu, name, &bindings, push_constant_bytes)
    }

    /// The kernel compiled from `shaders-glsl/<name>.comp`, with these bindings.
    pub fn embedded_with(
        gpu: &Gpu,
        name: &'static str,
        bindings: &[Binding],
        push_constant_bytes: u32,
    ) -> GpuResult<Arc<Kernel>> {
        let spirv = shaders::spirv(name).ok_or_else(|| GpuError::ShaderMissing(name.into()))?;
        Self::from_spirv(gpu, name, spirv, bindings, push_constant_bytes)
    }

    pub fn from_spirv(
        gpu: &Gpu,
        name: &'static str,
        spirv: &[u32],
        bindings: &[Binding],
        push_constant_bytes: u32,
    ) -> GpuResult<Arc<Kernel>> {
        let shared = gpu.shared.clone();
        let d = &shared.device;
        let mut k = Kernel {
            shared: shared.clone(),
            name,
            module: vk::ShaderModule::null(),
            set_layout: vk::DescriptorSetLayout::null(),
            layout: vk::PipelineLayout::null(),
            pipeline: vk::Pipeline::null(),
            bindings: bindings.to_vec(),
            push_constant_bytes,
        };
        // From here on, an early return drops `k`, which destroys what was created so far
        // (destroying a null handle is a no-op in Vulkan).
        let module_info = vk::ShaderModuleCreateInfo::default().code(spirv);
        // SAFETY: `spirv` is SPIR-V words embedded at build time by shaderc; the module is
        // destroyed in Drop.
        k.module = unsafe { d.create_shader_module(&module_info, None) }
            .map_err(vk_err("vkCreateShaderModule"))?;
        let bindings: Vec<vk::DescriptorSetLayoutBinding> = bindings
            .iter()
            .enumerate()
            .map(|(i, b)| {
                vk::DescriptorSetLayoutBinding::default()
                    .binding(i as u32)
                    .descriptor_type(b.descriptor_type())
                    .descriptor_count(1)
                    .stage_flags(vk::ShaderStageFlags::COMPUTE)
            })
            .collect();
        let set_info = vk::DescriptorSetLayoutCreateInfo::default().bindings(&bindings);
        // SAFETY: `set_info` points at `bindings`, which outlives the call; the layout is
        // destroyed in Drop.
        k.set_layout = unsafe { d.create_descriptor_set_layout(&set_info, None) }
            .map_err(vk_err("vkCreateDescriptorSetLayout"))?;
        let ranges = [vk::PushConstantRange::default()
            .stage_flags(vk::ShaderStageFlags::COMPUTE)
            .offset(0)
            .size(push_constant_bytes)];
        let set_layouts = [k.set_layout];
        let mut layout_info = vk::PipelineLayoutCreateInfo::default().set_layouts(&set_layouts);
        if push_constant_bytes > 0 {
            layout_info = layout_info.push_constant_ranges(&ranges);
        }
        // SAFETY: `layout_info` points at the set layout and ranges, which outlive the call;
        // destroyed in Drop.
        k.layout = unsafe { d.create_pipeline_layout(&layout_info, None) }
            .map_err(vk_err("vkCreatePipelineLayout"))?;
        let stage = vk::PipelineShaderStageCreateInfo::default()
            .stage(vk::ShaderStageFlags::COMPUTE)
            .module(k.module)
            .name(c"main");
        let info = [vk::ComputePipelineCreateInfo::default()
            .stage(stage)
            .layout(k.layout)];
        // SAFETY: the module, the layout and the pipeline cache belong to this device and are
        // alive; destroyed in Drop.
        k.pipeline = unsafe { d.create_compute_pipelines(shared.pipeline_cache, &info, None) }
            .map_err(|(_, e)| GpuError::from_vk("vkCreateComputePipelines", e))?[0];
        Ok(Arc::new(k))
    }

    pub fn name(&self) -> &'static str {
        self.name
    }

    pub fn push_constant_bytes(&self) -> u32 {
        self.push_constant_bytes
    }

    /// A descriptor set naming the storage `buffers` as bindings 0..n, made once at set-up.
    pub fn bind(self: &Arc<Self>, buffers: &[&Buffer]) -> GpuResult<BoundKernel> {
        let resources: Vec<Resource> = buffers.iter().map(|b| Resource::Storage(b)).collect();
        self.bind_resources(&resources)
    }

    /// A descriptor set naming `resources` as bindings 0..n, made once at set-up.
    pub fn bind_resources(self: &Arc<Self>, resources: &[Resource]) -> GpuResult<BoundKernel> {
        let given: Vec<Binding> = resources.iter().map(Resource::binding).collect();
        if given != self.bindings {
            return Err(GpuError::InvalidUse {
                what: "Kernel::bind",
                detail: format!(
                    "kernel `{}` takes {:?}, {:?} were given",
                    self.name, self.bindings, given
                ),
            });
        }
        let d = &self.shared.device;
        let pool = *self
            .shared
            .descriptor_pool
            .lock()
            .map_err(|_| GpuError::InvalidUse {
                what: "Kernel::bind",
                detail: "the descriptor pool lock was poisoned".into(),
            })?;
        let layouts = [self.set_layout];
        let alloc = vk::DescriptorSetAllocateInfo::default()
            .descriptor_pool(pool)
            .set_layouts(&layouts);
        // SAFETY: `pool` and the layouts belong to this device; the pool was sized for every set
        // the kernels take.
        let set = unsafe { d.allocate_descriptor_sets(&alloc) }
            .map_err(vk_err("vkAllocateDescriptorSets"))?[0];
        // Every info is made before any write points at it, and none moves after.
        let buffer_infos: Vec<vk::DescriptorBufferInfo> = resources
            .iter()
            .map(|r| match r {
                Resource::Storage(b) => vk::DescriptorBufferInfo::default()
                    .buffer(b.handle())
                    .offset(0)
                    .range(b.size()),
                Resource::Texels(_) | Resource::StorageTexels(_) => {
                    vk::DescriptorBufferInfo::default()
                }
            })
            .collect();
        let views: Vec<vk::BufferView> = resources
            .iter()
            .map(|r| match r {
                Resource::Storage(_) => vk::BufferView::null(),
                Resource::Texels(v) | Resource::StorageTexels(v) => v.handle(),
            })
            .collect();
        let writes: Vec<vk::WriteDescriptorSet> = resources
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let write = vk::WriteDescriptorSet::default()
                    .dst_set(set)
                    .dst_binding(i as u32)
                    .descriptor_type(r.binding().descriptor_type());
                match r {
                    Resource::Storage(_) => {
                        write.buffer_info(std::slice::from_ref(&buffer_infos[i]))
                    }
                    Resource::Texels(_) | Resource::StorageTexels(_) => {
                        write.texel_buffer_view(std::slice::from_ref(&views[i]))
                    }
                }
            })
            .collect();
        // SAFETY: each write names a set allocated above and a live buffer (within its size) or
        // buffer view of this device, of the type its binding was declared with (checked above).
        unsafe { d.update_descriptor_sets(&writes, &[]) };
        let mut held = BoundResources::default();
        for r in resources {
            match r {
                Resource::Storage(b) => held.buffers.push((*b).clone()),
                Resource::Texels(v) | Resource::StorageTexels(v) => held.views.push(Arc::clone(v)),
            }
        }
        Ok(BoundKernel {
            kernel: self.clone(),
            set,
            pool,
            _held: held,
        })
    }
}

/// What a bound set names, held so that none is destroyed while the set names it.
#[derive(Default)]
struct BoundResources {
    buffers: Vec<Buffer>,
    views: Vec<Arc<TexelView>>,
}

/// A kernel with its buffers bound: what a command stream dispatches.
pub struct BoundKernel {
    pub(crate) kernel: Arc<Kernel>,
    pub(crate) set: vk::DescriptorSet,
    pool: vk::DescriptorPool,
    _held: BoundResources,
}

impl BoundKernel {
    pub fn kernel(&self) -> &Kernel {
        &self.kernel
    }
}

impl Drop for BoundKernel {
    fn drop(&mut self) {
        let shared = &self.kernel.shared;
        if let Ok(_guard) = shared.descriptor_pool.lock() {
            // SAFETY: the pool was made with FREE_DESCRIPTOR_SET; the lock serialises pool use.
            unsafe {
                let _ = shared.device.free_descriptor_sets(self.pool, &[self.set]);
            }
        }
    }
}
