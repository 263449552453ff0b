//! The Vulkan instance, the chosen device and its one compute queue.
//!
//! Every engine object holds an `Arc<DeviceShared>`, so the device is destroyed only after
//! the last buffer, pipeline and command stream that uses it: Drop order cannot go wrong.

use std::ffi::{c_void, CStr};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use ash::vk;

use super::error::{vk_err, GpuError, GpuResult};
use super::select::{choose_device, DeviceCandidate};

const VALIDATION_LAYER: &CStr = c"VK_LAYER_KHRONOS_validation";

/// Whether the Khronos validation layer is enabled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Validation {
    /// On in debug builds (and so in tests) when the layer is installed; `GSRELOC_VALIDATION=0|1`
    /// overrides.
    Auto,
    On,
    Off,
}

/// How the engine is created. Capacities are explicit: nothing grows after start-up.
#[derive(Debug, Clone)]
pub struct GpuConfig {
    /// Substring of the device name to use; `None` reads `GSRELOC_DEVICE`.
    pub device_filter: Option<String>,
    pub validation: Validation,
    /// Descriptor sets the engine can hand out in all (they are bound at set-up, not per frame).
    pub max_descriptor_sets: u32,
    /// A file to seed the pipeline cache from and save it to, so that a restarted daemon
    /// does not recompile its kernels. The driver ignores data made by another device.
    pub pipeline_cache_file: Option<std::path::PathBuf>,
}

impl Default for GpuConfig {
    fn default() -> Self {
        Self {
            device_filter: None,
            validation: Validation::Auto,
            max_descriptor_sets: 256,
            pipeline_cache_file: None,
        }
    }
}

/// What the rest of the system needs to know about the device.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DeviceInfo {
    pub name: String,
    pub kind: String,
    /// The device is the host's own CPU (lavapipe): its work runs on the cores the host's
    /// threads run on.
    pub host_cpu: bool,
    pub api_version: String,
    pub driver_version: u32,
    pub max_shared_memory_bytes: u32,
    pub max_storage_buffer_range: u32,
    /// The most texels one texel-buffer view may span (`Buffer::texel_view`).
    pub max_texel_buffer_elements: u32,
    pub max_memory_allocation_size: u64,
    pub max_workgroup_invocations: u32,
    pub max_workgroup_count: [u32; 3],
    pub subgroup_size: u32,
    pub float32_atomic_add: bool,
    pub timestamps: bool,
    pub timestamp_period_ns: f32,
    pub queue_family: u32,
    pub validation_enabled: bool,
}

struct ValidationSink {
    errors: Arc<AtomicU64>,
}

pub(crate) struct DeviceShared {
    _entry: ash::Entry,
    pub(crate) instance: ash::Instance,
    debug: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
    // Boxed so the pointer handed to the messenger stays put; freed after the messenger.
    _sink: Box<ValidationSink>,
    pub(crate) device: ash::Device,
    // Vulkan requires external synchronisation of a queue; the lock is uncontended because
    // the tracker thread owns the GPU.
    pub(crate) queue: Mutex<vk::Queue>,
    pub(crate) queue_family: u32,
    pub(crate) pipeline_cache: vk::PipelineCache,
    // Descriptor sets are allocated at set-up only, so this lock is off the hot path.
    pub(crate) descriptor_pool: Mutex<vk::DescriptorPool>,
    pub(crate) memory_allocations: AtomicU64,
    pub(crate) info: DeviceInfo,
    pub(crate) memory_properties: vk::PhysicalDeviceMemoryProperties,
    validation_errors: Arc<AtomicU64>,
}

impl Drop for DeviceShared {
    fn drop(&mut self) {
        // SAFETY: every child object holds an Arc to this struct, so all of them are gone.
        unsafe {
            let _ = self.device.device_wait_idle();
            if let Ok(pool) = self.descriptor_pool.lock() {
                self.device.destroy_descriptor_pool(*pool, None);
            }
            self.device
                .destroy_pipeline_cache(self.pipeline_cache, None);
            self.device.destroy_device(None);
            if let Some((loader, messenger)) = self.debug.take() {
                loader.destroy_debug_utils_messenger(messenger, None);
            }
            self.instance.destroy_instance(None);
        }
    }
}

