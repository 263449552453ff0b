//! The tracking daemon's frame loop. Three threads joined by bounded lock-free queues
//! (crossbeam): ingest (a source: replay, socket or stdin) → track (owns the GPU) → publish
//! (the sinks and the metrics). The latest frame wins: ingest puts each frame into a
//! one-frame slot, and a frame still waiting there is replaced and counted as dropped, so a
//! slow tracker never blocks the source and never works on old frames. One exception: while
//! the tracker relocalizes a frame (seconds on this machine), the frame after it and then
//! one a second are held for it, and it walks through them to the newest frame: the first
//! gives the pose found a velocity, and each later one is a second's prediction away from
//! the one before, not the relocalization's seconds. Frames travel in buffers from a fixed
//! pool that go back to it after tracking, so memory stays flat.

pub mod budget;
pub mod config;
#[cfg(feature = "opencv")]
pub mod keyframes;
pub mod method;
pub mod metrics;
pub mod motion;
pub mod protocol;
pub mod sink;
pub mod source;
pub mod street;
#[cfg(feature = "opencv")]
pub mod tracker;
pub mod unix;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crossbeam::channel::{Receiver, Sender, TrySendError};
use crossbeam::queue::ArrayQueue;
use serde::Serialize;

use crate::data::image::RgbImage;
use crate::geom::CameraToWorld;
use budget::{Budget, BudgetConfig};
use metrics::{Metrics, Summary};
use sink::Sink;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TrackStatus {
    /// Refined from the constant-velocity prediction.
    Tracking,
    /// Found by a search (the first frame, or after the track was lost).
    Relocalizing,
    /// The frame's measurement failed or the filter refused it: the pose given is the
    /// filter's prediction, with its grown covariance, and the track goes on.
    Coasting,
    /// No pose the tracker stands behind (the next frame searches); the pose given, if any,
    /// is the prediction.
    Lost,
    /// The frame itself was bad (malformed, truncated, wrong size).
    Rejected,
}

/// One frame in flight, in a buffer of the pool.
pub struct Frame {
    pub seq: u64,
    pub timestamp: f64,
    pub arrived: Instant,
    pub image: RgbImage,
}

impl Frame {
    fn empty() -> Frame {
        Frame {
            seq: 0,
            timestamp: 0.0,
            arrived: Instant::now(),
            image: RgbImage {
                width: 0,
                height: 0,
                data: Vec::new(),
            },
        }
    }
}

/// What the tracker says about one frame.
#[derive(Debug, Clone)]
pub struct TrackOutput {
    pub seq: u64,
    pub timestamp: f64,
    pub status: TrackStatus,
    pub pose: Option<CameraToWorld>,
    pub inliers: usize,
    pub matches: usize,
    pub ncc: f32,
    pub iterations: u32,
    /// The 1-sigma spread (metres) of the refined position along the camera's x, y and z
    /// that the PnP fit's residuals imply (`refine::position_spread`): its proportions say
    /// which way the frame pinned the camera least; its size leaves out the map's own
    /// errors, which on the demo map are several times larger.
    pub position_spread_m: Option<[f64; 3]>,
    /// The pose's covariance in the motion filter (with the pose, whenever it has one): the
    /// camera's position in world axes (metres) then a rotation about the world's x, y, z
    /// axes (radians), as ROS's `geometry_msgs/PoseWithCovariance` orders it.
    pub covariance: Option<nalgebra::Matrix6<f64>>,
    /// The budget level the frame ran at (0 is the best).
    pub level: usize,
    /// Renders on the frame's own path (0 when it was tracked against a ready keyframe).
    pub renders: u32,
    /// The keyframe it was tracked against, and how far the frame's pose is from it.
    pub keyframe: Option<crate::loc::keyframe::KeyframeUse>,
    /// From the frame's arrival to its output, and of that the tracker's own time (the
    /// live path, without the wait in the slot).
    pub latency_s: f64,
    pub live_s: f64,
    pub deadline_missed: bool,
    pub reason: String,
}

