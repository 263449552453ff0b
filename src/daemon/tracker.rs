//! The tracker: the first frame relocalizes from the prior; after it each frame is refined
//! from a constant-velocity prediction on SE(3), and the measured pose is fused with the
//! prediction by the motion model ([`super::motion`]). A frame with too few inliers, too low an
//! NCC or too big a jump from the prediction fails; after `lost_after` failures in a row the
//! tracker searches around its prediction. Submaps around the moving pose are selected on
//! a streamer thread and swapped in between frames.

use std::sync::Arc;

use crossbeam::channel::{Receiver, Sender};

use nalgebra::Vector6;

use super::config::{SearchBox, TrackConfig};
use super::motion::Motion;
use super::{Frame, FrameTracker, TrackOutput, TrackStatus};
use crate::geom::pose::pose_delta;
use crate::geom::CameraToWorld;
use crate::loc::relocalize::{RefineLevel, RelocError, Relocalizer, Status};
use crate::map::road::RoadGrid;
use crate::map::{submap, TileSet};
use crate::splat::Gaussian;

// One state lives in the tracker, so the size costs nothing; boxing the filter's covariance
// would allocate in the frame loop, which must not.
#[allow(clippy::large_enum_variant)]
enum State {
    /// No pose yet, or the track was lost: search around `around` (at `at` seconds) carried
    /// on by the last known velocity to the frame's time (not its acceleration: coasting for
    /// up to `max_coast_s`, a braking estimate would stop the car or turn it back).
    Searching {
        around: CameraToWorld,
        at: f64,
        velocity: Option<Vector6<f64>>,
        first: bool,
    },
    /// `last` at `last_t`, moving at `motion` (none until a second pose).
    Tracking {
        last: CameraToWorld,
        last_t: f64,
        motion: Option<Motion>,
        failures: u32,
    },
}

/// A submap selected off the tracking thread, and its road.
struct ReadySubmap {
    x: f64,
    y: f64,
    gaussians: Vec<Gaussian>,
    road: RoadGrid,
}

/// The road under a submap, where the tracker holds its height to the road (else empty).
fn road_of(gaussians: &[Gaussian], held: bool) -> RoadGrid {
    if held {
        RoadGrid::from_gaussians(gaussians, crate::map::road::CELL_M)
    } else {
        RoadGrid::default()
    }
}

pub struct Tracker {
    reloc: Relocalizer,
    set: Arc<TileSet>,
    cfg: TrackConfig,
    state: State,
    submap_centre: Option<(f64, f64)>,
    requests: Sender<(f64, f64)>,
    ready: Receiver<ReadySubmap>,
    in_flight: bool,
    /// The road: the map's own grid when it has one, else the one under the current submap.
    road: RoadGrid,
    road_from_map: bool,
}

fn search_box(r: &mut Relocalizer, b: &SearchBox) {
    let s = r.search_config_mut();
    s.range_xy = b.range_m;
    s.step_xy = b.step_m;
    s.yaw_range_deg = b.yaw_range_deg;
    s.step_yaw_deg = b.step_yaw_deg;
}

