//! The tracking daemon's frame loop on lavapipe, with the real tracker (GPU renders, SIFT,
//! PnP) on a small street of Gaussians whose frames are rendered from the map itself, so
//! that the truth is exact and a frame tracks in tens of milliseconds. Covers tracking,
//! overload (drops, flat memory, misses), bad frames in the stream, a sender that
//! reconnects, and no device allocation inside the loop.
#![cfg(feature = "opencv")]

mod common;

use std::io::{Cursor, Read, Write};
use std::os::unix::net::UnixStream;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gsreloc::daemon::budget::Level;
use gsreloc::daemon::config::{PriorConfig, SearchBox, TrackConfig};
use gsreloc::daemon::keyframes::KeyframeWorker;
use gsreloc::daemon::method::Method;
use gsreloc::daemon::metrics::Summary;
use gsreloc::daemon::motion::Platform;
use gsreloc::daemon::protocol::{encode_frame, encode_header, FrameReader, Header, PixelFormat};
use gsreloc::daemon::sink::Sink;
use gsreloc::daemon::source::{read_stream, serve_socket, SENDER_STALL};
use gsreloc::daemon::tracker::{rig_of, Tracker};
use gsreloc::daemon::unix::SocketAccess;
use gsreloc::daemon::{run_loop, LoopConfig, Source, TrackOutput, TrackStatus};
use gsreloc::data::image::RgbImage;
use gsreloc::features::{extractor, FeatureKind};
use gsreloc::geom::PinholeCamera;
use gsreloc::loc::refine::RefineConfig;
use gsreloc::loc::relocalize::{RelocConfig, Relocalizer, SearchConfig};
use gsreloc::map::TileSet;
use gsreloc::scratch::ScratchDir;

/// The tests measure time (overload, the CPU hog): they run one at a time.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

const RATE_HZ: f64 = 10.0;
use gsreloc::daemon::street::{self, camera as camera_of, SKY};

fn camera() -> PinholeCamera {
    camera_of(320, 192)
}

struct Street {
    dir: std::path::PathBuf,
    cam: PinholeCamera,
    set: Arc<TileSet>,
    frames: Vec<street::StreetFrame>,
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
    let dir = std::env::temp_dir().join(format!("gsreloc-daemon-{name}-{}", std::process::id()));
    let (set, gaussians) = street::write_map(&dir, columns, cam).unwrap();
    Street {
        dir,
        cam,
        set: Arc::new(set),
        frames: street::render_drive(&t.gpu, &gaussians, cam, n, RATE_HZ).unwrap(),
        gaussians: gaussians.len(),
    }
}

impl Drop for Street {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.dir).ok();
    }
}

/// A tracker's configuration file and the method it runs (the test street's, not a town's).
#[derive(Clone)]
struct Setup {
    file: TrackConfig,
    method: Method,
}

fn track_config(deadline_ms: f64) -> Setup {
    let file = TrackConfig {
        deadline_ms,
        features: "sift".into(),
        // The first frame's prior is its true pose, so its search is one render.
        prior: PriorConfig::EXACT,
        metrics_every_s: 0.0,
        ..TrackConfig::default()
    };
    let method = Method {
        recover_search: SearchBox {
            range_m: 0.0,
            step_m: 1.0,
            yaw_range_deg: 0.0,
            step_yaw_deg: 5.0,
        },
        submap_radius: 60.0,
        reselect_distance: 8.0,
        ..Method::of(Platform::Car)
    };
    Setup { file, method }
}

fn tracker(t: &common::TestGpu, s: &Street, cfg: &Setup) -> Tracker {
    tracker_with(t, s, cfg, None)
}

