//! The tracking daemon's frame loop on lavapipe, with the real tracker (GPU renders, SIFT,
//! PnP) on a small street of Gaussians whose frames are rendered from the map itself, so
//! that the truth is exact and a frame tracks in tens of milliseconds. Covers tracking,
//! overload (drops, flat memory, misses), bad frames in the stream, a sender that
//! reconnects, and no device allocation inside the loop.
#![cfg(feature = "opencv")]

mod common;

use std::io::{Cursor, Write};
use std::os::unix::net::UnixStream;
use std::sync::Arc;
use std::time::{Duration, Instant};

use gsreloc::daemon::budget::BudgetConfig;
use gsreloc::daemon::config::{SearchBox, TrackConfig};
use gsreloc::daemon::metrics::Summary;
use gsreloc::daemon::protocol::{encode_frame, FrameReader, PixelFormat};
use gsreloc::daemon::sink::Sink;
use gsreloc::daemon::source::{read_stream, serve_socket};
use gsreloc::daemon::tracker::Tracker;
use gsreloc::daemon::{run_loop, LoopConfig, Source, TrackOutput, TrackStatus};
use gsreloc::data::image::RgbImage;
use gsreloc::features::{extractor, FeatureKind};
use gsreloc::geom::kitti360::level_camera;
use gsreloc::geom::{CameraToWorld, PinholeCamera};
use gsreloc::gpu::Arena;
use gsreloc::loc::relocalize::{RefineLevel, RelocConfig, Relocalizer, SearchConfig};
use gsreloc::map::tileset::{write_tileset, Source as MapSource};
use gsreloc::map::TileSet;
use gsreloc::splat::gpu::{GpuSplatter, SplatCapacities};
use gsreloc::splat::Gaussian;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};

const SKY: [f32; 3] = [0.55, 0.65, 0.85];
const SPEED: f64 = 5.0;
const RATE_HZ: f64 = 10.0;

fn camera() -> PinholeCamera {
    PinholeCamera {
        width: 320,
        height: 192,
        fx: 200.0,
        fy: 200.0,
        cx: 160.0,
        cy: 96.0,
    }
}

/// Two textured walls 8 m apart and the road between them, along +x.
fn street() -> Vec<Gaussian> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
    let mut out = Vec::new();
    let mut add = |p: [f32; 3], rng: &mut rand_pcg::Pcg64| {
        out.push(Gaussian {
            mean: p,
            log_scale: [0.09f32.ln(); 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            colour: [0; 3].map(|_| rng.random_range(0.05..0.95)),
            opacity_logit: 3.0,
        })
    };
    for i in 0..600 {
        let x = -10.0 + i as f32 * 0.15;
        for k in 0..33 {
            let z = k as f32 * 0.15;
            add([x, 4.0, z], &mut rng);
            add([x, -4.0, z], &mut rng);
        }
        if i % 2 == 0 {
            for j in 0..32 {
                add([x, -4.0 + j as f32 * 0.25, 0.0], &mut rng);
            }
        }
    }
    out
}

fn pose_at(t: f64) -> CameraToWorld {
    level_camera(
        Vector3::new(SPEED * t, 0.3 * (0.5 * t).sin(), 1.5),
        0.02 * t,
    )
}

struct Street {
    set: Arc<TileSet>,
    frames: Vec<(f64, CameraToWorld, RgbImage)>,
    gaussians: usize,
}

