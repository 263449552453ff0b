//! The tracker: the first frame relocalizes from the prior; after it each frame is tracked
//! against a keyframe (a render of the map made between frames, [`crate::loc::keyframe`])
//! from the motion filter's prediction, and the measured pose, with its covariance, updates
//! the filter ([`super::motion`]). A frame with too few inliers, or whose pose the filter's
//! chi-square test refuses, fails and the track coasts on the prediction; once no frame has
//! been measured for `max_coast_s` the tracker searches around its prediction. Submaps
//! around the moving pose are selected on a streamer thread and swapped in between frames,
//! and keyframes are made there too.

use std::sync::Arc;
use std::time::Instant;

use crossbeam::channel::{Receiver, Sender};

use super::budget::Level;
use super::config::{SearchBox, TrackConfig};
use super::keyframes::KeyframeWorker;
use super::method::Method;
use super::motion::{in_world_axes, Measurement, ModelError, MotionModel, PoseCovariance, Rig};
use super::motion::{Platform, State as Filter};
use super::{BetweenFrames, Frame, FrameTracker, Pace, TrackOutput, TrackStatus, HOLD_SPAN_S};
use crate::features::{extractor, FeatureKind};
use crate::geom::{CameraToWorld, Se3};
use crate::gpu::Gpu;
use crate::loc::align::AlignConfig;
use crate::loc::keyframe::Keyframe;
use crate::loc::refine::RefineConfig;
use crate::loc::relocalize::{
    RelocConfig, RelocError, Relocalizer, SearchArea, SearchConfig, Status,
};
use crate::loc::track::TrackStep;
use crate::map::road::RoadGrid;
use crate::map::{submap, TileSet};
use crate::splat::Gaussian;

// One state lives in the tracker, so the size costs nothing; boxing the filter's covariance
// would allocate in the frame loop, which must not.
#[allow(clippy::large_enum_variant)]
enum State {
    /// No pose yet, or the track was lost: search around `around` (at `at` seconds), or
    /// around the filter that lost it (`coast`) carried on to the frame's time (not its
    /// acceleration: coasting for up to `max_coast_s`, a braking estimate would stop the car
    /// or turn it back).
    Searching {
        around: CameraToWorld,
        at: f64,
        coast: Option<Filter>,
        first: bool,
    },
    /// The filter at `last_t` (its frame arrived at `last_arrived`), last measured at
    /// `measured_t`.
    Tracking {
        filter: Filter,
        last_t: f64,
        measured_t: f64,
        last_arrived: Instant,
        failures: u32,
    },
}

/// The prediction for a frame: the filter `dt` seconds on, and the camera's pose in it.
struct Prior {
    filter: Filter,
    /// The state the prediction was made from, `dt` earlier, for the filter's second test
    /// of a pose it refused ([`MotionModel::update_or_turn`]); None where the clock said
    /// nothing about the motion.
    from: Option<Filter>,
    pose: CameraToWorld,
    dt: f64,
    measured_t: f64,
    failures: u32,
}

impl Prior {
    /// Whether the filter has measured the motion (the prediction is more than the last pose).
    fn moving(&self) -> bool {
        self.filter.updates > 0
    }
}

/// Seconds from a frame to the next one the tracker will be given: `without` a keyframe made
/// after this frame (where the trigger looks), and `with` one (where that keyframe goes).
#[derive(Clone, Copy, Debug)]
struct Lead {
    without: f64,
    with: f64,
}

/// The [`Lead`] after a frame: `dt` is the gap from the frame before, `busy` the time since
/// this frame arrived, `keyframe_s` the last keyframe's time, `period` the camera's (the
/// shortest gap seen; infinite before two frames in a row).
/// - Every frame: the camera's gap again, either way.
/// - Live: the newest frame once this one (and the keyframe, if one is made) is done, and at
///   least the camera's next; frames come a period apart, so the newest is a whole number
///   of periods on. Where the tracker waits for each keyframe between frames, the trigger
///   asks about the frame that comes if no keyframe is made: asked with the keyframe's
///   time counted in, it made every frame tracked at 10 Hz on
///   lavapipe its own keyframe (the frame asked about lay 3 frames, 5 m, on, past the
///   trigger, because of the keyframe itself), and a third of the frames were tracked.
/// - The walk behind a relocalization: the next frame held, unless the walk has caught up
///   sooner.
fn lead_to_next_frame(pace: Pace, dt: f64, busy: f64, keyframe_s: f64, period: f64) -> Lead {
    let same = |l: f64| Lead {
        without: l,
        with: l,
    };
    match pace {
        Pace::EveryFrame => same(dt),
        Pace::Walk => same((busy + keyframe_s).min(HOLD_SPAN_S)),
        Pace::Newest => {
            let gap = period.min(dt);
            let newest = |b: f64| match gap > 0.0 && gap.is_finite() {
                true => (b / gap).floor().max(1.0) * gap,
                false => b.max(gap),
            };
            Lead {
                without: newest(busy),
                with: newest(busy + keyframe_s),
            }
        }
    }
}