/// The tracker, with its keyframes made alongside the live path or not (None: as the
/// device decides, [`KeyframeWorker::alongside`]).
fn tracker_with(t: &common::TestGpu, s: &Street, cfg: &Setup, alongside: Option<bool>) -> Tracker {
    let reloc_cfg = RelocConfig {
        search: SearchConfig {
            batch: 1,
            early_ncc: -1.0,
            downsample: 4,
            ..SearchConfig::default()
        },
        // The tracker's inlier threshold for the relocalizer's refinement too.
        refine: RefineConfig {
            min_inliers: cfg.method.min_inliers,
            ..RefineConfig::default()
        },
        submap_radius: cfg.method.submap_radius,
        max_gaussians: s.gaussians,
        refine_downsample: 1,
        background: SKY,
        double_buffered: true,
        ..RelocConfig::default()
    };
    let f = extractor(FeatureKind::Sift, 1000, None).unwrap();
    let reloc = Relocalizer::new(&t.gpu, s.cam, reloc_cfg, f).unwrap();
    let sift = Box::new(|| extractor(FeatureKind::Sift, 1000, None));
    let mut worker = KeyframeWorker::beside(&t.gpu, &reloc, sift).unwrap();
    if let Some(a) = alongside {
        worker = worker.with_alongside(a);
    }
    let (file, method) = (cfg.file.clone(), cfg.method.clone());
    let rig = rig_of(&s.set, &file, None);
    let prior = s.frames[0].1;
    Tracker::new(reloc, Arc::clone(&s.set), file, method, rig, prior, worker)
}

