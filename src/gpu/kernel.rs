//! Compute pipelines from the embedded SPIR-V, and their descriptor sets bound to buffers.
//!
//! Every kernel takes only storage buffers (set 0, bindings 0..n) and one push-constant block,
//! which keeps binding a kernel a one-line affair.

use std::sync::Arc;

use ash::vk;

use super::arena::Buffer;
use super::context::{DeviceShared, Gpu};
use super::error::{vk_err, GpuError, GpuResult};
use super::shaders;

/// A compute pipeline and its layouts.
pub struct Kernel {
    shared: Arc<DeviceShared>,
    name: &'static str,
    module: vk::ShaderModule,
    set_layout: vk::DescriptorSetLayout,
    pub(crate) layout: vk::PipelineLayout,
    pub(crate) pipeline: vk::Pipeline,
    storage_buffers: u32,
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
    /// The kernel compiled from `shaders-glsl/<name>.comp`.
    pub fn embedded(
        gpu: &Gpu,
        name: &'static str,
        storage_buffers: u32,
        push_constant_bytes: u32,
    ) -> GpuResult<Arc<Kernel>> {
        let spirv = shaders::spirv(name).ok_or_else(|| GpuError::ShaderMissing(name.into()))?;
        Self::from_spirv(gpu, name, spirv, storage_buffers, push_constant_bytes)
    }

    pub fn from_spirv(
        gpu: &Gpu,
        name: &'static str,
        spirv: &[u32],
        storage_buffers: u32,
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
            storage_buffers,
            push_constant_bytes,
        };
        // From here on, an early return drops `k`, which destroys what was created so far
        // (destroying a null handle is a no-op in Vulkan).
        let module_info = vk::ShaderModuleCreateInfo::default().code(spirv);
        // SAFETY: `spirv` is SPIR-V words embedded at build time by shaderc; the module is
        // destroyed in Drop.
        k.module = unsafe { d.create_shader_module(&module_info, None) }
            .map_err(vk_err("vkCreateShaderModule"))?;
        let bindings: Vec<vk::DescriptorSetLayoutBinding> = (0..storage_buffers)
            .map(|i| {
                vk::DescriptorSetLayoutBinding::default()
                    .binding(i)
                    .descriptor_type(vk::DescriptorType::STORAGE_BUFFER)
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

    /// A descriptor set naming `buffers` as bindings 0..n, made once at set-up.
    pub fn bind(self: &Arc<Self>, buffers: &[&Buffer]) -> GpuResult<BoundKernel> {
        if buffers.len() != self.storage_buffers as usize {
            return Err(GpuError::InvalidUse {
                what: "Kernel::bind",
                detail: format!(
                    "kernel `{}` takes {} storage buffers, {} were given",
                    self.name,
                    self.storage_buffers,
                    buffers.len()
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
        let infos: Vec<vk::DescriptorBufferInfo> = buffers
            .iter()
            .map(|b| {
                vk::DescriptorBufferInfo::default()
                    .buffer(b.handle())
                    .offset(0)
                    .range(b.size())
            })
            .collect();
        let writes: Vec<vk::WriteDescriptorSet> = infos
            .iter()
            .enumerate()
            .map(|(i, info)| {
                vk::WriteDescriptorSet::default()
                    .dst_set(set)
                    .dst_binding(i as u32)
                    .descriptor_type(vk::DescriptorType::STORAGE_BUFFER)
                    .buffer_info(std::slice::from_ref(info))
            })
            .collect();
        // SAFETY: each write names a set allocated above and a live buffer of this device, within
        // its size.
        unsafe { d.update_descriptor_sets(&writes, &[]) };
        Ok(BoundKernel {
            kernel: self.clone(),
            set,
            pool,
            _buffers: buffers.iter().map(|b| (*b).clone()).collect(),
        })
    }
}

/// A kernel with its buffers bound: what a command stream dispatches.
pub struct BoundKernel {
    pub(crate) kernel: Arc<Kernel>,
    pub(crate) set: vk::DescriptorSet,
    pool: vk::DescriptorPool,
    // Held so that no bound buffer is destroyed while the set names it.
    _buffers: Vec<Buffer>,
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