/// The engine's handle on the device. Cheap to clone.
#[derive(Clone)]
pub struct Gpu {
    pub(crate) shared: Arc<DeviceShared>,
}

unsafe extern "system" fn on_validation_message(
    severity: vk::DebugUtilsMessageSeverityFlagsEXT,
    _types: vk::DebugUtilsMessageTypeFlagsEXT,
    data: *const vk::DebugUtilsMessengerCallbackDataEXT<'_>,
    user: *mut c_void,
) -> vk::Bool32 {
    // SAFETY: the layer passes valid pointers for the duration of the call; `user` is the
    // boxed sink that outlives the messenger.
    let message = unsafe {
        if data.is_null() || (*data).p_message.is_null() {
            "(no message)".to_string()
        } else {
            CStr::from_ptr((*data).p_message)
                .to_string_lossy()
                .into_owned()
        }
    };
    if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::ERROR) {
        if !user.is_null() {
            // SAFETY: `user` is the `ValidationSink` passed as p_user_data when the messenger was
            // created; the instance, and so the sink, outlives the messenger.
            let sink = unsafe { &*(user as *const ValidationSink) };
            sink.errors.fetch_add(1, Ordering::SeqCst);
        }
        tracing::error!(target: "vulkan", "{message}");
        eprintln!("vulkan validation error: {message}");
    } else {
        tracing::warn!(target: "vulkan", "{message}");
    }
    vk::FALSE
}

fn validation_wanted(v: Validation) -> bool {
    match v {
        Validation::On => true,
        Validation::Off => false,
        Validation::Auto => match std::env::var("GSRELOC_VALIDATION").as_deref() {
            Ok("0") => false,
            Ok("1") => true,
            _ => cfg!(debug_assertions),
        },
    }
}

fn layer_available(entry: &ash::Entry, name: &CStr) -> bool {
    // SAFETY: plain enumeration call.
    unsafe { entry.enumerate_instance_layer_properties() }
        .map(|layers| {
            layers
                .iter()
                .any(|l| l.layer_name_as_c_str().is_ok_and(|n| n == name))
        })
        .unwrap_or(false)
}

impl Gpu {
    /// Loads Vulkan, picks the device (see [`choose_device`]) and creates the compute queue.
    pub fn new(config: &GpuConfig) -> GpuResult<Gpu> {
        // SAFETY: loading the system Vulkan loader; ash keeps the library alive in `Entry`.
        let entry = unsafe { ash::Entry::load() }.map_err(|e| GpuError::Loader(e.to_string()))?;
        let validation =
            validation_wanted(config.validation) && layer_available(&entry, VALIDATION_LAYER);
        let errors = Arc::new(AtomicU64::new(0));
        let sink = Box::new(ValidationSink {
            errors: errors.clone(),
        });
        let mut debug_info = vk::DebugUtilsMessengerCreateInfoEXT::default()
            .message_severity(
                vk::DebugUtilsMessageSeverityFlagsEXT::ERROR
                    | vk::DebugUtilsMessageSeverityFlagsEXT::WARNING,
            )
            .message_type(
                vk::DebugUtilsMessageTypeFlagsEXT::GENERAL
                    | vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION
                    | vk::DebugUtilsMessageTypeFlagsEXT::PERFORMANCE,
            )
            .pfn_user_callback(Some(on_validation_message))
            .user_data(&*sink as *const ValidationSink as *mut c_void);

        let app_name = c"gsreloc";
        let app = vk::ApplicationInfo::default()
            .application_name(app_name)
            .engine_name(app_name)
            .api_version(vk::API_VERSION_1_2);
        let layers = [VALIDATION_LAYER.as_ptr()];
        let extensions = [ash::ext::debug_utils::NAME.as_ptr()];
        let mut instance_info = vk::InstanceCreateInfo::default().application_info(&app);
        if validation {
            instance_info = instance_info
                .enabled_layer_names(&layers)
                .enabled_extension_names(&extensions)
                .push_next(&mut debug_info);
        }
        // SAFETY: the create info and everything it points to live across the call.
        let instance = unsafe { entry.create_instance(&instance_info, None) }
            .map_err(vk_err("vkCreateInstance"))?;

        let debug = if validation {
            let loader = ash::ext::debug_utils::Instance::new(&entry, &instance);
            let info = vk::DebugUtilsMessengerCreateInfoEXT {
                p_next: std::ptr::null(),
                ..debug_info
            };
            // SAFETY: the instance is alive and `info` is a valid messenger create info whose
            // user data outlives the messenger.
            match unsafe { loader.create_debug_utils_messenger(&info, None) } {
                Ok(m) => Some((loader, m)),
                Err(e) => {
                    // SAFETY: no object was created from the instance yet, so it can be
                    // destroyed.
                    unsafe { instance.destroy_instance(None) };
                    return Err(GpuError::from_vk("vkCreateDebugUtilsMessengerEXT", e));
                }
            }
        } else {
            None
        };

        match Self::create_device(&instance, config, validation) {
            Ok((device, queue, info, memory_properties)) => Self::finish(FinishParts {
                entry,
                instance,
                debug,
                sink,
                errors,
                device,
                queue,
                info,
                memory_properties,
                max_sets: config.max_descriptor_sets,
                cache_seed: config
                    .pipeline_cache_file
                    .as_ref()
                    .and_then(|p| std::fs::read(p).ok())
                    .unwrap_or_default(),
            }),
            Err(e) => {
                // SAFETY: device creation failed: the messenger and the instance are destroyed
                // once, messenger first, and nothing else uses them.
                unsafe {
                    if let Some((loader, m)) = debug {
                        loader.destroy_debug_utils_messenger(m, None);
                    }
                    instance.destroy_instance(None);
                }
                Err(e)
            }
        }
    }