fn loop_config(cfg: &Setup, every_frame: bool) -> LoopConfig {
    LoopConfig {
        metrics_every: None,
        ..LoopConfig::new(&cfg.file, &cfg.method, every_frame)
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

/// The output's JSON line carries its pose's covariance: 36 numbers, row-major, symmetric and
/// positive definite, the position's block (world axes, m^2) first and the rotation's
/// (rad^2) second, each as the filter's spread says.
fn covariance_is_published(o: &TrackOutput) {
    let line: serde_json::Value =
        serde_json::from_str(&gsreloc::daemon::sink::json_line(o)).unwrap();
    let values: Vec<f64> = line["covariance"]
        .as_array()
        .unwrap_or_else(|| panic!("frame {}: no covariance in {line}", o.seq))
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(values.len(), 36);
    let c = nalgebra::Matrix6::from_row_slice(&values);
    // Row-major, to the last bits that JSON's shortest decimals keep.
    let published = o.covariance.unwrap();
    assert!(
        (c - published).norm() <= 1e-12 * published.norm(),
        "{c} against {published}"
    );
    assert!((c - c.transpose()).norm() <= 1e-12 * c.norm(), "{c}");
    assert!(
        c.cholesky().is_some(),
        "frame {}: not positive definite: {c}",
        o.seq
    );
    // At most centimetres of position, a fraction of a degree of rotation: in that order.
    let (position, rotation) = (c[(0, 0)].sqrt(), c[(3, 3)].sqrt().to_degrees());
    assert!(position > 0.0 && position < 0.5, "{position} m");
    assert!(rotation < 5.0, "{rotation} degrees");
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
    let (mut worst, mut squares): (f64, f64) = (0.0, 0.0);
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
        squares += err * err;
        covariance_is_published(o);
    }
    // Millimetres on the whole, and centimetres at worst: the error grows with a frame's
    // distance from its keyframe (five frames to one here, 170-200 inliers at the farthest),
    // where the debug build ends 1.6 cm off and the release build, whose float sums differ,
    // 2.2 cm (RMS 6.8 and 8.1 mm).
    let rms = (squares / outs.len() as f64).sqrt();
    assert!(rms < 0.01, "position RMS {rms:.4} m");
    assert!(worst < 0.03, "worst position error {worst:.4} m");
    assert!(
        summary.counts.submap_swaps >= 1,
        "the submap followed the drive"
    );
    assert_eq!(summary.counts.tracking + summary.counts.relocalizing, 40);
    drop(tr);
    t.finish();
}

#[test]
fn keyframes_made_alongside_the_live_path_give_the_track_of_those_waited_for() {
    // Every frame of a replay waits for the keyframe asked for after the frame before, so
    // the keyframe worker's two ways (the live path going on while it renders, on a GPU;
    // waiting between frames, on lavapipe) must give the same poses, to the bit.
    let _serial = serial();
    let t = common::test_gpu(common::small_arena());
    let s = street_map(&t, "alongside", 24);
    let cfg = track_config(60_000.0);
    let bytes = drive_bytes(&s, 24);
    let mut runs = Vec::new();
    for alongside in [true, false] {
        let mut tr = tracker_with(&t, &s, &cfg, Some(alongside));
        let (summary, outs) = run_stream(&mut tr, bytes.clone(), &loop_config(&cfg, true));
        assert_eq!(outs.len(), 24);
        // The first frame's keyframe is made on the live path (the relocalization's could
        // not be made before it), every other by the worker.
        let live: u32 = outs.iter().map(|o| o.renders).sum();
        assert!(
            live <= 1,
            "alongside {alongside}: {live} renders on the live path"
        );
        assert!(
            summary.counts.keyframes >= 3,
            "alongside {alongside}: {} keyframes from the worker",
            summary.counts.keyframes
        );
        runs.push(outs);
        drop(tr);
    }
    for (a, b) in runs[0].iter().zip(&runs[1]) {
        assert_eq!(a.status, b.status, "frame {}", a.seq);
        assert_eq!(a.pose, b.pose, "frame {}", a.seq);
        assert_eq!(a.keyframe, b.keyframe, "frame {}", a.seq);
    }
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
    assert_eq!(summary.counts.rejected, 4);
    drop(tr);
    t.finish();
}

/// Three senders in turn: one that disconnects cleanly, one that stalls half way into a
/// frame header (dropped after [`SENDER_STALL`], its frame rejected), and one after it. Each
/// one's frames are tracked, the track kept across them.
#[test]
fn a_sender_that_reconnects_or_stalls_is_dropped_and_the_next_is_tracked() {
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
        for (k, part) in frames.chunks(4).enumerate() {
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
            for f in part {
                c.write_all(f).unwrap();
                std::thread::sleep(Duration::from_millis(400));
            }
            if k == 1 {
                // Half a header, then nothing, the connection held open past the stall.
                c.write_all(&part[0][..10]).unwrap();
                std::thread::sleep(SENDER_STALL + Duration::from_secs(2));
            }
            drop(c);
            std::thread::sleep(Duration::from_millis(500));
        }
    });
    let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let src_path = path.clone();
    let source: Source =
        Box::new(move |ing| serve_socket(&src_path, &SocketAccess::default(), ing));
    // The socket source serves until told to stop: once the sender is done and every frame
    // it sent has come out, or a minute after it is done (a loaded machine tracks slowly,
    // and a fixed wait stopped the loop with frames still queued).
    let stopper = {
        let done = Arc::clone(&done);
        std::thread::spawn(move || {
            sender.join().unwrap();
            let until = Instant::now() + Duration::from_secs(60);
            let mut outs = Vec::new();
            while outs.len() < 13 && Instant::now() < until {
                if let Ok(o) = rx.recv_timeout(Duration::from_millis(200)) {
                    outs.push(o);
                }
            }
            done.store(true, std::sync::atomic::Ordering::SeqCst);
            // And whatever else comes out before the loop drops its sink.
            outs.extend(rx.iter());
            outs
        })
    };
    let lc = loop_config(&cfg, true);
    let summary =
        gsreloc::daemon::run_loop_until(&mut tr, source, vec![Sink::Channel(tx)], &lc, &done)
            .unwrap();
    let outs: Vec<TrackOutput> = stopper.join().unwrap();
    println!("{summary}");
    let rejected: Vec<&TrackOutput> = outs
        .iter()
        .filter(|o| o.status == TrackStatus::Rejected)
        .collect();
    assert_eq!(rejected.len(), 1, "the stalled frame alone is rejected");
    assert!(
        rejected[0].reason.contains("no byte from the sender"),
        "{}",
        rejected[0].reason
    );
    let posed: Vec<&TrackOutput> = outs
        .iter()
        .filter(|o| o.status != TrackStatus::Rejected)
        .collect();
    assert_eq!(posed.len(), 12, "every sender's frames were tracked");
    assert!(
        posed[4..].iter().all(|o| o.status == TrackStatus::Tracking),
        "tracking went on across the reconnect and the stall"
    );
    drop(tr);
    t.finish();
}