/// The covariance a relocalization starts the filter with when its fit left a direction
/// unconstrained: the refinement's convergence region, 10 cm and 0.5 degrees a sigma.
const UNCONSTRAINED_START: [f64; 2] = [0.1, 0.5];

fn unconstrained_start() -> PoseCovariance {
    let (t, r) = (UNCONSTRAINED_START[0], UNCONSTRAINED_START[1].to_radians());
    PoseCovariance::from_diagonal(&nalgebra::Vector6::new(
        t * t,
        t * t,
        t * t,
        r * r,
        r * r,
        r * r,
    ))
}

/// A submap selected off the tracking thread, and its road.
struct ReadySubmap {
    x: f64,
    y: f64,
    gaussians: Vec<Gaussian>,
    road: RoadGrid,
    /// Why the gather failed (a voxel's CRC, a truncated file), if it did.
    error: Option<String>,
}

/// The road under a submap, where the tracker holds its height to the road (else empty).
fn road_of(gaussians: &[Gaussian], held: bool) -> RoadGrid {
    if held {
        RoadGrid::from_gaussians(gaussians, crate::map::road::CELL_M)
    } else {
        RoadGrid::default()
    }
}

/// The rig the tracker's motion filter models: a hand-held camera for a map from one (the
/// camera is the vehicle), else a car, its vehicle frame the calibration's
/// (`camera_to_vehicle`; the camera's own without one) at `rig.camera_height_m`.
pub fn rig_of(set: &TileSet, cfg: &TrackConfig, camera_to_vehicle: Option<Se3>) -> Rig {
    if set.manifest.source.is_handheld() {
        return Rig::handheld();
    }
    Rig {
        camera_to_vehicle: camera_to_vehicle.unwrap_or_else(Se3::identity),
        platform: Platform::Car,
        camera_height_m: cfg.rig.camera_height_m,
    }
}

/// How far a frame interval may differ from the time between the frames' arrivals, as a
/// fraction of it, and still count as frames dropped rather than the clock jumping.
const CLOCK_SLACK: f64 = 0.2;

pub struct Tracker {
    reloc: Relocalizer,
    set: Arc<TileSet>,
    cfg: TrackConfig,
    method: Method,
    state: State,
    submap_centre: Option<(f64, f64)>,
    requests: Sender<(f64, f64)>,
    ready: Receiver<ReadySubmap>,
    in_flight: bool,
    /// The road: the map's own grid when it has one, else the one under the current submap.
    road: RoadGrid,
    road_from_map: bool,
    /// The keyframe tracked frames are matched against, and the next one when it is due:
    /// the pose to render it at (predicted for the frames it will serve) and its size.
    keyframe: Option<Keyframe>,
    keyframe_due: Option<(CameraToWorld, u32)>,
    keyframes_made: u64,
    /// The worker that renders the due keyframes off the live path, and the keyframes it
    /// made that were collected since the last frame (how many, its seconds).
    worker: KeyframeWorker,
    collected: (u32, f64),
    /// The current keyframe will not serve the next frame: the tracker waits for the
    /// worker's before it takes it.
    wait_for_keyframe: bool,
    /// How long the last keyframe took to make, and the shortest gap between two frames
    /// tracked (the camera's period, once two frames in a row have been): how far ahead
    /// the next keyframe is put when the camera's frames are dropped while it is made.
    keyframe_s: f64,
    frame_period_s: f64,
    reopen: Option<MapOpener>,
    model: MotionModel,
    /// The map's error beside the fits' covariances, learned by the filter and kept across
    /// relocalizations (it is the map's, not the track's).
    model_error: ModelError,
}

/// Opens the tracker's map again for a reload: the same folder, checked as at the start.
pub type MapOpener = Box<dyn Fn() -> Result<TileSet, String> + Send>;

/// Where the tracker holds its height to the road: the map's own grid, or the road under
/// each submap's Gaussians for a map baked without one (none when the height is free).
struct Roads {
    road: RoadGrid,
    from_map: bool,
    per_submap: bool,
}

impl Roads {
    /// The roads of `set`; for a map without a road grid, the first one `under_submap`
    /// gives (the road under the first submap's Gaussians), asked for only then.
    fn of(set: &TileSet, held: bool, under_submap: impl FnOnce() -> RoadGrid) -> Roads {
        // A map baked with its road (from the range sensor) holds to that; an older map to
        // the road under each submap's Gaussians.
        let map_road = set.road().filter(|_| held).cloned();
        let from_map = map_road.is_some();
        let per_submap = held && !from_map;
        if from_map {
            tracing::info!("the camera's height is held to the map's road grid (road.bin)");
        } else if held {
            tracing::info!(
                "the map has no road grid: the camera's height is held to the road under each submap's Gaussians"
            );
        }
        let road = match (map_road, per_submap) {
            (Some(road), _) => road,
            (None, true) => under_submap(),
            (None, false) => RoadGrid::default(),
        };
        Roads {
            road,
            from_map,
            per_submap,
        }
    }
}