impl TrackOutput {
    /// An output with no quality figures yet (the tracker and the loop fill them in).
    pub fn new(
        seq: u64,
        timestamp: f64,
        status: TrackStatus,
        pose: Option<CameraToWorld>,
        reason: String,
    ) -> TrackOutput {
        TrackOutput {
            seq,
            timestamp,
            status,
            pose,
            inliers: 0,
            matches: 0,
            ncc: f32::NAN,
            iterations: 0,
            position_spread_m: None,
            covariance: None,
            level: 0,
            renders: 0,
            keyframe: None,
            latency_s: 0.0,
            live_s: 0.0,
            deadline_missed: false,
            reason,
        }
    }

    pub fn rejected(seq: u64, timestamp: f64, reason: String) -> TrackOutput {
        TrackOutput::new(seq, timestamp, TrackStatus::Rejected, None, reason)
    }
}

/// The tracking stage: one frame in, one output out. It owns the GPU.
pub trait FrameTracker {
    /// The frame size it accepts.
    fn frame_size(&self) -> (u32, u32);
    fn track(&mut self, frame: &Frame, level: budget::Level, pace: Pace) -> TrackOutput;
    /// Whether the next frame tracked is a relocalization, slow enough that the frames
    /// after it are dropped: then some of them are held back for the tracker.
    fn wants_successor(&self) -> bool {
        false
    }
    /// Work between frames, off the frame's path: a submap that the streamer made ready,
    /// a keyframe that came due.
    fn between_frames(&mut self) -> BetweenFrames {
        BetweenFrames::default()
    }
    /// Opens the map again and moves onto it, keeping the track (SIGHUP); an error leaves
    /// the map in use as it was. Returns what was loaded.
    fn reload(&mut self) -> Result<String, String> {
        Err("this tracker cannot reload its map".into())
    }
}

/// Which frame the tracker is given after this one: where the next keyframe must be
/// rendered to serve it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pace {
    /// The next one the camera took (an every-frame replay).
    EveryFrame,
    /// The walk through the frames held behind a relocalization: the next one held,
    /// [`HOLD_SPAN_S`] on, unless the walk has caught up by then.
    Walk,
    /// The newest one when the tracker is free again: a live camera, whose frames are
    /// dropped while the tracker works on this one and makes its keyframe.
    Newest,
}

/// What the tracker did between two frames.
#[derive(Debug, Clone, Copy, Default)]
pub struct BetweenFrames {
    pub swapped: bool,
    /// A submap was made ready but not swapped in (a voxel's CRC, a truncated file).
    pub submap_failed: bool,
    /// Keyframes the keyframe worker made since the last frame (collected by now), and the
    /// seconds it spent on them.
    pub keyframes: u32,
    pub keyframe_s: f64,
}

/// Set by SIGINT and SIGTERM; every thread of the loop watches it.
static STOP: std::sync::LazyLock<Arc<AtomicBool>> =
    std::sync::LazyLock::new(|| Arc::new(AtomicBool::new(false)));

/// Set by SIGHUP (or [`request_reload`]); the tracking thread takes it between frames.
static RELOAD: std::sync::LazyLock<Arc<AtomicBool>> =
    std::sync::LazyLock::new(|| Arc::new(AtomicBool::new(false)));

/// SIGINT and SIGTERM finish the current frame, flush the sinks and end the loop; SIGHUP
/// reopens the map between two frames (signal-hook's flag: the handler only stores to the
/// atomic).
pub fn install_signal_handlers() -> std::io::Result<()> {
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, STOP.clone())?;
    }
    signal_hook::flag::register(signal_hook::consts::SIGHUP, RELOAD.clone())?;
    Ok(())
}

/// Asks the running loop to reopen its map between frames, as SIGHUP does.
pub fn request_reload() {
    RELOAD.store(true, Ordering::SeqCst);
}

pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// What ingest shares with the loop.
pub struct Ingest {
    slot: ArrayQueue<Frame>,
    /// The frame after a relocalized one and then one each [`HOLD_SPAN_S`], held for the
    /// tracker while `holding` asks (`hold_from`: the next one's earliest time, f64 bits).
    held: ArrayQueue<Frame>,
    holding: AtomicBool,
    hold_from: AtomicU64,
    pool: ArrayQueue<Frame>,
    outputs: Sender<Message>,
    received: AtomicU64,
    dropped: AtomicU64,
    accepted: AtomicU64,
    finished: AtomicU64,
    unpublished: AtomicU64,
    swaps: AtomicU64,
    submap_failures: AtomicU64,
    reloads: AtomicU64,
    reloads_refused: AtomicU64,
    /// Keyframes made between frames, and the time they took (microseconds).
    keyframes: AtomicU64,
    keyframe_us: AtomicU64,
    source_done: AtomicBool,
    stop: AtomicBool,
    /// Asked for by the embedding process (`run_loop_until`).
    external_stop: Arc<AtomicBool>,
    every_frame: bool,
    expected: (u32, u32),
    tracker_thread: std::sync::OnceLock<std::thread::Thread>,
}

/// Frames held behind a relocalization, at most (a relocalization of up to that many
/// seconds is walked through; after a longer one the walk jumps its last gap).
const HELD_FRAMES: usize = 8;

/// Frame buffers: one filling in ingest, one waiting in the slot, the held ones, one being
/// tracked.
const POOL_FRAMES: usize = 3 + HELD_FRAMES;

/// The frames held behind a relocalization are this far apart: the velocity of two poses
/// 0.1 s apart is up to 2 degrees a second off in yaw, which over a relocalization's gap of
/// seconds turned the prediction 7 degrees away; over a second it is 2.
const HOLD_SPAN_S: f64 = 1.0;

impl Ingest {
    /// A frame buffer to fill (from the pool; a new one only if all are in flight).
    pub fn buffer(&self) -> Frame {
        self.pool.pop().unwrap_or_else(Frame::empty)
    }

    pub fn recycle(&self, f: Frame) {
        let _ = self.pool.push(f);
    }

    /// The map camera's frame size, the only one taken.
    pub fn expected_size(&self) -> (u32, u32) {
        self.expected
    }

    /// Whether a `width` x `height` frame fits the map's camera; one that does not is
    /// rejected, naming both sizes.
    pub fn size_fits(&self, seq: u64, timestamp: f64, what: &str, width: u32, height: u32) -> bool {
        let (w, h) = self.expected;
        if (width, height) != (w, h) {
            let reason = format!("{what} is {width}x{height}; the map's camera expects {w}x{h}");
            self.reject(seq, timestamp, reason);
            return false;
        }
        true
    }

    /// The next sequence number (every frame that arrives gets one, good or bad).
    pub fn next_seq(&self) -> u64 {
        self.received.fetch_add(1, Ordering::SeqCst)
    }

    /// Hands a filled frame to the tracker. The frame waiting there, if any, is dropped.
    /// With `every_frame` (evaluation replays) it first waits until the tracker has finished
    /// every earlier frame, so none is dropped.
    pub fn push(&self, mut frame: Frame) {
        if self.every_frame {
            while self.finished.load(Ordering::SeqCst) < self.accepted.load(Ordering::SeqCst)
                && !self.should_stop()
            {
                std::thread::sleep(Duration::from_micros(200));
            }
            // Held back for the tracker, the frame counts as arriving now: its latency is
            // the tracker's, not the wait's.
            frame.arrived = Instant::now();
        }
        self.accepted.fetch_add(1, Ordering::SeqCst);
        // The frames held behind a relocalization are kept for the tracker, not replaced.
        let frame = match self.to_hold(frame.timestamp) {
            true => match self.held.push(frame) {
                Ok(()) => return self.wake_tracker(),
                Err(frame) => frame,
            },
            false => frame,
        };
        if let Some(old) = self.slot.force_push(frame) {
            self.dropped.fetch_add(1, Ordering::SeqCst);
            self.recycle(old);
        }
        self.wake_tracker();
    }