    #[allow(clippy::type_complexity)]
    fn create_device(
        instance: &ash::Instance,
        config: &GpuConfig,
        validation: bool,
    ) -> GpuResult<(
        ash::Device,
        vk::Queue,
        DeviceInfo,
        vk::PhysicalDeviceMemoryProperties,
    )> {
        let candidates = DeviceCandidate::enumerate(instance)?;
        let filter = config.device_filter.clone().or_else(|| {
            std::env::var("GSRELOC_DEVICE")
                .ok()
                .filter(|s| !s.is_empty())
        });
        let chosen = choose_device(&candidates, filter.as_deref())?;

        let physical = chosen.physical;
        // SAFETY: `physical` came from this instance.
        let extensions = unsafe { instance.enumerate_device_extension_properties(physical) }
            .map_err(vk_err("vkEnumerateDeviceExtensionProperties"))?;
        let has_ext = |name: &CStr| {
            extensions
                .iter()
                .any(|e| e.extension_name_as_c_str().is_ok_and(|n| n == name))
        };

        let mut atomic_float = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default();
        let atomic_ext = has_ext(ash::ext::shader_atomic_float::NAME);
        if atomic_ext {
            let mut features2 = vk::PhysicalDeviceFeatures2::default().push_next(&mut atomic_float);
            // SAFETY: `physical` was enumerated from this instance; `features2` chains only
            // structs that live on this stack frame.
            unsafe { instance.get_physical_device_features2(physical, &mut features2) };
        }
        let float_atomics = atomic_ext && atomic_float.shader_buffer_float32_atomic_add == vk::TRUE;

        let mut subgroup = vk::PhysicalDeviceSubgroupProperties::default();
        let mut maintenance3 = vk::PhysicalDeviceMaintenance3Properties::default();
        let mut props2 = vk::PhysicalDeviceProperties2::default()
            .push_next(&mut subgroup)
            .push_next(&mut maintenance3);
        // SAFETY: `physical` was enumerated from this instance; `props2` chains only structs that
        // live on this stack frame.
        unsafe { instance.get_physical_device_properties2(physical, &mut props2) };
        let props = props2.properties;
        let limits = props.limits;

        let queue_families =
            // SAFETY: `physical` was enumerated from this instance.
            unsafe { instance.get_physical_device_queue_family_properties(physical) };
        let queue_family = chosen.compute_family;
        let timestamp_bits = queue_families[queue_family as usize].timestamp_valid_bits;

        let priorities = [1.0f32];
        let queue_info = [vk::DeviceQueueCreateInfo::default()
            .queue_family_index(queue_family)
            .queue_priorities(&priorities)];
        let mut ext_names: Vec<*const std::ffi::c_char> = Vec::new();
        let mut enabled_atomic = vk::PhysicalDeviceShaderAtomicFloatFeaturesEXT::default()
            .shader_buffer_float32_atomic_add(true);
        let mut vk12 = vk::PhysicalDeviceVulkan12Features::default();
        let mut features2 = vk::PhysicalDeviceFeatures2::default().push_next(&mut vk12);
        if float_atomics {
            ext_names.push(ash::ext::shader_atomic_float::NAME.as_ptr());
            features2 = features2.push_next(&mut enabled_atomic);
        }
        let device_info = vk::DeviceCreateInfo::default()
            .queue_create_infos(&queue_info)
            .enabled_extension_names(&ext_names)
            .push_next(&mut features2);
        // SAFETY: the create info and its chain live across the call.
        let device = unsafe { instance.create_device(physical, &device_info, None) }
            .map_err(vk_err("vkCreateDevice"))?;
        // SAFETY: `queue_family` has a compute queue and the device was created with one queue in
        // it.
        let queue = unsafe { device.get_device_queue(queue_family, 0) };
        // SAFETY: `physical` was enumerated from this instance.
        let memory_properties = unsafe { instance.get_physical_device_memory_properties(physical) };

        let info = DeviceInfo {
            name: chosen.name.clone(),
            kind: chosen.kind_name().to_string(),
            host_cpu: chosen.kind == vk::PhysicalDeviceType::CPU,
            api_version: format!(
                "{}.{}.{}",
                vk::api_version_major(props.api_version),
                vk::api_version_minor(props.api_version),
                vk::api_version_patch(props.api_version)
            ),
            driver_version: props.driver_version,
            max_shared_memory_bytes: limits.max_compute_shared_memory_size,
            max_storage_buffer_range: limits.max_storage_buffer_range,
            max_texel_buffer_elements: limits.max_texel_buffer_elements,
            max_memory_allocation_size: maintenance3.max_memory_allocation_size,
            max_workgroup_invocations: limits.max_compute_work_group_invocations,
            max_workgroup_count: limits.max_compute_work_group_count,
            subgroup_size: subgroup.subgroup_size,
            float32_atomic_add: float_atomics,
            timestamps: timestamp_bits > 0 && limits.timestamp_period > 0.0,
            timestamp_period_ns: limits.timestamp_period,
            queue_family,
            validation_enabled: validation,
        };
        Ok((device, queue, info, memory_properties))
    }