/// The streamer thread: selects the submap around each requested position from `set` and
/// sends it back, until the request channel closes (the tracker dropped it, or reloaded).
fn spawn_streamer(
    set: Arc<TileSet>,
    radius: f64,
    capacity: usize,
    per_submap: bool,
) -> (Sender<(f64, f64)>, Receiver<ReadySubmap>) {
    let (req_tx, req_rx) = crossbeam::channel::bounded::<(f64, f64)>(1);
    let (ready_tx, ready_rx) = crossbeam::channel::bounded::<ReadySubmap>(1);
    std::thread::Builder::new()
        .name("gsreloc-submaps".into())
        .spawn(move || {
            // Every request is answered (empty when nothing was found), so the tracker can
            // ask again.
            for (x, y) in req_rx {
                let (gaussians, error) = match submap::select(&set, x, y, radius, capacity) {
                    Ok(s) => (s.gaussians, None),
                    Err(e) => (Vec::new(), Some(e.to_string())),
                };
                let road = road_of(&gaussians, per_submap);
                let ready = ReadySubmap {
                    x,
                    y,
                    gaussians,
                    road,
                    error,
                };
                if ready_tx.send(ready).is_err() {
                    break;
                }
            }
        })
        .ok();
    (req_tx, ready_rx)
}

impl SearchBox {
    fn area(&self) -> SearchArea {
        SearchArea {
            range_xy: self.range_m,
            step_xy: self.step_m,
            yaw_range_deg: self.yaw_range_deg,
            step_yaw_deg: self.step_yaw_deg,
        }
    }
}

impl Method {
    /// The relocalizer a tracker of `cfg` needs on `set`, whose camera is `width` pixels
    /// wide: the first search's area, the searches' and the levels' sizes, the inlier
    /// threshold and the alignment.
    pub fn reloc_config(&self, cfg: &TrackConfig, set: &TileSet, width: u32) -> RelocConfig {
        let d = RelocConfig::default();
        let area = self.init_search(&cfg.prior).area();
        RelocConfig {
            search: SearchConfig {
                downsample: self.search_downsample.max(1),
                seed: cfg.replay.seed,
                ..d.search.over(area)
            },
            refine: RefineConfig {
                min_inliers: self.min_inliers,
                ..d.refine
            },
            align: AlignConfig {
                renders: self.align_renders,
                max_drop_m: cfg.align_max_drop_m(),
                ..d.align
            },
            submap_radius: self.submap_radius,
            max_gaussians: (set.manifest.gaussians as usize).clamp(1, d.max_gaussians),
            refine_downsample: self.refine_downsample(width),
            background: set.manifest.source.background.unwrap_or([0.0; 3]),
            double_buffered: true,
        }
    }
}

impl Tracker {
    /// The streamer thread starts here; it selects submaps until the tracker is dropped.
    /// `reloc` should be double-buffered (`RelocConfig::double_buffered`): without a second
    /// GPU half the tracker keeps its first submap.
    /// `rig` is normally [`rig_of`] the set, the config and the calibration; `method`
    /// normally [`Method::of`] the rig's platform ([`Tracker::open`]).
    pub fn new(
        reloc: Relocalizer,
        set: Arc<TileSet>,
        cfg: TrackConfig,
        method: Method,
        rig: Rig,
        prior: CameraToWorld,
        worker: KeyframeWorker,
    ) -> Tracker {
        let capacity = reloc.config().max_gaussians;
        let held = rig.camera_height_m > 0.0;
        let c = prior.centre();
        // The first submap is the one the first search loads, around the prior.
        let roads = Roads::of(&set, held, || {
            submap::select(&set, c.x, c.y, method.submap_radius, capacity)
                .map(|s| road_of(&s.gaussians, true))
                .unwrap_or_default()
        });
        let (req_tx, ready_rx) = spawn_streamer(
            Arc::clone(&set),
            method.submap_radius,
            capacity,
            roads.per_submap,
        );
        Tracker {
            reloc,
            set,
            cfg,
            method,
            state: State::Searching {
                around: prior,
                at: f64::NAN,
                coast: None,
                first: true,
            },
            submap_centre: None,
            requests: req_tx,
            ready: ready_rx,
            in_flight: false,
            road: roads.road,
            road_from_map: roads.from_map,
            keyframe: None,
            keyframe_due: None,
            keyframe_s: 0.0,
            frame_period_s: f64::INFINITY,
            keyframes_made: 0,
            worker,
            collected: (0, 0.0),
            wait_for_keyframe: false,
            reopen: None,
            model: MotionModel::new(rig),
            model_error: ModelError::default(),
        }
    }

    /// How [`FrameTracker::reload`] opens the map again (after checking its signature, say);
    /// without one it opens the set's folder as it is.
    pub fn with_reopen(mut self, reopen: MapOpener) -> Tracker {
        self.reopen = Some(reopen);
        self
    }