/// A voxel of the map's file garbled under a running tracker (written in place, as nothing
/// of ours does): the submap gathers that read it fail their CRC and are counted, the
/// tracker stays on the submap it has, and every frame is still tracked.
#[test]
fn a_voxel_whose_crc_fails_under_the_tracker_leaves_it_on_its_submap() {
    let _serial = serial();
    let t = common::test_gpu(common::small_arena());
    let s = street_map(&t, "crc", 10);
    let mut cfg = track_config(60_000.0);
    // Ask for a new submap after every metre (two frames), so that gathers come while the
    // file is garbled.
    cfg.method.reselect_distance = 1.0;
    let mut tr = tracker(&t, &s, &cfg);
    let gaussians = s.set.dir.join(&s.set.manifest.gaussian_file.name);
    let (head, tail) = (drive_bytes(&s, 2), s.frames[2..].to_vec());
    let (tx, rx) = crossbeam::channel::unbounded();
    let source: Source = Box::new(move |ing| {
        read_stream(&mut FrameReader::new(Cursor::new(head)), ing);
        // One byte of each 4 KiB flipped, in place, so every voxel near the drive is hit.
        let mut bytes = std::fs::read(&gaussians).unwrap();
        for b in bytes.iter_mut().skip(100).step_by(4096) {
            *b ^= 0x5a;
        }
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .open(&gaussians)
            .unwrap();
        f.write_all(&bytes).unwrap();
        f.sync_all().unwrap();
        let rest: Vec<u8> = tail
            .iter()
            .flat_map(|(ts, _, img)| wire(*ts, img))
            .collect();
        read_stream(&mut FrameReader::new(Cursor::new(rest)), ing);
        Ok(())
    });
    let summary = run_loop(
        &mut tr,
        source,
        vec![Sink::Channel(tx)],
        &loop_config(&cfg, true),
    )
    .unwrap();
    let outs: Vec<TrackOutput> = rx.try_iter().collect();
    println!("{summary}");
    assert!(
        summary.counts.submap_failures >= 1,
        "no gather failed: {summary}"
    );
    assert_eq!(outs.len(), 10);
    assert!(
        outs[1..].iter().all(|o| o.status == TrackStatus::Tracking),
        "{:?}",
        outs.iter()
            .map(|o| (o.status, &o.reason))
            .collect::<Vec<_>>()
    );
    drop(tr);
    t.finish();
}

fn levels(cfg: &mut Setup, levels: &[u32]) {
    cfg.method.budget.levels = levels
        .iter()
        .map(|&downsample| Level { downsample })
        .collect();
}

fn drive_bytes(s: &Street, n: usize) -> Vec<u8> {
    s.frames
        .iter()
        .take(n)
        .flat_map(|(ts, _, img)| wire(*ts, img))
        .collect()
}

