//! The compute engine on ash: device, memory arena, kernels, command streams and timings.

mod arena;
mod context;
mod error;
mod kernel;
pub mod rates;
mod select;
pub mod shaders;
mod stream;

pub use arena::{Arena, ArenaCapacities, Buffer, MemoryKind, TexelView};
pub use context::{list_devices, DeviceInfo, Gpu, GpuConfig, Validation};
pub use error::{GpuError, GpuResult};
pub use kernel::{Binding, BoundKernel, Kernel, Resource};
pub use select::{choose_device, DeviceCandidate};
pub use stream::{DispatchTiming, Stream};