    /// The tracker of `cfg` on `set`, from `prior`, with the method of its platform: its
    /// feature extractor and its relocalizer ([`Method::reloc_config`]) on `gpu`.
    pub fn open(
        gpu: &Gpu,
        set: Arc<TileSet>,
        cfg: TrackConfig,
        camera_to_vehicle: Option<Se3>,
        prior: CameraToWorld,
    ) -> Result<Tracker, RelocError> {
        let cam = set.camera()?;
        let rig = rig_of(&set, &cfg, camera_to_vehicle);
        let method = Method::of(rig.platform).for_camera(cam.width);
        let kind: FeatureKind = cfg.features.parse()?;
        let features = extractor(kind, method.max_keypoints, Some(&cfg.model))?;
        let reloc_cfg = method.reloc_config(&cfg, &set, cam.width);
        let reloc = Relocalizer::new(gpu, cam, reloc_cfg, features)?;
        let (n, model) = (method.max_keypoints, cfg.model.clone());
        let worker = KeyframeWorker::beside(
            gpu,
            &reloc,
            Box::new(move || extractor(kind, n, Some(&model))),
        )?;
        Ok(Tracker::new(reloc, set, cfg, method, rig, prior, worker))
    }

    /// How this tracker works (its platform's, [`Method::of`]).
    pub fn method(&self) -> &Method {
        &self.method
    }

    /// A keyframe at `pose` replaces the current one.
    fn make_keyframe(&mut self, pose: &CameraToWorld, downsample: u32) -> Result<(), RelocError> {
        self.keyframes_made += 1;
        let kf = self
            .reloc
            .make_keyframe(self.keyframes_made, pose, downsample)?;
        tracing::debug!(
            id = kf.id,
            keypoints = kf.features.len(),
            "keyframe made at ({:.2}, {:.2})",
            pose.centre().x,
            pose.centre().y
        );
        self.keyframe = Some(kf);
        Ok(())
    }

    fn output(
        frame: &Frame,
        status: TrackStatus,
        pose: Option<CameraToWorld>,
        reason: String,
    ) -> TrackOutput {
        TrackOutput::new(frame.seq, frame.timestamp, status, pose, reason)
    }

    fn search(
        &mut self,
        frame: &Frame,
        around: CameraToWorld,
        first: bool,
    ) -> Result<TrackOutput, RelocError> {
        let b = if first {
            self.method.init_search(&self.cfg.prior)
        } else {
            self.method.recover_search
        };
        let r = self
            .reloc
            .localize_in(&self.set, &frame.image, &around, b.area())?;
        // Where a relocalization's seconds go: the frames behind it wait them out.
        let t = &r.seconds;
        tracing::info!(
            "relocalization {:?} in {:.2} s: submap {:.2} s, search {:.2} s ({} candidates \
             scored), refinement {:.2} s ({} candidates, {} iterations, alignment {:.2} s), \
             {} renders",
            r.status,
            t.total,
            t.submap,
            t.search,
            r.candidates_scored,
            t.refine,
            r.candidates_refined,
            r.iterations,
            t.align,
            r.renders
        );
        let c = around.centre();
        self.submap_centre = Some((c.x, c.y));
        let mut out = match (r.status, r.camera_to_world()) {
            (Status::Success, Some(p)) => {
                let downsample = self
                    .method
                    .budget
                    .levels
                    .first()
                    .map_or(1, |l| l.downsample);
                self.keyframe_due = Some((p, downsample));
                let m = Measurement {
                    pose: p,
                    covariance: r.pose_covariance.unwrap_or_else(unconstrained_start),
                    road_z: None,
                };
                let filter = self.model.start(&m, &self.model_error);
                self.state = State::Tracking {
                    filter,
                    last_t: frame.timestamp,
                    measured_t: frame.timestamp,
                    last_arrived: frame.arrived,
                    failures: 0,
                };
                let mut out =
                    Self::output(frame, TrackStatus::Relocalizing, Some(p), String::new());
                out.covariance = Some(self.world_covariance(&filter));
                out
            }
            _ => Self::output(
                frame,
                TrackStatus::Lost,
                None,
                format!("relocalization failed: {}", r.reason),
            ),
        };
        out.inliers = r.inliers;
        out.matches = r.matches;
        out.ncc = r.best_ncc;
        out.iterations = r.iterations;
        out.position_spread_m = r.position_spread_m;
        Ok(out)
    }

    /// One tracked frame, as the algorithm reads: predict, pick the keyframe, match and
    /// solve against it, check the measurement, update the filter with it, and schedule the
    /// next keyframe. Nothing here renders unless no keyframe serves this frame (none was
    /// made, or the one there is lies past the trigger from the prediction).
    fn register_frame(
        &mut self,
        frame: &Frame,
        level: Level,
        pace: Pace,
    ) -> Result<TrackOutput, RelocError> {
        let prior = self.predict(frame.timestamp, frame.arrived);
        let downsample = level.downsample.max(1);
        let renders = self.ensure_keyframe(&prior.pose, downsample, pace)?;
        let Some(kf) = self.keyframe.as_ref() else {
            unreachable!("ensure_keyframe leaves a keyframe")
        };
        let s = self
            .reloc
            .track_keyframe(&frame.image, &prior.pose, kf, prior.moving())?;
        let used = s.pose.map(|p| kf.used_from(&p));
        let resized = kf.downsample != downsample;
        let fused = self
            .measurement(&s, &prior)
            .and_then(|m| self.update(&prior, &m));
        let lead = self.next_frame_in(frame, &prior, pace);
        self.schedule_keyframe(&fused, &prior, lead, s.inliers, resized, downsample);
        let mut out = self.advance(frame, &prior, fused);
        out.renders = renders;
        out.keyframe = used;
        out.inliers = s.inliers;
        out.matches = s.matches;
        out.ncc = s.ncc;
        out.iterations = s.iterations;
        out.position_spread_m = s.position_spread_m;
        Ok(out)
    }