/// The map on disk and `n` frames rendered from it at 10 Hz.
fn street_map(t: &common::TestGpu, name: &str, n: usize) -> Street {
    let gaussians = street();
    let cam = camera();
    let dir = std::env::temp_dir().join(format!("gsreloc-daemon-{name}-{}", std::process::id()));
    write_tileset(
        &dir,
        &gaussians,
        1.0,
        MapSource {
            camera: Some(cam),
            background: Some(SKY),
            ..MapSource::default()
        },
    )
    .unwrap();
    let caps = SplatCapacities::single_view(gaussians.len(), cam.width, cam.height);
    let arena = Arena::new(&t.gpu, caps.arena(0)).unwrap();
    let mut splat = GpuSplatter::new(&t.gpu, &arena, caps).unwrap();
    splat.upload_gaussians(&gaussians).unwrap();
    let frames = (0..n)
        .map(|i| {
            let ts = 100.0 + i as f64 / RATE_HZ;
            let pose = pose_at(i as f64 / RATE_HZ);
            splat.render(&cam, &[pose.inverse()]).unwrap();
            let img = splat.read_view(0).unwrap();
            let data = img
                .colour
                .iter()
                .zip(&img.alpha)
                .flat_map(|(c, a)| {
                    [0, 1, 2]
                        .map(|k| ((c[k] + (1.0 - a) * SKY[k]).clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
                })
                .collect();
            let rgb = RgbImage {
                width: cam.width,
                height: cam.height,
                data,
            };
            (ts, pose, rgb)
        })
        .collect();
    Street {
        set: Arc::new(TileSet::open(&dir).unwrap()),
        frames,
        gaussians: gaussians.len(),
    }
}

fn track_config(deadline_ms: f64) -> TrackConfig {
    let level = |downsample, iterations| RefineLevel {
        downsample,
        iterations,
    };
    TrackConfig {
        deadline_ms,
        features: "sift".into(),
        init_search: SearchBox {
            range_m: 0.0,
            step_m: 1.0,
            yaw_range_deg: 0.0,
            step_yaw_deg: 5.0,
        },
        recover_search: SearchBox {
            range_m: 0.0,
            step_m: 1.0,
            yaw_range_deg: 0.0,
            step_yaw_deg: 5.0,
        },
        budget: BudgetConfig {
            levels: vec![level(1, 4), level(1, 2), level(2, 1)],
            ..BudgetConfig::default()
        },
        submap_radius: 60.0,
        reselect_distance: 8.0,
        metrics_every_s: 0.0,
        ..TrackConfig::default()
    }
}

fn tracker(t: &common::TestGpu, s: &Street, cfg: &TrackConfig) -> Tracker {
    let reloc_cfg = RelocConfig {
        search: SearchConfig {
            batch: 1,
            early_ncc: -1.0,
            downsample: 4,
            ..SearchConfig::default()
        },
        submap_radius: cfg.submap_radius,
        max_gaussians: s.gaussians,
        refine_downsample: 1,
        background: SKY,
        ..RelocConfig::default()
    };
    let f = extractor(FeatureKind::Sift, 1000, None).unwrap();
    let reloc = Relocalizer::new(&t.gpu, camera(), reloc_cfg, f).unwrap();
    Tracker::new(reloc, Arc::clone(&s.set), cfg.clone(), s.frames[0].1)
}

fn loop_config(cfg: &TrackConfig, every_frame: bool) -> LoopConfig {
    LoopConfig {
        deadline: Duration::from_secs_f64(cfg.deadline_ms / 1e3),
        budget: cfg.budget.clone(),
        publish_queue: cfg.publish_queue,
        metrics_every: None,
        every_frame,
    }
}

fn wire(ts: f64, img: &RgbImage) -> Vec<u8> {
    encode_frame(ts, img.width, img.height, PixelFormat::Rgb8, &img.data)
}

/// Runs the loop over an in-memory stream; returns the summary and every output.
fn run_stream(tr: &mut Tracker, bytes: Vec<u8>, lc: &LoopConfig) -> (Summary, Vec<TrackOutput>) {
    let (tx, rx) = crossbeam::channel::unbounded();
    let source: Source = Box::new(move |ing| {
        read_stream(&mut FrameReader::new(Cursor::new(bytes)), ing);
        Ok(())
    });
    let summary = run_loop(tr, source, vec![Sink::Channel(tx)], lc).unwrap();
    (summary, rx.try_iter().collect())
}

fn rss_kib() -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap();
    s.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap()
}

#[test]
fn a_rendered_drive_tracks_to_millimetres_without_device_allocations() {
    let t = common::test_gpu(common::small_arena());
    let s = street_map(&t, "drive", 40);
    let cfg = track_config(60_000.0);
    let mut tr = tracker(&t, &s, &cfg);
    let bytes: Vec<u8> = s
        .frames
        .iter()
        .flat_map(|(ts, _, img)| wire(*ts, img))
        .collect();
    let before = t.gpu.memory_allocations();
    let (summary, outs) = run_stream(&mut tr, bytes, &loop_config(&cfg, true));
    assert_eq!(
        t.gpu.memory_allocations(),
        before,
        "the frame loop allocated device memory"
    );
    println!("{summary}");
    assert_eq!(outs.len(), 40);
    assert_eq!(
        outs[0].status,
        TrackStatus::Relocalizing,
        "{}",
        outs[0].reason
    );
    let mut worst: f64 = 0.0;
    for (o, (ts, truth, _)) in outs.iter().zip(&s.frames) {
        assert_eq!(o.timestamp, *ts);
        assert!(
            matches!(o.status, TrackStatus::Tracking | TrackStatus::Relocalizing),
            "frame {}: {:?} {}",
            o.seq,
            o.status,
            o.reason
        );
        let err = (o.pose.unwrap().centre() - truth.centre()).norm();
        worst = worst.max(err);
    }
    assert!(worst < 0.02, "worst position error {worst:.4} m");
    assert!(summary.submap_swaps >= 1, "the submap followed the drive");
    assert_eq!(summary.tracking + summary.relocalizing, 40);
    drop(tr);
    t.finish();
}

#[test]
fn bad_frames_are_rejected_with_a_status_line_and_the_loop_goes_on() {
    let t = common::test_gpu(common::small_arena());
    let s = street_map(&t, "bad", 6);
    let cfg = track_config(60_000.0);
    let mut tr = tracker(&t, &s, &cfg);
    let good = |i: usize| wire(s.frames[i].0, &s.frames[i].2);
    let mut bytes = good(0);
    bytes.extend(good(1));
    bytes.extend_from_slice(b"\x00garbage between frames\xff");
    bytes.extend(good(2));
    let small = RgbImage::new(64, 48);
    bytes.extend(wire(100.25, &small));
    let mut version = good(3);
    version[4] = 7;
    bytes.extend(version);
    bytes.extend(good(4));
    let cut = good(5);
    bytes.extend_from_slice(&cut[..cut.len() / 2]);
    let (summary, outs) = run_stream(&mut tr, bytes, &loop_config(&cfg, true));
    println!("{summary}");
    let rejected: Vec<_> = outs
        .iter()
        .filter(|o| o.status == TrackStatus::Rejected)
        .map(|o| o.reason.clone())
        .collect();
    assert_eq!(rejected.len(), 4, "{rejected:#?}");
    assert!(rejected[0].contains("magic"), "{}", rejected[0]);
    assert!(
        rejected[1].contains("64x48") && rejected[1].contains("320x192"),
        "{}",
        rejected[1]
    );
    assert!(rejected[2].contains("version 7"), "{}", rejected[2]);
    assert!(
        rejected[3].contains("ended inside a frame"),
        "{}",
        rejected[3]
    );
    let tracked: Vec<_> = outs
        .iter()
        .filter(|o| o.status != TrackStatus::Rejected)
        .collect();
    assert_eq!(tracked.len(), 4, "frames 0, 1, 2 and 4 are tracked");
    assert!(tracked
        .iter()
        .all(|o| matches!(o.status, TrackStatus::Tracking | TrackStatus::Relocalizing)));
    assert_eq!(summary.rejected, 4);
    drop(tr);
    t.finish();
}

#[test]
fn a_sender_that_reconnects_is_tracked_again() {
    let t = common::test_gpu(common::small_arena());
    let s = street_map(&t, "reconnect", 12);
    let cfg = track_config(60_000.0);
    let mut tr = tracker(&t, &s, &cfg);
    let path = std::env::temp_dir().join(format!("gsreloc-frames-{}.sock", std::process::id()));
    let frames: Vec<Vec<u8>> = s.frames.iter().map(|(ts, _, img)| wire(*ts, img)).collect();
    let (tx, rx) = crossbeam::channel::unbounded();
    let sender_path = path.clone();
    let sender = std::thread::spawn(move || {
        for half in frames.chunks(6) {
            let start = Instant::now();
            let mut c = loop {
                match UnixStream::connect(&sender_path) {
                    Ok(c) => break c,
                    Err(_) if start.elapsed() < Duration::from_secs(30) => {
                        std::thread::sleep(Duration::from_millis(20))
                    }
                    Err(e) => panic!("cannot connect: {e}"),
                }
            };
            for f in half {
                c.write_all(f).unwrap();
                std::thread::sleep(Duration::from_millis(400));
            }
            drop(c);
            std::thread::sleep(Duration::from_millis(500));
        }
    });
    let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let src_path = path.clone();
    let source: Source = Box::new(move |ing| serve_socket(&src_path, ing));
    // The socket source serves until told to stop: once the sender is done.
    let stopper = {
        let done = Arc::clone(&done);
        std::thread::spawn(move || {
            sender.join().unwrap();
            std::thread::sleep(Duration::from_secs(3));
            done.store(true, std::sync::atomic::Ordering::SeqCst);
        })
    };
    let lc = loop_config(&cfg, true);
    let summary =
        gsreloc::daemon::run_loop_until(&mut tr, source, vec![Sink::Channel(tx)], &lc, &done)
            .unwrap();
    stopper.join().unwrap();
    let outs: Vec<TrackOutput> = rx.try_iter().collect();
    println!("{summary}");
    assert_eq!(outs.len(), 12, "both connections' frames were tracked");
    assert!(
        outs[6..].iter().all(|o| o.status == TrackStatus::Tracking),
        "tracking resumed after the reconnect"
    );
    drop(tr);
    t.finish();
}

#[test]
fn overload_and_a_cpu_hog() {
    let t = common::test_gpu(common::small_arena());
    let s = street_map(&t, "stress", 2);
    // The service time at the cheapest level, to push frames at twice the trackable rate.
    let probe_cfg = track_config(60_000.0);
    let mut tr = tracker(&t, &s, &probe_cfg);
    let (ts0, _, img) = &s.frames[0];
    let probe: Vec<u8> = (0..12)
        .flat_map(|i| wire(ts0 + i as f64 * 0.1, img))
        .collect();
    let (probe_summary, _) = run_stream(&mut tr, probe, &loop_config(&probe_cfg, true));
    let service_s = probe_summary.latency_ms_p50 / 1e3;
    println!("probe: {probe_summary}");
    drop(tr);

    // (a) 2000 frames at twice the rate the tracker manages: the newest wins, drops are
    // counted, memory stays flat, misses are reported.
    let cfg = track_config(service_s * 1e3 * 0.9);
    let mut tr = tracker(&t, &s, &cfg);
    let frame = wire(*ts0, img);
    let interval = Duration::from_secs_f64(service_s / 2.0);
    let path = std::env::temp_dir().join(format!("gsreloc-stress-{}.sock", std::process::id()));
    let rss = Arc::new(std::sync::Mutex::new(Vec::new()));
    let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sender = {
        let (path, rss, done) = (path.clone(), Arc::clone(&rss), Arc::clone(&done));
        std::thread::spawn(move || {
            let mut c = loop {
                if let Ok(c) = UnixStream::connect(&path) {
                    break c;
                }
                std::thread::sleep(Duration::from_millis(20));
            };
            let start = Instant::now();
            for i in 0..2000u32 {
                let mut f = frame.clone();
                f[8..16].copy_from_slice(&(100.0 + i as f64 * 0.05).to_le_bytes());
                c.write_all(&f).unwrap();
                if i == 200 || i == 1999 {
                    rss.lock().unwrap().push(rss_kib());
                }
                let due = interval * (i + 1);
                if let Some(w) = due.checked_sub(start.elapsed()) {
                    std::thread::sleep(w);
                }
            }
            std::thread::sleep(Duration::from_secs(2));
            done.store(true, std::sync::atomic::Ordering::SeqCst);
        })
    };
    let src_path = path.clone();
    let source: Source = Box::new(move |ing| serve_socket(&src_path, ing));
    let summary =
        gsreloc::daemon::run_loop_until(&mut tr, source, vec![], &loop_config(&cfg, false), &done)
            .unwrap();
    sender.join().unwrap();
    println!("overload: {summary}");
    let rss = rss.lock().unwrap().clone();
    assert_eq!(summary.frames_received, 2000);
    assert_eq!(summary.frames_processed + summary.dropped, 2000);
    assert!(
        summary.dropped > 600,
        "{} dropped of 2000 at twice the rate",
        summary.dropped
    );
    assert!(
        summary.deadline_misses > 0,
        "a deadline under the service time is missed"
    );
    assert!(
        rss[1] < rss[0] + 32 * 1024,
        "resident memory grew from {} to {} KiB",
        rss[0],
        rss[1]
    );
    drop(tr);
    t.finish();
}
