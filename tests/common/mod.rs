//! Shared set-up of the GPU tests: the engine on lavapipe (or whatever `GSRELOC_DEVICE`
//! picks) with the validation layers on when installed, and a check that they stayed quiet.

#![allow(dead_code)]

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use gsreloc::gpu::{Arena, ArenaCapacities, Gpu, GpuConfig, Validation};

pub struct TestGpu {
    pub gpu: Gpu,
    pub arena: Arena,
    errors: Arc<AtomicU64>,
}

pub fn test_gpu(capacities: ArenaCapacities) -> TestGpu {
    let config = GpuConfig {
        validation: Validation::Auto,
        ..GpuConfig::default()
    };
    let gpu = Gpu::new(&config).expect("a Vulkan device (lavapipe in CI)");
    if !gpu.info().validation_enabled {
        eprintln!("note: Vulkan validation layers not installed; running without them");
    }
    let arena = Arena::new(&gpu, capacities).expect("the arena");
    let errors = gpu.validation_errors();
    TestGpu { gpu, arena, errors }
}

impl TestGpu {
    /// Drops the engine (so leaks are reported) and fails on any validation error.
    pub fn finish(self) {
        let errors = self.errors.clone();
        drop(self);
        assert_eq!(
            errors.load(Ordering::SeqCst),
            0,
            "Vulkan validation errors (see stderr)"
        );
    }
}

pub fn small_arena() -> ArenaCapacities {
    ArenaCapacities {
        device_local: 64 << 20,
        host_visible: 64 << 20,
    }
}