    /// The filter's prediction for a frame at `t` (arrived at `arrived`).
    fn predict(&self, t: f64, arrived: Instant) -> Prior {
        let State::Tracking {
            filter,
            last_t,
            measured_t,
            last_arrived,
            failures,
        } = self.state
        else {
            unreachable!("frames are registered while tracking")
        };
        let dt = t - last_t;
        // A clock that stands still, runs back or jumps further than coasting may go says
        // nothing about the motion: the twist is learned again, and the pose spreads as an
        // unknown speed over the interval would move it. A longer interval that passed as
        // long on the wall clock is frames dropped behind a relocalization (seconds on this
        // machine): the twist then carries the track over it.
        let waited = arrived
            .saturating_duration_since(last_arrived)
            .as_secs_f64();
        let dropped = failures == 0 && (dt - waited).abs() <= CLOCK_SLACK * dt;
        let clock_ok = dt > 0.0 && (dt <= self.method.max_coast_s || dropped);
        let (predicted, from) = if clock_ok {
            (self.model.predict(&filter, dt), Some(filter))
        } else {
            let unknown = self.model.forget_motion(&filter);
            let predicted = self
                .model
                .predict(&unknown, dt.clamp(0.0, self.method.max_coast_s));
            (predicted, None)
        };
        Prior {
            pose: self.model.camera(&predicted),
            filter: predicted,
            from,
            dt,
            measured_t,
            failures,
        }
    }

    /// The tracked pose as the filter's measurement, or why it is none: too few inliers, or
    /// a fit that left a direction free.
    fn measurement(&self, s: &TrackStep, prior: &Prior) -> Result<Measurement, String> {
        let p = s.pose.ok_or_else(|| s.reason.clone())?;
        // The raw measurement before the filter: what a corner that misleads the
        // refinement looks like (GSRELOC_LOG=gsreloc::daemon::tracker=debug).
        if tracing::enabled!(tracing::Level::DEBUG) {
            let off = prior.pose.0.inverse().compose(&p.0).translation();
            let c = p.centre();
            tracing::debug!(
                inliers = s.inliers,
                ncc = s.ncc,
                "measured {:+.3} {:+.3} {:+.3} m from the prediction (camera x, y, z), at \
                 ({:.3}, {:.3}, {:.3})",
                off.x,
                off.y,
                off.z,
                c.x,
                c.y,
                c.z
            );
        }
        if s.inliers < self.method.min_inliers {
            return Err(format!(
                "{} inliers, fewer than {}",
                s.inliers, self.method.min_inliers
            ));
        }
        let covariance = s
            .pose_covariance
            .ok_or("the fit left a direction of the pose unconstrained")?;
        let c = p.centre();
        let road_z = (self.model.rig.camera_height_m > 0.0)
            .then(|| self.road.height_at(c.x, c.y))
            .flatten();
        Ok(Measurement {
            pose: p,
            covariance,
            road_z,
        })
    }

    /// The filter updated by the measurement, or why its chi-square test refused it (a
    /// refused pose is tested once more with the rotation rate unknown, in case a turn
    /// began: [`MotionModel::update_or_turn`]).
    fn update(&mut self, prior: &Prior, m: &Measurement) -> Result<Filter, String> {
        let from = prior.from.as_ref().map(|f| (f, prior.dt));
        let (filter, v, turned) =
            self.model
                .update_or_turn(from, &prior.filter, m, &mut self.model_error);
        if turned {
            tracing::debug!("a turn began: the pose passed with the rotation rate unknown");
        }
        if v.accepted || turned {
            Ok(filter)
        } else {
            Err(format!(
                "the filter refused the pose: NIS {:.1} over the {}-degree-of-freedom gate \
                 (translation {:.1}, rotation {:.1}, road {:.1}; {:.2} s ahead)",
                v.nis, v.dof, v.parts[0], v.parts[1], v.parts[2], prior.dt
            ))
        }
    }

    /// The camera pose's covariance in the filter, in world axes (position, then rotation
    /// about x, y, z: ROS's `PoseWithCovariance`).
    fn world_covariance(&self, filter: &Filter) -> PoseCovariance {
        let camera = self.model.camera(filter);
        in_world_axes(&camera.0, &self.model.camera_covariance(filter))
    }