    /// Whether a frame at `t` is one to hold: the first after the relocalized frame, then
    /// the first [`HOLD_SPAN_S`] after the last one held.
    fn to_hold(&self, t: f64) -> bool {
        let due = f64::from_bits(self.hold_from.load(Ordering::SeqCst));
        if !self.holding.load(Ordering::SeqCst) || self.held.is_full() || t < due {
            return false;
        }
        self.hold_from
            .store((t + HOLD_SPAN_S).to_bits(), Ordering::SeqCst);
        true
    }

    fn wake_tracker(&self) {
        if let Some(t) = self.tracker_thread.get() {
            t.unpark();
        }
    }

    /// The next frame to track: one held after a relocalization first, else the latest.
    fn next_frame(&self) -> Option<Frame> {
        self.held.pop().or_else(|| self.slot.pop())
    }

    /// A bad frame: its status line goes straight to the publisher.
    pub fn reject(&self, seq: u64, timestamp: f64, reason: String) {
        tracing::warn!("frame {seq} rejected: {reason}");
        let out = TrackOutput::rejected(seq, timestamp, reason);
        if self.outputs.try_send(Message::Output(out)).is_err() {
            self.unpublished.fetch_add(1, Ordering::SeqCst);
        }
    }

    pub fn should_stop(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
            || self.external_stop.load(Ordering::SeqCst)
            || stop_requested()
    }
}

/// What the publisher receives. The channel holds a fixed number of them, so an output's
/// size costs nothing per frame; boxing it would allocate in the frame loop, which must not.
#[allow(clippy::large_enum_variant)]
pub enum Message {
    Output(TrackOutput),
    /// The loop is over: flush and report.
    End,
}

pub struct LoopConfig {
    pub deadline: Duration,
    pub budget: BudgetConfig,
    pub publish_queue: usize,
    /// Seconds between metric log lines; none: only at exit.
    pub metrics_every: Option<Duration>,
    /// Wait for the tracker instead of dropping (evaluation replays).
    pub every_frame: bool,
}

impl LoopConfig {
    /// The loop of `cfg`'s deadline and publishing, on the budget of `method`.
    pub fn new(cfg: &config::TrackConfig, method: &method::Method, every_frame: bool) -> Self {
        LoopConfig {
            deadline: Duration::from_secs_f64(cfg.deadline_ms / 1e3),
            budget: method.budget.clone(),
            publish_queue: cfg.publish_queue,
            metrics_every: (cfg.metrics_every_s > 0.0)
                .then(|| Duration::from_secs_f64(cfg.metrics_every_s)),
            every_frame,
        }
    }
}

/// The ingest side of the loop: runs on its own thread until the source ends or a stop.
pub type Source = Box<dyn FnOnce(&Ingest) -> Result<(), String> + Send>;

/// Runs the loop until the source ends (and the last frame is tracked) or a signal asks
/// for a stop; returns the metrics. The tracker runs on the calling thread.
pub fn run_loop(
    tracker: &mut dyn FrameTracker,
    source: Source,
    sinks: Vec<Sink>,
    cfg: &LoopConfig,
) -> Result<Summary, String> {
    run_loop_until(
        tracker,
        source,
        sinks,
        cfg,
        &Arc::new(AtomicBool::new(false)),
    )
}