impl Tracker {
    /// The streamer thread starts here; it selects submaps until the tracker is dropped.
    /// `reloc` should be double-buffered (`RelocConfig::double_buffered`): without a second
    /// GPU half the tracker keeps its first submap.
    pub fn new(
        mut reloc: Relocalizer,
        set: Arc<TileSet>,
        cfg: TrackConfig,
        prior: CameraToWorld,
    ) -> Tracker {
        reloc.refine_config_mut().min_inliers = cfg.min_inliers;
        let (req_tx, req_rx) = crossbeam::channel::bounded::<(f64, f64)>(1);
        let (ready_tx, ready_rx) = crossbeam::channel::bounded::<ReadySubmap>(1);
        let streamer_set = Arc::clone(&set);
        let radius = cfg.submap_radius;
        let capacity = reloc.config().max_gaussians;
        let held = cfg.motion.camera_height_m > 0.0;
        // A map baked with its road (from the range sensor) holds to that; an older map to
        // the road under each submap's Gaussians.
        let map_road = set.road().filter(|_| held).cloned();
        let road_from_map = map_road.is_some();
        let per_submap = held && !road_from_map;
        if road_from_map {
            tracing::info!("the camera's height is held to the map's road grid (road.bin)");
        } else if held {
            tracing::info!(
                "the map has no road grid: the camera's height is held to the road under each submap's Gaussians"
            );
        }
        // The first submap is the one the first search loads, around the prior.
        let c = prior.centre();
        let road = map_road.unwrap_or_else(|| {
            per_submap
                .then(|| submap::select(&set, c.x, c.y, radius, capacity).ok())
                .flatten()
                .map(|s| road_of(&s.gaussians, per_submap))
                .unwrap_or_default()
        });
        std::thread::Builder::new()
            .name("gsreloc-submaps".into())
            .spawn(move || {
                // Every request is answered (empty when nothing was found), so the tracker
                // can ask again.
                for (x, y) in req_rx {
                    let gaussians = match submap::select(&streamer_set, x, y, radius, capacity) {
                        Ok(s) => s.gaussians,
                        Err(e) => {
                            tracing::warn!("submap around ({x:.1}, {y:.1}): {e}");
                            Vec::new()
                        }
                    };
                    let road = road_of(&gaussians, per_submap);
                    let ready = ReadySubmap {
                        x,
                        y,
                        gaussians,
                        road,
                    };
                    if ready_tx.send(ready).is_err() {
                        break;
                    }
                }
            })
            .ok();
        Tracker {
            reloc,
            set,
            cfg,
            state: State::Searching {
                around: prior,
                at: f64::NAN,
                velocity: None,
                first: true,
            },
            submap_centre: None,
            requests: req_tx,
            ready: ready_rx,
            in_flight: false,
            road,
            road_from_map,
        }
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
            self.cfg.init_search
        } else {
            self.cfg.recover_search
        };
        search_box(&mut self.reloc, &b);
        let r = self.reloc.localize(&self.set, &frame.image, &around)?;
        let c = around.centre();
        self.submap_centre = Some((c.x, c.y));
        let mut out = match (r.status, r.camera_to_world()) {
            (Status::Success, Some(p)) => {
                self.state = State::Tracking {
                    last: p,
                    last_t: frame.timestamp,
                    motion: None,
                    failures: 0,
                };
                Self::output(frame, TrackStatus::Relocalizing, Some(p), String::new())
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

    fn refine(&mut self, frame: &Frame, level: RefineLevel) -> Result<TrackOutput, RelocError> {
        let State::Tracking {
            last,
            last_t,
            motion,
            failures,
        } = self.state
        else {
            unreachable!("refine is called while tracking")
        };
        let dt = frame.timestamp - last_t;
        // A clock that stands still, runs back or jumps further than coasting may go says
        // nothing about the motion: the velocity is learned again.
        let clock_ok = dt > 0.0 && dt <= self.cfg.max_coast_s;
        let motion = motion.filter(|_| clock_ok);
        // A velocity needs two poses; the first interval predicts standing still, with no
        // gating on it.
        let predicted = match &motion {
            Some(m) => self.cfg.motion.predict(&last, m, dt),
            None => last,
        };
        let has_velocity = motion.is_some();
        let s = self
            .reloc
            .track(&frame.image, &predicted, level, has_velocity)?;
        let mut reason = s.reason.clone();
        let model = self
            .cfg
            .motion
            .for_measurement(s.inliers, s.ncc as f64, s.step_scatter_m);
        let good = match s.pose {
            Some(p) => {
                let (dt_m, dr_deg) = pose_delta(&predicted, &p);
                // The raw measurement before the filter: what a corner that misleads the
                // refinement looks like (GSRELOC_LOG=gsreloc::daemon::tracker=debug).
                if tracing::enabled!(tracing::Level::DEBUG) {
                    let off = predicted.0.inverse().compose(&p.0).translation();
                    tracing::debug!(
                        t = frame.timestamp,
                        inliers = s.inliers,
                        ncc = s.ncc,
                        scatter = ?s.step_scatter_m,
                        "measured {:+.3} {:+.3} {:+.3} m from the prediction (camera x, y, z)",
                        off.x,
                        off.y,
                        off.z
                    );
                }
                if s.inliers < self.cfg.min_inliers {
                    reason = format!("{} inliers, fewer than {}", s.inliers, self.cfg.min_inliers);
                    None
                } else if s.ncc.is_nan() || (s.ncc as f64) < self.cfg.min_ncc {
                    reason = format!("NCC {:.3} below {}", s.ncc, self.cfg.min_ncc);
                    None
                } else if has_velocity
                    && (dt_m > self.cfg.max_jump_m || dr_deg > self.cfg.max_jump_deg)
                {
                    reason = format!("{dt_m:.2} m and {dr_deg:.1} degrees from the prediction");
                    None
                } else {
                    let c = p.centre();
                    Some(match self.road.height_at(c.x, c.y) {
                        Some(z) => model.held_to_road(&p, z),
                        None => p,
                    })
                }
            }
            None => None,
        };
        // With a velocity the prediction carries information of its own: fuse the two.
        // Without one, the measurement is the pose and the first interval the velocity.
        let good = good.map(|p| match &motion {
            Some(m) => {
                let (p, m) = model.update(&predicted, m, &p, dt);
                (p, Some(m))
            }
            None => {
                let first = clock_ok
                    .then(|| model.start(self.cfg.motion.first_velocity(&last, &p, dt), dt));
                (p, first)
            }
        });
        let (status, pose) = match good {
            Some((p, m)) => {
                self.state = State::Tracking {
                    last: p,
                    last_t: frame.timestamp,
                    motion: m,
                    failures: 0,
                };
                reason.clear();
                (TrackStatus::Tracking, p)
            }
            None => {
                let failures = failures + 1;
                self.state = if failures >= self.cfg.lost_after {
                    State::Searching {
                        around: predicted,
                        at: frame.timestamp,
                        velocity: motion.map(|m| m.velocity),
                        first: false,
                    }
                } else {
                    State::Tracking {
                        last: predicted,
                        last_t: frame.timestamp,
                        motion: motion.map(|m| self.cfg.motion.coasted(&m, dt)),
                        failures,
                    }
                };
                (TrackStatus::Lost, predicted)
            }
        };
        let mut out = Self::output(frame, status, Some(pose), reason);
        out.inliers = s.inliers;
        out.matches = s.matches;
        out.ncc = s.ncc;
        out.iterations = s.iterations;
        out.position_spread_m = s.position_spread_m;
        Ok(out)
    }

    /// Asks the streamer for the submap around `pose` when it has moved far enough.
    fn maybe_request(&mut self, pose: &CameraToWorld) {
        let c = pose.centre();
        let far = match self.submap_centre {
            Some((x, y)) => {
                ((c.x - x).powi(2) + (c.y - y).powi(2)).sqrt() > self.cfg.reselect_distance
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

    fn track(&mut self, frame: &Frame, level: RefineLevel) -> TrackOutput {
        let result = match self.state {
            State::Searching {
                around,
                at,
                velocity,
                first,
            } => {
                let dt = (frame.timestamp - at).clamp(0.0, self.cfg.max_coast_s);
                let centre = match &velocity {
                    Some(v) if dt.is_finite() => {
                        self.cfg.motion.predict(&around, &Motion::steady(*v), dt)
                    }
                    _ => around,
                };
                self.search(frame, centre, first)
            }
            State::Tracking { .. } => self.refine(frame, level),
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

    fn between_frames(&mut self) -> bool {
        let Ok(s) = self.ready.try_recv() else {
            return false;
        };
        self.in_flight = false;
        if s.gaussians.is_empty() {
            tracing::warn!(
                "no map within {} m of ({:.1}, {:.1})",
                self.cfg.submap_radius,
                s.x,
                s.y
            );
            return false;
        }
        let t = std::time::Instant::now();
        match self.reloc.swap_in_submap(&s.gaussians) {
            Ok(()) => {
                self.submap_centre = Some((s.x, s.y));
                if !self.road_from_map {
                    self.road = s.road;
                }
                tracing::info!(
                    "submap around ({:.1}, {:.1}) swapped in: {} Gaussians, {:.1} ms",
                    s.x,
                    s.y,
                    s.gaussians.len(),
                    t.elapsed().as_secs_f64() * 1e3
                );
                true
            }
            Err(e) => {
                tracing::warn!("submap swap failed: {e}");
                false
            }
        }
    }
}