    /// The keyframe this frame is tracked against: the current one, or the worker's new one
    /// once it is made. The live path waits for the worker's only when the current one lies
    /// past the trigger from this frame's prediction, and on an every-frame replay (where
    /// the keyframe asked for after a frame is the next frame's, made as if between them).
    /// It renders a keyframe itself only when none serves even then (a relocalization's
    /// could not be made, or the frame after the frames held behind a relocalization lies
    /// seconds on); returns the renders it took. A keyframe of another size than the
    /// budget's serves until one of that size is made.
    fn ensure_keyframe(
        &mut self,
        at: &CameraToWorld,
        downsample: u32,
        pace: Pace,
    ) -> Result<u32, RelocError> {
        self.collect_keyframe(pace == Pace::EveryFrame);
        let far = |t: &Tracker| {
            t.keyframe
                .as_ref()
                .map(|k| t.method.keyframe.too_far(k, at))
        };
        if far(self) != Some(None) && self.worker.pending() {
            let t = Instant::now();
            self.collect_keyframe(true);
            tracing::debug!(
                "the live path waited {:.0} ms for the keyframe being made",
                t.elapsed().as_secs_f64() * 1e3
            );
        }
        match far(self) {
            Some(None) => return Ok(0),
            Some(Some(why)) => tracing::debug!("keyframe rendered on the live path: {why}"),
            None => {}
        }
        self.make_keyframe(at, downsample)?;
        Ok(1)
    }

    /// The worker's keyframe becomes the current one if it is made (`wait`: once it is).
    fn collect_keyframe(&mut self, wait: bool) {
        let Some(made) = self.worker.collect(wait) else {
            return;
        };
        match made.keyframe {
            Ok(kf) => {
                tracing::debug!(
                    id = kf.id,
                    keypoints = kf.features.len(),
                    "keyframe made at ({:.2}, {:.2}) in {:.0} ms",
                    kf.pose.centre().x,
                    kf.pose.centre().y,
                    made.seconds * 1e3
                );
                self.keyframe_s = made.seconds;
                self.collected.0 += 1;
                self.collected.1 += made.seconds;
                self.keyframe = Some(kf);
            }
            Err(e) => tracing::warn!("keyframe failed: {e}"),
        }
    }

    /// Seconds from this frame to the next one the tracker will be given
    /// ([`lead_to_next_frame`]), the camera's period learnt on the way.
    fn next_frame_in(&mut self, frame: &Frame, prior: &Prior, pace: Pace) -> Lead {
        let dt = prior.dt.max(0.0);
        if dt > 0.0 {
            self.frame_period_s = self.frame_period_s.min(dt);
        }
        let busy = frame.arrived.elapsed().as_secs_f64();
        lead_to_next_frame(pace, dt, busy, self.keyframe_s, self.frame_period_s)
    }

    /// The next keyframe, rendered by the worker at the pose predicted `lead.with` on
    /// (where the frames it serves are once it is made): when the current one has lost its
    /// inliers, has another size than the budget's, the frame failed, or the current one
    /// would be too far from the frames to come. Which frames those are depends on whether
    /// the tracker goes on while the keyframe is made ([`KeyframeWorker::alongside`]): then
    /// the first it will serve (`lead.with` on), and the tracker waits for it only if the
    /// next frame (`lead.without` on) lies past the trigger from the current one. Else it
    /// waits between frames for every keyframe, and the trigger asks about the frame that
    /// comes if none is made ([`lead_to_next_frame`] says why). While one is being made,
    /// nothing more is asked.
    fn schedule_keyframe(
        &mut self,
        fused: &Result<Filter, String>,
        prior: &Prior,
        lead: Lead,
        inliers: usize,
        resized: bool,
        downsample: u32,
    ) {
        let alongside = self.worker.alongside();
        let Ok(filter) = fused else {
            self.wait_for_keyframe = !alongside;
            if !self.worker.pending() {
                self.keyframe_due = Some((prior.pose, downsample));
            }
            return;
        };
        if let Some(k) = self.keyframe.as_mut() {
            k.first_inliers.get_or_insert(inliers);
        }
        let at = |lead: f64| self.model.camera(&self.model.predict(filter, lead));
        let (next, ahead) = (at(lead.without), at(lead.with));
        let trigger = &self.method.keyframe;
        let kf = self.keyframe.as_ref();
        self.wait_for_keyframe =
            !alongside || kf.is_none_or(|k| trigger.too_far(k, &next).is_some());
        if self.worker.pending() {
            return;
        }
        let asked = if alongside { &ahead } else { &next };
        let why = kf.and_then(|k| trigger.due(k, asked, inliers));
        if let Some(why) = why.or_else(|| resized.then(|| "the budget's size changed".into())) {
            tracing::debug!("keyframe due: {why}");
            self.keyframe_due = Some((ahead, downsample));
        }
    }