/// The same, and `stop` ends the source (a socket source serves until then); the frames
/// it had delivered are still tracked.
pub fn run_loop_until(
    tracker: &mut dyn FrameTracker,
    source: Source,
    sinks: Vec<Sink>,
    cfg: &LoopConfig,
    stop: &Arc<AtomicBool>,
) -> Result<Summary, String> {
    let (tx, rx) = crossbeam::channel::bounded(cfg.publish_queue.max(1));
    let pool = ArrayQueue::new(POOL_FRAMES);
    for _ in 0..POOL_FRAMES {
        let _ = pool.push(Frame::empty());
    }
    let ingest = Arc::new(Ingest {
        slot: ArrayQueue::new(1),
        held: ArrayQueue::new(HELD_FRAMES),
        holding: AtomicBool::new(false),
        hold_from: AtomicU64::new(0),
        pool,
        outputs: tx.clone(),
        received: AtomicU64::new(0),
        dropped: AtomicU64::new(0),
        accepted: AtomicU64::new(0),
        finished: AtomicU64::new(0),
        unpublished: AtomicU64::new(0),
        swaps: AtomicU64::new(0),
        submap_failures: AtomicU64::new(0),
        reloads: AtomicU64::new(0),
        reloads_refused: AtomicU64::new(0),
        keyframes: AtomicU64::new(0),
        keyframe_us: AtomicU64::new(0),
        source_done: AtomicBool::new(false),
        stop: AtomicBool::new(false),
        external_stop: Arc::clone(stop),
        every_frame: cfg.every_frame,
        expected: tracker.frame_size(),
        tracker_thread: std::sync::OnceLock::new(),
    });
    let _ = ingest.tracker_thread.set(std::thread::current());
    let source_thread = {
        let ing = Arc::clone(&ingest);
        std::thread::Builder::new()
            .name("gsreloc-ingest".into())
            .spawn(move || {
                let r = source(&ing);
                ing.source_done.store(true, Ordering::SeqCst);
                if let Some(t) = ing.tracker_thread.get() {
                    t.unpark();
                }
                r
            })
            .map_err(|e| format!("cannot start the ingest thread: {e}"))?
    };
    let publisher = {
        let ing = Arc::clone(&ingest);
        let every = cfg.metrics_every;
        std::thread::Builder::new()
            .name("gsreloc-publish".into())
            .spawn(move || publish(rx, sinks, &ing, every))
            .map_err(|e| format!("cannot start the publish thread: {e}"))?
    };
    track_frames(tracker, &ingest, &tx, cfg);
    ingest.stop.store(true, Ordering::SeqCst);
    let _ = tx.send(Message::End);
    let summary = publisher
        .join()
        .map_err(|_| "the publish thread panicked".to_string())??;
    // A source blocked in a read (stdin) is left to the process exit; one that ended is
    // joined so that its error is reported.
    if source_thread.is_finished() {
        source_thread
            .join()
            .map_err(|_| "the ingest thread panicked".to_string())??;
    }
    Ok(summary)
}

fn track_frames(
    tracker: &mut dyn FrameTracker,
    ingest: &Ingest,
    tx: &Sender<Message>,
    cfg: &LoopConfig,
) {
    let mut budget = Budget::new(cfg.budget.clone());
    let deadline = cfg.deadline.as_secs_f64();
    while !stop_requested() {
        // Between frames, never inside one: a reload asked for while idle runs at once.
        if RELOAD.swap(false, Ordering::SeqCst) {
            reload(tracker, ingest);
        }
        let Some(frame) = ingest.next_frame() else {
            if ingest.source_done.load(Ordering::SeqCst) && ingest.slot.is_empty() {
                break;
            }
            std::thread::park_timeout(Duration::from_millis(2));
            continue;
        };
        let level = budget.index();
        let started = Instant::now();
        // Frames are held from a relocalization until the walk through them has caught up.
        // Every-frame replays drop nothing, so nothing needs holding.
        let searching = tracker.wants_successor();
        let catching_up = !ingest.held.is_empty();
        if searching && !ingest.holding.load(Ordering::SeqCst) {
            ingest.hold_from.store(0f64.to_bits(), Ordering::SeqCst);
        }
        let hold = (searching || catching_up) && !ingest.every_frame;
        ingest.holding.store(hold, Ordering::SeqCst);
        let pace = match (ingest.every_frame, hold) {
            (true, _) => Pace::EveryFrame,
            (false, true) => Pace::Walk,
            (false, false) => Pace::Newest,
        };
        let mut out = tracker.track(&frame, budget.level(), pace);
        let latency = frame.arrived.elapsed().as_secs_f64();
        out.level = level;
        out.latency_s = latency;
        out.live_s = started.elapsed().as_secs_f64();
        out.deadline_missed = latency > deadline;
        // The budget governs the deadline: a frame's latency, its wait in the slot behind
        // keyframe work included (at 10 Hz on lavapipe a full-size frame and its keyframe
        // take 0.55 s, so the frames' rate is what has to come down). Not a
        // relocalization's own seconds. The frames walked through after it are late by
        // them, and their lateness steps the budget down: the walk catches up sooner at a
        // smaller size.
        if !searching {
            budget.observe(latency / deadline);
        }
        ingest.recycle(frame);
        ingest.finished.fetch_add(1, Ordering::SeqCst);
        if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) =
            tx.try_send(Message::Output(out))
        {
            ingest.unpublished.fetch_add(1, Ordering::SeqCst);
        }
        let between = tracker.between_frames();
        if between.swapped {
            ingest.swaps.fetch_add(1, Ordering::SeqCst);
        }
        if between.submap_failed {
            ingest.submap_failures.fetch_add(1, Ordering::SeqCst);
        }
        if between.keyframes > 0 {
            ingest
                .keyframes
                .fetch_add(between.keyframes as u64, Ordering::SeqCst);
            ingest
                .keyframe_us
                .fetch_add((between.keyframe_s * 1e6) as u64, Ordering::SeqCst);
        }
    }
}

