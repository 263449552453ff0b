//! The engine's fixed budget, typed errors and device choice, on lavapipe.

mod common;

use common::{small_arena, test_gpu};
use gsreloc::gpu::{
    ArenaCapacities, Gpu, GpuConfig, GpuError, Kernel, MemoryKind, Resource, Stream, Validation,
};
use gsreloc::loc::ncc::{structured_images, GpuNcc};

#[test]
fn a_thousand_ncc_dispatches_allocate_nothing() {
    let t = test_gpu(small_arena());
    let mut ncc = GpuNcc::new(&t.gpu, &t.arena, 64, 64, 32).unwrap();
    let query = structured_images(1, 64, 64, 1);
    let batch = structured_images(2, 64, 64, 32);
    let mut scores = vec![0.0; 32];
    ncc.score(&query, &batch, &mut scores).unwrap();
    let first = scores.clone();

    let allocations = t.gpu.memory_allocations();
    let used = (
        t.arena.used(MemoryKind::DeviceLocal),
        t.arena.used(MemoryKind::HostVisible),
    );
    assert_eq!(
        allocations, 2,
        "the arena's two blocks are the only allocations"
    );
    for i in 0..1000 {
        if i % 100 == 0 {
            ncc.score(&query, &batch, &mut scores).unwrap();
        } else {
            ncc.score_resident(32, &mut scores).unwrap();
        }
    }
    assert_eq!(
        t.gpu.memory_allocations(),
        allocations,
        "device memory was allocated"
    );
    assert_eq!(
        (
            t.arena.used(MemoryKind::DeviceLocal),
            t.arena.used(MemoryKind::HostVisible)
        ),
        used,
        "the arena grew"
    );
    assert_eq!(scores, first, "repeated dispatches are deterministic");
    drop(ncc);
    t.finish();
}

#[test]
fn a_request_beyond_the_arena_names_the_capacity() {
    let t = test_gpu(ArenaCapacities {
        device_local: 1 << 20,
        host_visible: 1 << 20,
    });
    let ok = t.arena.buffer(MemoryKind::DeviceLocal, 512 << 10).unwrap();
    let err = t
        .arena
        .buffer(MemoryKind::DeviceLocal, 768 << 10)
        .err()
        .expect("over capacity");
    match &err {
        GpuError::CapacityExceeded {
            arena,
            capacity,
            requested,
            ..
        } => {
            assert_eq!(*arena, "device-local");
            assert_eq!(*capacity, 1 << 20);
            assert!(*requested >= 768 << 10);
        }
        other => panic!("expected CapacityExceeded, got {other:?}"),
    }
    assert!(err.to_string().contains("1048576 bytes"), "{err}");
    // A failed request leaves the arena as it was.
    assert!(t.arena.used(MemoryKind::DeviceLocal) <= 600 << 10);
    let again = t
        .arena
        .buffer(MemoryKind::HostVisible, 2 << 20)
        .err()
        .expect("over capacity");
    assert!(again.to_string().contains("host-visible arena"), "{again}");
    // The NCC kernel's buffers do not fit either: a typed error, not a panic.
    let ncc = GpuNcc::new(&t.gpu, &t.arena, 128, 128, 64);
    assert!(matches!(ncc, Err(GpuError::CapacityExceeded { .. })));
    drop(ok);
    t.finish();
}

#[test]
fn an_unknown_device_lists_the_devices_there_are() {
    let config = GpuConfig {
        device_filter: Some("no-such-gpu-xyz".into()),
        validation: Validation::Off,
        ..GpuConfig::default()
    };
    let err = Gpu::new(&config).err().expect("no device matches");
    let text = err.to_string();
    assert!(matches!(err, GpuError::UnknownDevice { .. }), "{text}");
    assert!(text.contains("no-such-gpu-xyz"), "{text}");
    let devices = gsreloc::gpu::list_devices().unwrap();
    assert!(!devices.is_empty());
    for d in &devices {
        assert!(text.contains(d.as_str()), "{text} should list {d}");
    }
}

#[test]
fn a_device_can_be_picked_by_name() {
    let devices = gsreloc::gpu::list_devices().unwrap();
    let name = devices
        .last()
        .unwrap()
        .rsplit_once(" (")
        .unwrap()
        .0
        .to_string();
    let config = GpuConfig {
        device_filter: Some(name.to_uppercase()),
        ..GpuConfig::default()
    };
    let gpu = Gpu::new(&config).unwrap();
    assert_eq!(gpu.info().name, name);
}