    /// The tracker's next state and the frame's output: tracking on, or a failure counted,
    /// the track coasting on the prediction (and once nothing has been measured for
    /// `max_coast_s`, a search around it: the filter's covariance, grown frame by frame,
    /// widens its gate until a measurement that is right passes it again).
    fn advance(
        &mut self,
        frame: &Frame,
        prior: &Prior,
        fused: Result<Filter, String>,
    ) -> TrackOutput {
        let (filter, failures, measured_t, reason) = match fused {
            Ok(filter) => (filter, 0, frame.timestamp, String::new()),
            Err(reason) => (prior.filter, prior.failures + 1, prior.measured_t, reason),
        };
        let lost = failures > 0 && frame.timestamp - measured_t > self.method.max_coast_s;
        let status = match (failures, lost) {
            (0, _) => TrackStatus::Tracking,
            (_, false) => TrackStatus::Coasting,
            (_, true) => TrackStatus::Lost,
        };
        self.state = if lost {
            State::Searching {
                around: prior.pose,
                at: frame.timestamp,
                coast: Some(prior.filter),
                first: false,
            }
        } else {
            State::Tracking {
                filter,
                last_t: frame.timestamp,
                measured_t,
                last_arrived: frame.arrived,
                failures,
            }
        };
        let pose = self.model.camera(&filter);
        let mut out = Self::output(frame, status, Some(pose), reason);
        out.covariance = Some(self.world_covariance(&filter));
        out
    }

    /// Asks the streamer for the submap around `pose` when it has moved far enough.
    fn maybe_request(&mut self, pose: &CameraToWorld) {
        let c = pose.centre();
        let far = match self.submap_centre {
            Some((x, y)) => {
                ((c.x - x).powi(2) + (c.y - y).powi(2)).sqrt() > self.method.reselect_distance
            }
            None => true,
        };
        if far && !self.in_flight && self.requests.try_send((c.x, c.y)).is_ok() {
            self.in_flight = true;
        }
    }
}

impl FrameTracker for Tracker {
    fn frame_size(&self) -> (u32, u32) {
        let c = self.reloc.camera();
        (c.width, c.height)
    }

    fn wants_successor(&self) -> bool {
        matches!(self.state, State::Searching { .. })
    }

    fn track(&mut self, frame: &Frame, level: Level, pace: Pace) -> TrackOutput {
        let result = match self.state {
            State::Searching {
                around,
                at,
                coast,
                first,
            } => {
                let dt = (frame.timestamp - at).clamp(0.0, self.method.max_coast_s);
                let centre = match coast {
                    Some(mut f) if dt.is_finite() => {
                        f.accel_along = 0.0;
                        self.model.camera(&self.model.predict(&f, dt))
                    }
                    _ => around,
                };
                self.search(frame, centre, first)
            }
            State::Tracking { .. } => self.register_frame(frame, level, pace),
        };
        match result {
            Ok(out) => {
                if let (Some(p), TrackStatus::Tracking) = (out.pose, out.status) {
                    self.maybe_request(&p);
                }
                out
            }
            // The frame fails; the loop goes on with the next one.
            Err(e) => Self::output(frame, TrackStatus::Lost, None, e.to_string()),
        }
    }

    fn reload(&mut self) -> Result<String, String> {
        self.reload_map()
    }

    fn between_frames(&mut self) -> BetweenFrames {
        let (swapped, submap_failed) = match self.swap_in_ready_submap() {
            Some(Ok(())) => (true, false),
            Some(Err(())) => (false, true),
            None => (false, false),
        };
        self.collect_keyframe(false);
        self.worker.follow_submap(&self.reloc);
        if let Some((pose, downsample)) = self.keyframe_due {
            if self
                .worker
                .request(self.keyframes_made + 1, pose, downsample)
            {
                self.keyframes_made += 1;
                self.keyframe_due = None;
            }
        }
        // The next frame then is the newest once the keyframe is made, as fresh as it can be.
        if std::mem::take(&mut self.wait_for_keyframe) {
            self.collect_keyframe(true);
        }
        let (keyframes, keyframe_s) = std::mem::take(&mut self.collected);
        BetweenFrames {
            swapped,
            submap_failed,
            keyframes,
            keyframe_s,
        }
    }
}