    fn finish(p: FinishParts) -> GpuResult<Gpu> {
        // SAFETY: called only on failure during set-up, when nothing created from these handles
        // is in use; each is destroyed once, children before the device and the device before the
        // instance.
        let destroy_all = |p: &FinishParts| unsafe {
            p.device.destroy_device(None);
            if let Some((loader, m)) = &p.debug {
                loader.destroy_debug_utils_messenger(*m, None);
            }
            p.instance.destroy_instance(None);
        };
        let seeded = vk::PipelineCacheCreateInfo::default().initial_data(&p.cache_seed);
        let empty = vk::PipelineCacheCreateInfo::default();
        // A seed the driver rejects outright is dropped rather than failing start-up.
        // SAFETY: the device is alive; `seeded` points at the cache bytes, which outlive the
        // call.
        let created = unsafe { p.device.create_pipeline_cache(&seeded, None) }
            // SAFETY: the device is alive; `empty` is a valid create info.
            .or_else(|_| unsafe { p.device.create_pipeline_cache(&empty, None) });
        let pipeline_cache = match created {
            Ok(c) => c,
            Err(e) => {
                destroy_all(&p);
                return Err(GpuError::from_vk("vkCreatePipelineCache", e));
            }
        };
        let sizes = [
            vk::DescriptorPoolSize {
                ty: vk::DescriptorType::STORAGE_BUFFER,
                descriptor_count: p.max_sets * 8,
            },
            vk::DescriptorPoolSize {
                ty: vk::DescriptorType::UNIFORM_TEXEL_BUFFER,
                descriptor_count: p.max_sets * 2,
            },
            vk::DescriptorPoolSize {
                ty: vk::DescriptorType::STORAGE_TEXEL_BUFFER,
                descriptor_count: p.max_sets * 2,
            },
        ];
        let pool_info = vk::DescriptorPoolCreateInfo::default()
            .flags(vk::DescriptorPoolCreateFlags::FREE_DESCRIPTOR_SET)
            .max_sets(p.max_sets)
            .pool_sizes(&sizes);
        // SAFETY: the device is alive; `pool_info` points at `sizes`, which outlives the call.
        let descriptor_pool = match unsafe { p.device.create_descriptor_pool(&pool_info, None) } {
            Ok(pool) => pool,
            Err(e) => {
                // SAFETY: the pool failed, so the pipeline cache created above is unused and is
                // destroyed once.
                unsafe { p.device.destroy_pipeline_cache(pipeline_cache, None) };
                destroy_all(&p);
                return Err(GpuError::from_vk("vkCreateDescriptorPool", e));
            }
        };
        let queue_family = p.info.queue_family;
        Ok(Gpu {
            shared: Arc::new(DeviceShared {
                _entry: p.entry,
                instance: p.instance,
                debug: p.debug,
                _sink: p.sink,
                device: p.device,
                queue: Mutex::new(p.queue),
                queue_family,
                pipeline_cache,
                descriptor_pool: Mutex::new(descriptor_pool),
                memory_allocations: AtomicU64::new(0),
                info: p.info,
                memory_properties: p.memory_properties,
                validation_errors: p.errors,
            }),
        })
    }