/// (a) Frames pushed at three times the rate the tracker manages: the newest wins,
/// drops are counted, memory stays flat, misses are reported, nothing crashes.
#[test]
fn overload_keeps_the_newest_frame_and_memory_flat() {
    let _serial = serial();
    let t = common::test_gpu(common::small_arena());
    let s = street_map_of(&t, "overload", 1, 200, camera_of(160, 96));
    let mut cfg = track_config(60_000.0);
    levels(&mut cfg, &[1]);
    let (ts0, _, img) = &s.frames[0];
    // The tracker's service time is the probe's wall time per frame. Its latency is not:
    // a frame of a stream pushed whole waits in the slot behind the one being tracked, so
    // the median latency ran at 1.5 times the service time, the stream came at 1.3-1.5
    // times the real rate, not twice, and too few frames were dropped (409 and 521 of 2000
    // in two CI runs).
    let n_probe = 40;
    let probe: Vec<u8> = (0..n_probe)
        .flat_map(|i| wire(ts0 + i as f64 * 0.1, img))
        .collect();
    let mut tr = tracker(&t, &s, &cfg);
    let started = std::time::Instant::now();
    let (probe_summary, outs) = run_stream(&mut tr, probe, &loop_config(&cfg, true));
    // Less the first frame's search, which the stream's frames (tracked) do not pay: with
    // it the service time came out long, the stream slower than twice the tracker's rate,
    // and 206 of 800 were dropped.
    let search_s = outs.first().map_or(0.0, |o| o.live_s);
    let service_s = (started.elapsed().as_secs_f64() - search_s) / (n_probe - 1) as f64;
    println!("probe: {probe_summary}; {:.1} ms a frame", service_s * 1e3);
    cfg.file.deadline_ms = service_s * 1e3 * 0.9;
    let frame = wire(*ts0, img);
    // The stream runs at three times the probe's service rate: the probe's frames include
    // its first ones' warm-up, so at twice it the stream came at 1.4-1.6 times the tracker's
    // real rate in one CI run (live path p50 17.6 ms against a probe of 26 ms a frame) and
    // too few frames were dropped (235 of 800). Its length is FRAMES / 3 service times: 800
    // frames keep it short on a slow lavapipe and still measure memory over 600 frames
    // after the first 200.
    const FRAMES: u32 = 800;
    let interval = Duration::from_secs_f64(service_s / 3.0);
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
            for i in 0..FRAMES {
                f[8..16].copy_from_slice(&(100.0 + i as f64 * 0.05).to_le_bytes());
                c.write_all(&f).unwrap();
                if i == 200 || i == FRAMES - 1 {
                    rss.lock()
                        .unwrap()
                        .push(gsreloc::daemon::metrics::resident_kib());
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
    let source: Source =
        Box::new(move |ing| serve_socket(&src_path, &SocketAccess::default(), ing));
    let summary =
        gsreloc::daemon::run_loop_until(&mut tr, source, vec![], &loop_config(&cfg, false), &done)
            .unwrap();
    sender.join().unwrap();
    println!("overload: {summary}");
    let rss = rss.lock().unwrap().clone();
    println!(
        "resident memory at frame 200: {} KiB, at frame {FRAMES}: {} KiB",
        rss[0], rss[1]
    );
    assert_eq!(summary.counts.frames_received, FRAMES as u64);
    assert_eq!(
        summary.frames_processed + summary.counts.dropped,
        FRAMES as u64
    );
    // At three times the rate about two thirds are dropped; 30% is the floor.
    assert!(
        summary.counts.dropped > (FRAMES as u64 * 3) / 10,
        "{} dropped of {FRAMES} at three times the rate",
        summary.counts.dropped
    );
    assert!(
        summary.counts.deadline_misses > 0,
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

/// (b) A CPU hog beside the tracker: at its best level the live path misses a deadline that
/// the cheapest level makes; the budget controller degrades and cuts the misses threefold.
#[test]
fn the_budget_controller_degrades_under_a_cpu_hog() {
    let _serial = serial();
    let t = common::test_gpu(common::small_arena());
    let s = street_map_of(&t, "hog", 100, 600, camera());
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let hogs = cpu_hog(&stop);
    let run = |lv: &[u32], deadline_ms: f64, n: usize| {
        let mut cfg = track_config(deadline_ms);
        levels(&mut cfg, lv);
        let mut tr = tracker(&t, &s, &cfg);
        run_stream(&mut tr, drive_bytes(&s, n), &loop_config(&cfg, true))
    };
    let (best, _) = run(&[1], 60_000.0, 20);
    let (cheap, _) = run(&[2], 60_000.0, 20);
    println!("under the hog: best level {best}\ncheapest level {cheap}");
    // The controller governs the live path (`live_ms`): a frame's wait behind keyframe work
    // between frames is not the budget level's to cut. So the deadline sits half way between
    // the two levels' live-path medians (each from 20 frames, under the hog): the best level
    // alone misses most frames, the cheapest few. Medians, because a 20-frame p95 is the
    // second-worst frame, next to the first frame's search, and put the deadline anywhere
    // from 140 to 280 ms between runs.
    let deadline_ms = 0.5 * (cheap.live_ms_p50 + best.live_ms_p50);
    let (fixed, fixed_outs) = run(&[1], deadline_ms, 40);
    let (controlled, outs) = run(&[1, 2], deadline_ms, 100);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    hogs.into_iter().for_each(|h| h.join().unwrap());
    println!("deadline {deadline_ms:.0} ms\nbest level only: {fixed}\ncontrolled: {controlled}");
    let rate = |outs: &[TrackOutput]| {
        let late = outs.iter().filter(|o| o.live_s * 1e3 > deadline_ms).count();
        late as f64 / outs.len().max(1) as f64
    };
    assert!(
        rate(&fixed_outs) > 0.25,
        "the best level alone should miss this deadline on its live path (miss rate {:.2})",
        rate(&fixed_outs)
    );
    let late: Vec<(u64, usize, u32)> = outs
        .iter()
        .filter(|o| o.live_s * 1e3 > deadline_ms)
        .map(|o| (o.seq, o.level, (o.live_s * 1e3) as u32))
        .collect();
    println!("late live paths (seq, level, ms): {late:?}");
    // Under the hog the cheapest level's own live-path tail moves a lot between runs on 2
    // shared cores, so the controller is held to cutting the misses at least threefold, not
    // to a fixed share that measured the machine.
    let (f, c) = (rate(&fixed_outs), rate(&outs));
    assert!(
        c < f / 3.0,
        "the controller let {:.1}% of live paths miss, against {:.1}% at the best level",
        100.0 * c,
        100.0 * f
    );
    assert!(outs.iter().any(|o| o.level > 0), "it degraded");
    assert_eq!(controlled.counts.lost, 0);
    t.finish();
}

/// `gsreloc track` on stdin: frames in, JSON lines and a TUM file out; SIGTERM finishes the
/// frame, flushes the sinks and exits 0.
#[test]
fn the_track_command_exits_cleanly_on_sigterm() {
    use std::io::BufRead;
    use std::process::{Command, Stdio};
    let _serial = serial();
    let t = common::test_gpu(common::small_arena());
    let s = street_map_of(&t, "cli", 8, 200, camera_of(160, 96));
    let dir = ScratchDir::new("cli").unwrap();
    let cfg_path = dir.join("track.toml");
    // The binary runs a car's method on the street; the file gives the deadline and prior.
    let cfg = track_config(60_000.0);
    std::fs::write(&cfg_path, cfg.file.to_toml()).unwrap();
    let tum_path = dir.join("est.tum");
    let mut child = Command::new(env!("CARGO_BIN_EXE_gsreloc"))
        .arg("track")
        .arg("--map")
        .arg(&s.set.dir)
        .args([
            "--source",
            "stdin",
            "--prior",
            "0,0,0,1.5",
            "--sink",
            "jsonl:-",
        ])
        .arg("--sink")
        .arg(format!("tum:{}", tum_path.display()))
        .arg("--config")
        .arg(&cfg_path)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // A live camera: each frame after the last one's status line (frames that arrive while
    // the tracker is busy would be dropped), and stdin stays open.
    let mut stdin = child.stdin.take().unwrap();
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let mut statuses = Vec::new();
    for (ts, _, img) in &s.frames {
        stdin.write_all(&wire(*ts, img)).unwrap();
        stdin.flush().unwrap();
        let line = lines.next().expect("a status line per frame").unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        statuses.push(v["status"].as_str().unwrap_or("?").to_string());
    }
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "exit {:?}: {stderr}", out.status);
    assert!(stderr.contains("8 processed"), "{stderr}");
    assert_eq!(statuses[0], "relocalizing");
    assert!(
        statuses[1..].iter().all(|s| s == "tracking"),
        "{statuses:?}"
    );
    let est = gsreloc::data::tum::read(&tum_path).unwrap();
    assert_eq!(est.len(), 8, "the TUM sink was flushed");
    drop(stdin);
    std::fs::remove_dir_all(&dir).ok();
    t.finish();
}

/// `gsreloc track` on stdin; after four frames the map is rebaked (at another voxel size)
/// and renamed over its folder, and SIGHUP makes the tracker open it between frames. Every
/// frame after the reload is tracked, to the millimetre as before, on the new map; a second
/// SIGHUP onto a map of another camera is refused and the track goes on.
#[test]
fn sighup_reloads_a_map_rebaked_under_the_tracker_and_keeps_the_track() {
    use std::io::BufRead;
    use std::process::{Command, Stdio};
    let _serial = serial();
    let t = common::test_gpu(common::small_arena());
    let cam = camera_of(160, 96);
    let s = street_map_of(&t, "reload", 12, 200, cam);
    let dir = ScratchDir::new("reload").unwrap();
    let cfg_path = dir.join("track.toml");
    let cfg = track_config(60_000.0);
    std::fs::write(&cfg_path, cfg.file.to_toml()).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_gsreloc"))
        .arg("track")
        .arg("--map")
        .arg(&s.set.dir)
        .args([
            "--source",
            "stdin",
            "--prior",
            "0,0,0,1.5",
            "--sink",
            "jsonl:-",
        ])
        .arg("--config")
        .arg(&cfg_path)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let rebake = |voxel: f64, cam: PinholeCamera| {
        let source = gsreloc::map::tileset::Source {
            camera: Some(cam),
            background: Some(SKY),
            ..Default::default()
        };
        let m = gsreloc::map::tileset::write_tileset(
            &s.set.dir,
            &street::gaussians(200),
            voxel,
            source,
        )
        .unwrap();
        m.voxels
    };
    let hup = |pid: u32| {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(pid as i32, libc::SIGHUP) };
        // The reload runs between frames, before the next frame is read off the slot.
        std::thread::sleep(Duration::from_millis(500));
    };
    let mut outs = Vec::new();
    let mut new_voxels = 0;
    for (i, (ts, _, img)) in s.frames.iter().enumerate() {
        if i == 4 {
            new_voxels = rebake(0.5, cam);
            hup(child.id());
        }
        if i == 8 {
            rebake(1.0, camera_of(320, 192));
            hup(child.id());
        }
        stdin.write_all(&wire(*ts, img)).unwrap();
        stdin.flush().unwrap();
        let line = lines.next().expect("a status line per frame").unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        outs.push(v);
    }
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    drop(stdin);
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "exit {:?}: {stderr}", out.status);
    assert!(
        stderr.contains(&format!("reloaded: {new_voxels} voxels")),
        "{stderr}"
    );
    assert!(stderr.contains("map reloads 1, 1 refused"), "{stderr}");
    assert!(stderr.contains("its camera is 320x192"), "{stderr}");
    let statuses: Vec<&str> = outs.iter().map(|v| v["status"].as_str().unwrap()).collect();
    assert_eq!(statuses[0], "relocalizing");
    assert!(
        statuses[1..].iter().all(|&s| s == "tracking"),
        "{statuses:?}"
    );
    // The poses across both reloads, against the truth: within 3 cm, a little over PnP's
    // own 2 cm on this 160x96 street, where the photometric alignment after it moved the
    // frame after the first reload to 2.1 cm in a debug build.
    for (v, (_, truth, _)) in outs.iter().zip(&s.frames) {
        let p = &v["t"];
        let xyz: Vec<f64> = (0..3).map(|k| p[k].as_f64().unwrap()).collect();
        let c = truth.centre();
        let err = ((xyz[0] - c.x).powi(2) + (xyz[1] - c.y).powi(2) + (xyz[2] - c.z).powi(2)).sqrt();
        assert!(err < 0.03, "frame {}: {err:.3} m off", v["seq"]);
    }
    std::fs::remove_dir_all(&dir).ok();
    t.finish();
}

/// The victim command: a sink path naming a user's file is an error that names it,
/// and the file is left as it was.
#[test]
fn a_sink_path_naming_a_file_leaves_the_file_as_it_was() {
    let dir = ScratchDir::new("victim").unwrap();
    let victim = dir.join("victim.txt");
    std::fs::write(&victim, "precious data\n").unwrap();
    let map = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("maptiles/town");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_gsreloc"))
        .arg("track")
        .arg("--map")
        .arg(&map)
        .args(["--source", "stdin", "--prior", "10,0,0", "--sink"])
        .arg(format!("jsonl:{}", victim.display()))
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "exited 0: {stderr}");
    assert!(
        stderr.contains("victim.txt") && stderr.contains("not a socket"),
        "{stderr}"
    );
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious data\n");
    std::fs::remove_dir_all(&dir).ok();
}