impl Tracker {
    /// Opens the map again (a new one renamed over its folder) and moves onto it between
    /// frames, keeping the track: the submap around the current pose is selected from the
    /// new set and swapped in, the streamer serves the new set, and the keyframe (a render
    /// of the old map) is made again. Anything wrong with the new map leaves the old one in
    /// use.
    fn reload_map(&mut self) -> Result<String, String> {
        let set = match &self.reopen {
            Some(open) => open()?,
            None => TileSet::open(&self.set.dir).map_err(|e| e.to_string())?,
        };
        let (cam, running) = (
            set.camera().map_err(|e| e.to_string())?,
            self.reloc.camera(),
        );
        if (cam.width, cam.height) != (running.width, running.height) {
            return Err(format!(
                "{}: its camera is {}x{}, the running map's {}x{}",
                set.dir.display(),
                cam.width,
                cam.height,
                running.width,
                running.height
            ));
        }
        let here = match &self.state {
            State::Tracking { filter, .. } => self.model.camera(filter),
            State::Searching { around, .. } => *around,
        }
        .centre();
        let (radius, capacity) = (self.method.submap_radius, self.reloc.config().max_gaussians);
        let s =
            submap::select(&set, here.x, here.y, radius, capacity).map_err(|e| e.to_string())?;
        if s.gaussians.is_empty() {
            return Err(format!(
                "{}: no map within {radius} m of ({:.1}, {:.1})",
                set.dir.display(),
                here.x,
                here.y
            ));
        }
        let gaussians = Arc::new(s.gaussians);
        self.reloc
            .swap_in_submap(Arc::clone(&gaussians))
            .map_err(|e| e.to_string())?;
        let set = Arc::new(set);
        let held = self.model.rig.camera_height_m > 0.0;
        let roads = Roads::of(&set, held, || road_of(&gaussians, true));
        // Dropping the old request channel ends the old streamer.
        (self.requests, self.ready) =
            spawn_streamer(Arc::clone(&set), radius, capacity, roads.per_submap);
        self.in_flight = false;
        self.road = roads.road;
        self.road_from_map = roads.from_map;
        self.submap_centre = Some((here.x, here.y));
        self.set = set;
        // The keyframe being made is a render of the old map; the worker renders the new.
        if self.worker.collect(true).is_some() {
            tracing::debug!("the keyframe made from the old map is dropped");
        }
        self.worker.follow_submap(&self.reloc);
        // Without a keyframe the next frame renders one on its own path.
        if let Some(kf) = self.keyframe.take() {
            if let Err(e) = self.make_keyframe(&kf.pose, kf.downsample) {
                tracing::warn!("the new map's keyframe failed, the next frame makes one: {e}");
            }
        }
        Ok(format!(
            "map {} reloaded: {} voxels, {} Gaussians around ({:.1}, {:.1})",
            self.set.dir.display(),
            self.set.voxels().len(),
            gaussians.len(),
            here.x,
            here.y
        ))
    }

    /// Swaps in the submap the streamer made ready, if there is one (None: none was); an
    /// error when it could not be, the tracker staying on its current submap.
    fn swap_in_ready_submap(&mut self) -> Option<Result<(), ()>> {
        let s = self.ready.try_recv().ok()?;
        Some(self.swap_in(s))
    }

    fn swap_in(&mut self, s: ReadySubmap) -> Result<(), ()> {
        self.in_flight = false;
        if let Some(e) = &s.error {
            tracing::warn!(
                "the submap around ({:.1}, {:.1}) was not swapped in, the tracker stays on its \
                 current submap: {e}",
                s.x,
                s.y
            );
            return Err(());
        }
        if s.gaussians.is_empty() {
            tracing::warn!(
                "no map within {} m of ({:.1}, {:.1})",
                self.method.submap_radius,
                s.x,
                s.y
            );
            return Err(());
        }
        let t = Instant::now();
        let n = s.gaussians.len();
        match self.reloc.swap_in_submap(Arc::new(s.gaussians)) {
            Ok(()) => {
                self.submap_centre = Some((s.x, s.y));
                if !self.road_from_map {
                    self.road = s.road;
                }
                tracing::info!(
                    "submap around ({:.1}, {:.1}) swapped in: {} Gaussians, {:.1} ms",
                    s.x,
                    s.y,
                    n,
                    t.elapsed().as_secs_f64() * 1e3
                );
                Ok(())
            }
            Err(e) => {
                tracing::warn!("submap swap failed: {e}");
                Err(())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_next_keyframe_leads_by_the_gap_to_the_frame_the_tracker_is_given_next() {
        let lead = |pace, dt, busy, keyframe_s, period| {
            let l = lead_to_next_frame(pace, dt, busy, keyframe_s, period);
            (
                (l.without * 1e6).round() / 1e6,
                (l.with * 1e6).round() / 1e6,
            )
        };
        // Every frame: the camera's gap, however long this frame and its keyframe took.
        assert_eq!(lead(Pace::EveryFrame, 0.1, 0.09, 0.2, 0.1), (0.1, 0.1));
        // Live at 10 Hz: this frame took 0.09 s, so without a keyframe the next is the
        // camera's next; with a 0.2 s keyframe the newest then is two frames on.
        assert_eq!(lead(Pace::Newest, 0.1, 0.09, 0.2, 0.1), (0.1, 0.2));
        // A frame that took 0.25 s: the newest is two frames on, never a fraction of one.
        assert_eq!(lead(Pace::Newest, 0.1, 0.25, 0.0, 0.1), (0.2, 0.2));
        // Before the period is known, this frame's gap stands in for it.
        assert_eq!(
            lead(Pace::Newest, 0.3, 0.02, 0.1, f64::INFINITY),
            (0.3, 0.3)
        );
        // The walk: the next frame held, a span on, while the walk is behind by more.
        assert_eq!(
            lead(Pace::Walk, 0.1, 4.0, 0.2, 0.1),
            (HOLD_SPAN_S, HOLD_SPAN_S)
        );
        assert_eq!(lead(Pace::Walk, 1.0, 0.1, 0.2, 0.1), (0.3, 0.3));
    }
}
