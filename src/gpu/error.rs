//! Typed engine errors: every Vulkan result is mapped here, never unwrapped.

use ash::vk;

#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error("the Vulkan loader (libvulkan.so.1) could not be loaded: {0}")]
    Loader(String),
    #[error("the GPU device was lost during {call}")]
    DeviceLost { call: &'static str },
    #[error("out of {kind} memory during {call}")]
    OutOfMemory {
        call: &'static str,
        kind: &'static str,
    },
    #[error("{call} failed: {result}")]
    Vulkan {
        call: &'static str,
        result: vk::Result,
    },
    #[error(
        "{arena} arena capacity exceeded: {requested} bytes requested with {used} of its \
         {capacity} bytes in use (raise the {arena} capacity)"
    )]
    CapacityExceeded {
        arena: &'static str,
        capacity: u64,
        used: u64,
        requested: u64,
    },
    #[error(
        "the {arena} arena of {capacity} bytes is larger than the device's largest allocation \
         ({max} bytes)"
    )]
    ArenaTooLarge {
        arena: &'static str,
        capacity: u64,
        max: u64,
    },
    #[error("no Vulkan device matches GSRELOC_DEVICE={wanted:?}; the devices are: {}", available.join("; "))]
    UnknownDevice {
        wanted: String,
        available: Vec<String>,
    },
    #[error("no Vulkan device with a compute queue was found")]
    NoDevice,
    #[error("no memory type suits the {0} arena")]
    NoMemoryType(&'static str),
    #[error("shader `{0}` is not embedded in this build")]
    ShaderMissing(String),
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{what}: {detail}")]
    InvalidUse { what: &'static str, detail: String },
}

pub type GpuResult<T> = Result<T, GpuError>;

impl GpuError {
    /// Maps a failed Vulkan call to the error a caller can act on.
    pub fn from_vk(call: &'static str, result: vk::Result) -> Self {
        match result {
            vk::Result::ERROR_DEVICE_LOST => GpuError::DeviceLost { call },
            vk::Result::ERROR_OUT_OF_DEVICE_MEMORY => GpuError::OutOfMemory {
                call,
                kind: "device",
            },
            vk::Result::ERROR_OUT_OF_HOST_MEMORY => GpuError::OutOfMemory { call, kind: "host" },
            result => GpuError::Vulkan { call, result },
        }
    }
}

/// `result.map_err(vk_err("vkCreateBuffer"))`
pub fn vk_err(call: &'static str) -> impl Fn(vk::Result) -> GpuError {
    move |result| GpuError::from_vk(call, result)
}
