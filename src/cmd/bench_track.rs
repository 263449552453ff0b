//! `gsreloc bench track`: latency percentiles of the whole frame loop (ingest, tracking on
//! the GPU, publish) on the synthetic street, whose frames are rendered from its own map. It
//! needs no dataset, so it runs as it is on a machine with a real GPU. Two runs: every frame
//! tracked (the tracker's own latency), then paced at the camera rate as on the vehicle
//! (drops and deadline misses count).

#[derive(clap::Args, Debug)]
pub struct TrackBenchArgs {
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    #[arg(long, default_value_t = 192)]
    pub height: u32,
    /// Street length in 15 cm slices (600: 90 m, about 50k Gaussians).
    #[arg(long, default_value_t = 600)]
    pub columns: usize,
    /// sift or orb (xfeat needs the model and ONNX Runtime).
    #[arg(long, default_value = "sift")]
    pub features: String,
    #[arg(long, default_value_t = 10.0)]
    pub rate_hz: f64,
    #[arg(long, default_value_t = 100.0)]
    pub deadline_ms: f64,
}

#[cfg(not(feature = "opencv"))]
pub fn bench_track(_: &TrackBenchArgs) -> anyhow::Result<()> {
    anyhow::bail!(
        "bench track runs the tracker, which uses OpenCV (PnP): build with the `opencv` feature"
    )
}

#[cfg(feature = "opencv")]
pub fn bench_track(a: &TrackBenchArgs) -> anyhow::Result<()> {
    use std::sync::Arc;
    use std::time::Duration;

    use gsreloc::daemon::config::{PriorConfig, SearchBox, TrackConfig};
    use gsreloc::daemon::keyframes::KeyframeWorker;
    use gsreloc::daemon::method::Method;
    use gsreloc::daemon::motion::Platform;
    use gsreloc::daemon::protocol::{encode_frame, FrameReader, PixelFormat};
    use gsreloc::daemon::sink::Sink;
    use gsreloc::daemon::source::read_stream;
    use gsreloc::daemon::street;
    use gsreloc::daemon::tracker::{rig_of, Tracker};
    use gsreloc::daemon::{run_loop, LoopConfig, Source, TrackStatus};
    use gsreloc::data::tum::Stamped;
    use gsreloc::eval::trajectory::live_table;
    use gsreloc::features::{extractor, FeatureKind};
    use gsreloc::loc::refine::RefineConfig;
    use gsreloc::loc::relocalize::{RelocConfig, Relocalizer, SearchConfig};

    let gpu = super::open_device()?;
    println!("device: {} ({})", gpu.info().name, gpu.info().kind);
    let cam = street::camera(a.width, a.height);
    // The street's map lives as long as the bench, and goes with it.
    let dir = gsreloc::scratch::ScratchDir::new("bench-street")?;
    let (set, gaussians) = street::write_map(&dir, a.columns, cam)?;
    let set = Arc::new(set);
    let drive = street::render_drive(&gpu, &gaussians, cam, a.frames, a.rate_hz)?;
    let truth: Vec<Stamped> = drive
        .iter()
        .map(|(ts, pose, _)| Stamped {
            timestamp: *ts,
            pose: *pose,
        })
        .collect();
    let frames: Vec<Vec<u8>> = drive
        .iter()
        .map(|(ts, _, img)| encode_frame(*ts, img.width, img.height, PixelFormat::Rgb8, &img.data))
        .collect();
    let cfg = TrackConfig {
        deadline_ms: a.deadline_ms,
        features: a.features.clone(),
        // The first frame starts at its true pose.
        prior: PriorConfig::EXACT,
        metrics_every_s: 0.0,
        ..TrackConfig::default()
    };
    // The street is a car's, smaller than a town: a lost track searches ±1 m around its
    // prediction in half-metre steps, and submaps are a street's length.
    let method = Method {
        recover_search: SearchBox {
            range_m: 1.0,
            step_m: 0.5,
            yaw_range_deg: 0.0,
            step_yaw_deg: 5.0,
        },
        submap_radius: 60.0,
        reselect_distance: 8.0,
        ..Method::of(Platform::Car)
    }
    .for_camera(cam.width);
    println!(
        "street of {} Gaussians, {} frames of {}x{} at {} Hz, deadline {} ms, {} features",
        gaussians.len(),
        a.frames,
        cam.width,
        cam.height,
        a.rate_hz,
        a.deadline_ms,
        a.features
    );
    for (name, every_frame) in [("every frame", true), ("paced at the camera rate", false)] {
        let reloc_cfg = RelocConfig {
            search: SearchConfig {
                batch: 1,
                early_ncc: -1.0,
                ..SearchConfig::default()
            },
            // The tracker's inlier threshold for the relocalizer's refinement too.
            refine: RefineConfig {
                min_inliers: method.min_inliers,
                ..RefineConfig::default()
            },
            submap_radius: method.submap_radius,
            max_gaussians: gaussians.len(),
            refine_downsample: method.refine_downsample(cam.width),
            background: street::SKY,
            double_buffered: true,
            ..RelocConfig::default()
        };
        let kind: FeatureKind = a.features.parse()?;
        let reloc = Relocalizer::new(&gpu, cam, reloc_cfg, extractor(kind, 1000, None)?)?;
        let worker =
            KeyframeWorker::beside(&gpu, &reloc, Box::new(move || extractor(kind, 1000, None)))?;
        let rig = rig_of(&set, &cfg, None);
        let mut tracker = Tracker::new(
            reloc,
            Arc::clone(&set),
            cfg.clone(),
            method.clone(),
            rig,
            street::pose_at(0.0),
            worker,
        );
        let bytes = frames.clone();
        let (tx, rx) = crossbeam::channel::unbounded();
        let period = Duration::from_secs_f64(1.0 / a.rate_hz);
        let source: Source = Box::new(move |ing| {
            let start = std::time::Instant::now();
            for (i, f) in bytes.iter().enumerate() {
                if !every_frame {
                    if let Some(w) = (period * i as u32).checked_sub(start.elapsed()) {
                        std::thread::sleep(w);
                    }
                }
                read_stream(&mut FrameReader::new(&f[..]), ing);
            }
            Ok(())
        });
        let lc = LoopConfig::new(&cfg, &method, every_frame);
        let allocations = gpu.memory_allocations();
        let summary = run_loop(&mut tracker, source, vec![Sink::Channel(tx)], &lc)
            .map_err(anyhow::Error::msg)?;
        println!("{name}: {summary}");
        let est: Vec<Stamped> = rx
            .try_iter()
            .filter(|o| matches!(o.status, TrackStatus::Tracking | TrackStatus::Relocalizing))
            .filter_map(|o| {
                o.pose.map(|pose| Stamped {
                    timestamp: o.timestamp,
                    pose,
                })
            })
            .collect();
        match live_table(&truth, &est, 0.01) {
            Ok(t) => print!("{t}"),
            Err(e) => println!("  no trajectory to evaluate: {e}"),
        }
        println!(
            "  device memory allocations during the loop: {}",
            gpu.memory_allocations() - allocations
        );
    }
    std::fs::remove_dir_all(&dir).ok();
    Ok(())
}