/// A header promising 16384x8192 RGB (384 MiB) between good frames, its whole payload sent:
/// the frame is rejected from its header, resident memory grows by under 10 MB, and the good
/// frames after it are tracked.
#[test]
fn an_oversized_frame_is_rejected_without_buffering_and_the_loop_goes_on() {
    /// The good frames' bytes, then the huge frame's payload made up as it is read (resident
    /// memory noted as it starts and once it is all read), then more good frames.
    struct Stream {
        head: Cursor<Vec<u8>>,
        huge_left: u64,
        tail: Cursor<Vec<u8>>,
        rss: Arc<Mutex<Vec<u64>>>,
    }
    impl Read for Stream {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = self.head.read(buf)?;
            if n > 0 {
                return Ok(n);
            }
            if self.huge_left > 0 {
                if self.rss.lock().unwrap().is_empty() {
                    self.rss
                        .lock()
                        .unwrap()
                        .push(gsreloc::daemon::metrics::resident_kib());
                }
                let n = (buf.len() as u64).min(self.huge_left) as usize;
                buf[..n].fill(0x55);
                self.huge_left -= n as u64;
                if self.huge_left == 0 {
                    self.rss
                        .lock()
                        .unwrap()
                        .push(gsreloc::daemon::metrics::resident_kib());
                }
                return Ok(n);
            }
            self.tail.read(buf)
        }
    }
    let _serial = serial();
    let t = common::test_gpu(common::small_arena());
    let s = street_map(&t, "huge", 6);
    let cfg = track_config(60_000.0);
    let mut tr = tracker(&t, &s, &cfg);
    let (w, h) = (16384u32, 8192u32);
    let mut head = drive_bytes(&s, 3);
    head.extend(encode_header(&Header {
        timestamp: 99.0,
        width: w,
        height: h,
        format: PixelFormat::Rgb8,
        length: w * h * 3,
    }));
    let tail: Vec<u8> = s.frames[3..]
        .iter()
        .flat_map(|(ts, _, img)| wire(*ts, img))
        .collect();
    let rss = Arc::new(Mutex::new(Vec::new()));
    let stream = Stream {
        head: Cursor::new(head),
        huge_left: (w * h * 3) as u64,
        tail: Cursor::new(tail),
        rss: Arc::clone(&rss),
    };
    let (tx, rx) = crossbeam::channel::unbounded();
    let source: Source = Box::new(move |ing| {
        read_stream(&mut FrameReader::new(stream), ing);
        Ok(())
    });
    let summary = run_loop(
        &mut tr,
        source,
        vec![Sink::Channel(tx)],
        &loop_config(&cfg, true),
    )
    .unwrap();
    let outs: Vec<TrackOutput> = rx.try_iter().collect();
    println!("{summary}");
    let rss = rss.lock().unwrap().clone();
    println!(
        "resident memory around the huge frame: {} -> {} KiB",
        rss[0], rss[1]
    );
    assert!(rss[1] < rss[0] + 10 * 1024, "grew {} KiB", rss[1] - rss[0]);
    let rejected: Vec<&TrackOutput> = outs
        .iter()
        .filter(|o| o.status == TrackStatus::Rejected)
        .collect();
    assert_eq!(rejected.len(), 1);
    assert!(
        rejected[0].reason.contains("16384x8192"),
        "{}",
        rejected[0].reason
    );
    let tracked = outs
        .iter()
        .filter(|o| matches!(o.status, TrackStatus::Tracking | TrackStatus::Relocalizing))
        .count();
    assert_eq!(tracked, 6, "the frames on both sides of it were tracked");
    drop(tr);
    t.finish();
}