#[test]
fn misuse_of_streams_and_kernels_is_an_error() {
    let t = test_gpu(small_arena());
    let kernel = Kernel::embedded(&t.gpu, "ncc", 3, 16).unwrap();
    let a = t.arena.buffer(MemoryKind::DeviceLocal, 1024).unwrap();
    let err = kernel.bind(&[&a]).err().expect("wrong binding count");
    assert!(
        err.to_string()
            .contains("takes [Storage, Storage, Storage], [Storage] were given"),
        "{err}"
    );
    // A texel view where a storage buffer is declared is refused, and the other way round.
    let view = a.texel_view(ash::vk::Format::R32_UINT, 4).unwrap();
    let err = kernel
        .bind_resources(&[
            Resource::Texels(&view),
            Resource::Storage(&a),
            Resource::Storage(&a),
        ])
        .err()
        .expect("a texel view for a storage buffer");
    assert!(
        err.to_string()
            .contains("[Texels, Storage, Storage] were given"),
        "{err}"
    );
    assert!(
        a.texel_view(ash::vk::Format::R32G32B32A32_UINT, 2048)
            .is_err(),
        "no whole texel"
    );
    let bound = kernel.bind(&[&a, &a, &a]).unwrap();
    let mut stream = Stream::new(&t.gpu, 2).unwrap();
    let err = stream
        .dispatch(&bound, &[0u8; 16], [1, 1, 1], "x")
        .unwrap_err();
    assert!(err.to_string().contains("begin"), "{err}");
    stream.begin().unwrap();
    let err = stream
        .dispatch(&bound, &[0u8; 8], [1, 1, 1], "x")
        .unwrap_err();
    assert!(
        err.to_string().contains("16 bytes of push constants"),
        "{err}"
    );
    let host = t.arena.buffer(MemoryKind::HostVisible, 64).unwrap();
    assert!(
        stream.copy(&host, &a, 128).is_err(),
        "copy larger than the source"
    );
    stream.submit_and_wait().unwrap();
    assert!(
        a.write(&[1.0f32]).is_err(),
        "device-local buffers are not mapped"
    );
    assert!(host.write(&[0u8; 65]).is_err(), "write past the end");
    assert!(matches!(
        Kernel::embedded(&t.gpu, "nope", 1, 0),
        Err(GpuError::ShaderMissing(_))
    ));
    drop((bound, kernel, view, a, host, stream));
    t.finish();
}

#[test]
fn the_pipeline_cache_survives_a_restart() {
    let dir = std::env::temp_dir().join(format!("gsreloc-cache-test-{}", std::process::id()));
    let file = dir.join("pipelines.bin");
    let config = GpuConfig {
        pipeline_cache_file: Some(file.clone()),
        ..GpuConfig::default()
    };
    let gpu = Gpu::new(&config).unwrap();
    let kernel = Kernel::embedded(&gpu, "ncc", 3, 16).unwrap();
    let saved = gpu.save_pipeline_cache(&file).unwrap();
    assert_eq!(std::fs::metadata(&file).unwrap().len() as usize, saved);
    drop((kernel, gpu));
    // A second start seeds its cache from the file: it holds at least what was saved.
    let gpu = Gpu::new(&config).unwrap();
    assert!(gpu.pipeline_cache_bytes() >= saved, "cache not seeded");
    // A corrupt file is ignored, not fatal.
    std::fs::write(&file, b"not a pipeline cache").unwrap();
    drop(gpu);
    let gpu = Gpu::new(&config).unwrap();
    Kernel::embedded(&gpu, "ncc", 3, 16).unwrap();
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_device_rates_are_measured_and_bound_a_kernel_by_the_slower_of_the_two() {
    let t = test_gpu(small_arena());
    let rates = gsreloc::gpu::rates::measure(&t.gpu).unwrap();
    // lavapipe on two cores: gigabytes and gigaflops a second, not zero, not absurd.
    assert!(
        (1e8..1e13).contains(&rates.bandwidth_bytes_per_s),
        "{rates:?}"
    );
    assert!((1e8..1e14).contains(&rates.flops_per_s), "{rates:?}");
    let bytes_only = rates.bound_s(rates.bandwidth_bytes_per_s, 0.0);
    assert!((bytes_only - 1.0).abs() < 1e-9, "{bytes_only}");
    let both = rates.bound_s(rates.bandwidth_bytes_per_s, 2.0 * rates.flops_per_s);
    assert!((both - 2.0).abs() < 1e-9, "{both}");
    t.finish();
}