/// The tracker opens its map again; a refusal (a map that does not open, verify or fit) is
/// logged and counted, and the tracker goes on with the map it has.
fn reload(tracker: &mut dyn FrameTracker, ingest: &Ingest) {
    let t = Instant::now();
    match tracker.reload() {
        Ok(what) => {
            ingest.reloads.fetch_add(1, Ordering::SeqCst);
            tracing::info!("{what} ({:.0} ms)", t.elapsed().as_secs_f64() * 1e3);
        }
        Err(e) => {
            ingest.reloads_refused.fetch_add(1, Ordering::SeqCst);
            tracing::warn!("map reload refused, the tracker keeps the map it has: {e}");
        }
    }
}

fn publish(
    rx: Receiver<Message>,
    mut sinks: Vec<Sink>,
    ingest: &Ingest,
    every: Option<Duration>,
) -> Result<Summary, String> {
    let mut m = Metrics::default();
    let mut last_log = Instant::now();
    let mut first_error: Option<String> = None;
    let snapshot = |m: &mut Metrics| {
        m.counts.frames_received = ingest.received.load(Ordering::SeqCst);
        m.counts.dropped = ingest.dropped.load(Ordering::SeqCst);
        m.counts.unpublished = ingest.unpublished.load(Ordering::SeqCst);
        m.counts.submap_swaps = ingest.swaps.load(Ordering::SeqCst);
        m.counts.submap_failures = ingest.submap_failures.load(Ordering::SeqCst);
        m.counts.map_reloads = ingest.reloads.load(Ordering::SeqCst);
        m.counts.map_reloads_refused = ingest.reloads_refused.load(Ordering::SeqCst);
        m.counts.keyframes = ingest.keyframes.load(Ordering::SeqCst);
        m.keyframe_s = ingest.keyframe_us.load(Ordering::SeqCst) as f64 * 1e-6;
        m.summary()
    };
    while let Ok(Message::Output(o)) = rx.recv() {
        m.count_status(o.status);
        if o.status != TrackStatus::Rejected {
            m.latency.record(o.latency_s);
            m.live.record(o.live_s);
            m.counts.live_renders += o.renders as u64;
            m.counts.deadline_misses += o.deadline_missed as u64;
        }
        for s in &mut sinks {
            if let Err(e) = s.write(&o) {
                first_error.get_or_insert(e);
            }
        }
        if let Some(every) = every {
            if last_log.elapsed() >= every {
                for s in &mut sinks {
                    if let Err(e) = s.flush() {
                        first_error.get_or_insert(e);
                    }
                }
                tracing::info!("{}", snapshot(&mut m));
                last_log = Instant::now();
            }
        }
    }
    for s in &mut sinks {
        if let Err(e) = s.close() {
            first_error.get_or_insert(e);
        }
    }
    match first_error {
        Some(e) => Err(e),
        None => Ok(snapshot(&mut m)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tracker whose first frame is a relocalization of `search`; every other frame takes
    /// a millisecond. It records the frames it was given.
    struct Searcher {
        search: Duration,
        seen: Vec<u64>,
        paces: Vec<Pace>,
    }

    impl FrameTracker for Searcher {
        fn frame_size(&self) -> (u32, u32) {
            (2, 2)
        }

        fn track(&mut self, frame: &Frame, _: budget::Level, pace: Pace) -> TrackOutput {
            let first = self.seen.is_empty();
            self.seen.push(frame.seq);
            self.paces.push(pace);
            std::thread::sleep(if first {
                self.search
            } else {
                Duration::from_millis(1)
            });
            let status = match first {
                true => TrackStatus::Relocalizing,
                false => TrackStatus::Tracking,
            };
            TrackOutput::new(frame.seq, frame.timestamp, status, None, String::new())
        }

        fn wants_successor(&self) -> bool {
            self.seen.is_empty()
        }
    }

    /// Frames 0.1 s apart on their clock, sent `gap` apart on the wall clock.
    fn frames_at(count: u64, gap: Duration) -> Source {
        Box::new(move |ing: &Ingest| {
            for i in 0..count {
                let mut f = ing.buffer();
                f.seq = ing.next_seq();
                f.timestamp = i as f64 * 0.1;
                f.arrived = Instant::now();
                f.image = RgbImage {
                    width: 2,
                    height: 2,
                    data: vec![0; 12],
                };
                ing.push(f);
                std::thread::sleep(gap);
            }
            Ok(())
        })
    }

    fn config(every_frame: bool) -> LoopConfig {
        LoopConfig {
            deadline: Duration::from_secs(1),
            budget: BudgetConfig::default(),
            publish_queue: 64,
            metrics_every: None,
            every_frame,
        }
    }

    #[test]
    fn the_frames_behind_a_relocalization_are_held_one_a_second_and_walked_through() {
        let mut tr = Searcher {
            search: Duration::from_millis(400),
            seen: Vec::new(),
            paces: Vec::new(),
        };
        run_loop(
            &mut tr,
            frames_at(60, Duration::from_millis(10)),
            vec![],
            &config(false),
        )
        .unwrap();
        // The frame after the searched one, then the first a second (10 frames) on from the
        // last held, while the search and the walk last; then the latest frames again.
        assert_eq!(tr.seen[..4], [0, 1, 11, 21], "{:?}", tr.seen);
        assert!(tr.seen.windows(2).all(|w| w[0] < w[1]), "{:?}", tr.seen);
        assert_eq!(*tr.seen.last().unwrap(), 59, "{:?}", tr.seen);
        // The tracker is told which frame comes next: the next held one while it walks
        // (the search's frame included), then the newest.
        let walked = tr.paces.iter().take_while(|p| **p == Pace::Walk).count();
        assert!(walked >= 4, "{:?}", tr.paces);
        assert!(
            tr.paces[walked..].iter().all(|p| *p == Pace::Newest),
            "{:?}",
            tr.paces
        );
        // An every-frame replay holds nothing: it drops nothing to begin with.
        let mut tr = Searcher {
            search: Duration::from_millis(50),
            seen: Vec::new(),
            paces: Vec::new(),
        };
        run_loop(
            &mut tr,
            frames_at(20, Duration::ZERO),
            vec![],
            &config(true),
        )
        .unwrap();
        assert_eq!(tr.seen, (0..20).collect::<Vec<u64>>());
        assert!(tr.paces.iter().all(|p| *p == Pace::EveryFrame));
    }
}