    pub fn info(&self) -> &DeviceInfo {
        &self.shared.info
    }

    /// How many device-memory allocations (vkAllocateMemory) the engine has made. Only the
    /// arena allocates, at start-up; a frame loop that changes this number is a bug.
    pub fn memory_allocations(&self) -> u64 {
        self.shared.memory_allocations.load(Ordering::SeqCst)
    }

    /// Validation errors reported so far. The counter outlives the `Gpu`, so a test can check
    /// it after everything has been dropped (leaks are reported at device destruction).
    pub fn validation_errors(&self) -> Arc<AtomicU64> {
        self.shared.validation_errors.clone()
    }

    fn pipeline_cache_data(&self) -> GpuResult<Vec<u8>> {
        // SAFETY: the pipeline cache belongs to this live device; the first call reads its size,
        // the second fills a buffer of that size.
        unsafe {
            self.shared
                .device
                .get_pipeline_cache_data(self.shared.pipeline_cache)
        }
        .map_err(vk_err("vkGetPipelineCacheData"))
    }

    /// Size of the driver's pipeline cache blob, in bytes.
    pub fn pipeline_cache_bytes(&self) -> usize {
        self.pipeline_cache_data().map(|d| d.len()).unwrap_or(0)
    }

    /// Writes the pipeline cache to `path` atomically (temporary name, sync, rename) and
    /// returns its size.
    pub fn save_pipeline_cache(&self, path: &std::path::Path) -> GpuResult<usize> {
        let data = self.pipeline_cache_data()?;
        let io = |e: std::io::Error| GpuError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let tmp = path.with_extension("tmp");
        {
            use std::io::Write;
            let mut f = std::fs::File::create(&tmp).map_err(io)?;
            f.write_all(&data).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)?;
        Ok(data.len())
    }
}

struct FinishParts {
    entry: ash::Entry,
    instance: ash::Instance,
    debug: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
    sink: Box<ValidationSink>,
    errors: Arc<AtomicU64>,
    device: ash::Device,
    queue: vk::Queue,
    info: DeviceInfo,
    memory_properties: vk::PhysicalDeviceMemoryProperties,
    max_sets: u32,
    cache_seed: Vec<u8>,
}

/// Lists the Vulkan devices there are, as `name (kind)`, without creating one.
pub fn list_devices() -> GpuResult<Vec<String>> {
    // SAFETY: loading the system's Vulkan loader runs no Rust code that could break our
    // invariants; failure is an error.
    let entry = unsafe { ash::Entry::load() }.map_err(|e| GpuError::Loader(e.to_string()))?;
    let app = vk::ApplicationInfo::default().api_version(vk::API_VERSION_1_2);
    let info = vk::InstanceCreateInfo::default().application_info(&app);
    let instance =
        // SAFETY: `info` points at `app`, which outlives the call.
        unsafe { entry.create_instance(&info, None) }.map_err(vk_err("vkCreateInstance"))?;
    let names =
        DeviceCandidate::enumerate(&instance).map(|c| c.iter().map(|d| d.label()).collect());
    // SAFETY: the instance is used only to list devices above and created nothing that lives on.
    unsafe { instance.destroy_instance(None) };
    names
}
