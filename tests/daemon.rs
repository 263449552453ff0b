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

/// The tests measure time (overload, the CPU hog): they run one at a time.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

const SKY: [f32; 3] = [0.55, 0.65, 0.85];
const SPEED: f64 = 5.0;
const RATE_HZ: f64 = 10.0;

fn camera() -> PinholeCamera {
    camera_of(320, 192)
}

fn camera_of(width: u32, height: u32) -> PinholeCamera {
    PinholeCamera {
        width,
        height,
        fx: width as f64 * 0.625,
        fy: width as f64 * 0.625,
        cx: width as f64 / 2.0,
        cy: height as f64 / 2.0,
    }
}

/// Two textured walls 8 m apart and the road between them, along +x from -10 m, in
/// `columns` slices of 15 cm.
fn street(columns: usize) -> Vec<Gaussian> {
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
    for i in 0..columns {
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
    cam: PinholeCamera,
    set: Arc<TileSet>,
    frames: Vec<(f64, CameraToWorld, RgbImage)>,
    gaussians: usize,
}

/// The map on disk and `n` frames rendered from it at 10 Hz.
fn street_map(t: &common::TestGpu, name: &str, n: usize) -> Street {
    street_map_of(t, name, n, 600, camera())
}

fn street_map_of(
    t: &common::TestGpu,
    name: &str,
    n: usize,
    columns: usize,
    cam: PinholeCamera,
) -> Street {
    let gaussians = street(columns);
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
        cam,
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
    let reloc = Relocalizer::new(&t.gpu, s.cam, reloc_cfg, f).unwrap();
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
    let _serial = serial();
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
    let _serial = serial();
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
    let _serial = serial();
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

fn levels(cfg: &mut TrackConfig, levels: &[(u32, u32)]) {
    cfg.budget.levels = levels
        .iter()
        .map(|&(downsample, iterations)| RefineLevel {
            downsample,
            iterations,
        })
        .collect();
}

fn drive_bytes(s: &Street, n: usize) -> Vec<u8> {
    s.frames
        .iter()
        .take(n)
        .flat_map(|(ts, _, img)| wire(*ts, img))
        .collect()
}

/// (a) Frames pushed at twice the rate the tracker manages, 2000 of them: the newest wins,
/// drops are counted, memory stays flat, misses are reported, nothing crashes.
#[test]
fn overload_keeps_the_newest_frame_and_memory_flat() {
    let _serial = serial();
    let t = common::test_gpu(common::small_arena());
    let s = street_map_of(&t, "overload", 1, 200, camera_of(160, 96));
    let mut cfg = track_config(60_000.0);
    levels(&mut cfg, &[(1, 1)]);
    let (ts0, _, img) = &s.frames[0];
    let probe: Vec<u8> = (0..10)
        .flat_map(|i| wire(ts0 + i as f64 * 0.1, img))
        .collect();
    let mut tr = tracker(&t, &s, &cfg);
    let (probe_summary, _) = run_stream(&mut tr, probe, &loop_config(&cfg, true));
    let service_s = probe_summary.latency_ms_p50 / 1e3;
    println!("probe: {probe_summary}");
    cfg.deadline_ms = service_s * 1e3 * 0.9;
    let frame = wire(*ts0, img);
    let interval = Duration::from_secs_f64(service_s / 2.0);
    let path = std::env::temp_dir().join(format!("gsreloc-overload-{}.sock", std::process::id()));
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
            let mut f = frame;
            for i in 0..2000u32 {
                f[8..16].copy_from_slice(&(100.0 + i as f64 * 0.05).to_le_bytes());
                c.write_all(&f).unwrap();
                if i == 200 || i == 1999 {
                    rss.lock().unwrap().push(rss_kib());
                }
                if let Some(w) = (interval * (i + 1)).checked_sub(start.elapsed()) {
                    std::thread::sleep(w);
                }
            }
            std::thread::sleep(Duration::from_secs(1));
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
    println!(
        "resident memory at frame 200: {} KiB, at frame 2000: {} KiB",
        rss[0], rss[1]
    );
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

/// Busy threads, one per core, until the flag drops.
fn cpu_hog(stop: &Arc<std::sync::atomic::AtomicBool>) -> Vec<std::thread::JoinHandle<()>> {
    let n = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2);
    (0..n)
        .map(|_| {
            let stop = Arc::clone(stop);
            std::thread::spawn(move || {
                let mut x = 1u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    for _ in 0..10_000 {
                        x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                    }
                    std::hint::black_box(x);
                }
            })
        })
        .collect()
}

/// (b) A CPU hog beside the tracker: at its best level the frames miss a deadline that the
/// cheapest level makes; the budget controller degrades and keeps misses under 5%.
#[test]
fn the_budget_controller_degrades_under_a_cpu_hog() {
    let _serial = serial();
    let t = common::test_gpu(common::small_arena());
    let s = street_map_of(&t, "hog", 100, 600, camera());
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let hogs = cpu_hog(&stop);
    let run = |lv: &[(u32, u32)], deadline_ms: f64, n: usize| {
        let mut cfg = track_config(deadline_ms);
        levels(&mut cfg, lv);
        let mut tr = tracker(&t, &s, &cfg);
        run_stream(&mut tr, drive_bytes(&s, n), &loop_config(&cfg, true))
    };
    let (best, _) = run(&[(1, 4)], 60_000.0, 20);
    let (cheap, _) = run(&[(2, 1)], 60_000.0, 20);
    println!("under the hog: best level {best}\ncheapest level {cheap}");
    let deadline_ms = 1.25 * cheap.latency_ms_p95;
    let (fixed, _) = run(&[(1, 4)], deadline_ms, 40);
    let (controlled, outs) = run(&[(1, 4), (1, 2), (2, 2), (2, 1)], deadline_ms, 100);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    hogs.into_iter().for_each(|h| h.join().unwrap());
    println!("deadline {deadline_ms:.0} ms\nbest level only: {fixed}\ncontrolled: {controlled}");
    let rate = |m: &Summary| m.deadline_misses as f64 / m.frames_processed as f64;
    assert!(
        rate(&fixed) > 0.25,
        "the best level alone should miss this deadline (miss rate {:.2})",
        rate(&fixed)
    );
    assert!(
        rate(&controlled) < 0.05,
        "the controller let {:.1}% of frames miss",
        100.0 * rate(&controlled)
    );
    assert!(outs.iter().any(|o| o.level > 0), "it degraded");
    assert_eq!(controlled.lost, 0);
    t.finish();
}
