//! Tracking against a keyframe: a frame's features matched to a render made earlier, PnP
//! once from the prediction and the photometric alignment to the keyframe's image. A
//! keyframe is made here (one render, on the relocalizer's renderer and submap) only when
//! the live path has none to track against; the keyframe worker makes the others.

use std::time::Instant;

use super::align::Reference;
use super::keyframe::Keyframe;
use super::refine::{lift, pnp_step_from, Lifted};
use super::relocalize::{box_gray, to_f32, RelocError, Relocalizer, Report};
use crate::data::image::RgbImage;
use crate::features::matching::Match;
use crate::features::Features;
use crate::geom::pose::pose_delta;
use crate::geom::{CameraToWorld, PinholeCamera};

/// Tracking starts close to the truth, so a true match lands near where the prediction puts
/// the keyframe's point: matches further than this fraction of the image width from it are
/// dropped before PnP (guided matching; the relocalizer's refinement keeps all).
pub const TRACK_MAX_SHIFT: f32 = 0.04;

/// One frame tracked against a keyframe: its pose, and what it saw.
#[derive(Debug, Clone)]
pub struct TrackStep {
    pub pose: Option<CameraToWorld>,
    /// NCC of the keyframe's image seen from the measured pose against the frame
    /// ([`Keyframe::ncc_at`]).
    pub ncc: f32,
    pub matches: usize,
    pub inliers: usize,
    pub iterations: u32,
    /// As in [`Report::position_spread_m`].
    pub position_spread_m: Option<[f64; 3]>,
    /// As in [`Report::pose_covariance`].
    pub pose_covariance: Option<nalgebra::Matrix6<f64>>,
    /// Why it failed (empty when it converged).
    pub reason: String,
}

impl Relocalizer {
    /// A keyframe at `pose` at 1/`downsample` of the map camera, rendered by this
    /// relocalizer (on the live path: none was there to track against).
    pub fn make_keyframe(
        &mut self,
        id: u64,
        pose: &CameraToWorld,
        downsample: u32,
    ) -> Result<Keyframe, RelocError> {
        self.renders += 1;
        super::keyframe::render(
            &mut self.splat,
            self.features.as_mut(),
            &self.cfg,
            &self.cam,
            id,
            pose,
            downsample,
        )
    }

    /// Tracking against a keyframe, rendering nothing: the query's features matched to the
    /// keyframe's (with `guided`, only those within [`TRACK_MAX_SHIFT`] of where the
    /// prediction puts the keyframe's point), one PnP from the prediction, and the
    /// photometric alignment to the keyframe's image when it is on. The query must have the
    /// map camera's size.
    pub fn track_keyframe(
        &mut self,
        query: &RgbImage,
        predicted: &CameraToWorld,
        kf: &Keyframe,
        guided: bool,
    ) -> Result<TrackStep, RelocError> {
        self.check_size(query)?;
        let t0 = Instant::now();
        let small = box_gray(query, kf.downsample);
        let luma = to_f32(&small);
        let features = self.features.extract(&small)?;
        let t_features = t0.elapsed().as_secs_f64();
        let all =
            self.matcher
                .match_mutual(&features, &kf.features, self.features.min_similarity())?;
        let t_match = t0.elapsed().as_secs_f64();
        let lifted = Lifted {
            pose: &kf.pose,
            depth: &kf.depth,
            alpha: &kf.alpha,
            features: &kf.features,
        };
        let mut report = Report::failed();
        // Guided, only the matches near where the prediction puts the keyframe's points.
        let gated = guided.then(|| {
            let gate = (TRACK_MAX_SHIFT * small.width as f32) as f64;
            self.gated(&all, &features, &lifted, &kf.cam, predicted, gate)
        });
        let cfg = &self.cfg.refine;
        let mut solve = |m: &[Match]| {
            self.evidence.clear();
            let step = pnp_step_from(
                &kf.cam,
                &lifted,
                predicted,
                &features,
                m,
                cfg,
                &mut self.evidence,
            );
            (m.len(), step)
        };
        // A prediction that has fallen behind the motion (a turn's first frames: the yaw
        // rate steps from 0 to 38 degrees a second on the revisit drive) puts the true
        // matches outside the gate; then PnP's RANSAC gets every match, as the first frame
        // after a relocalization does.
        let (matches, step) = match gated {
            Some(m) => match solve(&m) {
                (n, Ok(s)) if s.inliers >= cfg.min_inliers => (n, Ok(s)),
                _ => solve(&all),
            },
            None => solve(&all),
        };
        report.matches = matches;
        report.iterations = 1;
        let t_pnp = t0.elapsed().as_secs_f64();
        let pose = match step {
            Ok(step) => {
                report.inliers = step.inliers;
                report.set_covariance(step.covariance);
                // How far the pose may be from the prediction is the tracker's to judge (its
                // filter's gate grows with the prediction's covariance over the interval; a
                // fixed 15 degrees rejected the turn's exit at 10 Hz, 0.5 s after the last
                // frame, 17.9 degrees on).
                let mut pose = step.pose;
                if self.cfg.align.renders > 0 {
                    let reference = Reference {
                        cam: kf.cam,
                        luma: &kf.luma,
                        depth: &kf.align_depth,
                    };
                    if let Some(a) = self.align_to(&reference, &kf.pose, &pose, &luma, &mut report)
                    {
                        // Which of the two moved the pose, and how far (GSRELOC_LOG=...=debug;
                        // not worked out on the live path otherwise).
                        if tracing::enabled!(tracing::Level::DEBUG) {
                            let (pnp, aligned) =
                                (pose_delta(predicted, &pose), pose_delta(predicted, &a));
                            tracing::debug!(
                                "PnP {:.3} m {:.2} deg from the prediction, the alignment {:.3} m {:.2} deg",
                                pnp.0,
                                pnp.1,
                                aligned.0,
                                aligned.1
                            );
                        }
                        pose = a;
                    }
                }
                Some(pose)
            }
            Err(e) => {
                report.reason = e.to_string();
                None
            }
        };
        // Where the live path's time goes (GSRELOC_LOG=gsreloc::loc=debug).
        let ms = |a: f64, b: f64| (b - a) * 1e3;
        tracing::debug!(
            "live path: features {:.0} ms, match {:.0} ms, PnP {:.0} ms, alignment {:.0} ms",
            ms(0.0, t_features),
            ms(t_features, t_match),
            ms(t_match, t_pnp),
            ms(t_pnp, t0.elapsed().as_secs_f64())
        );
        // The keyframe seen from the measured pose against the frame (NaN without a pose).
        let ncc = pose.map_or(f32::NAN, |p| kf.ncc_at(&p, &luma));
        Ok(TrackStep {
            pose,
            ncc,
            matches: report.matches,
            inliers: report.inliers,
            iterations: report.iterations,
            position_spread_m: report.position_spread_m,
            pose_covariance: report.pose_covariance,
            reason: report.reason,
        })
    }

    /// The matches whose keyframe point, lifted by its depth and seen from `estimate` (the
    /// prediction), lands within `gate` pixels of its query keypoint.
    fn gated(
        &self,
        all: &[Match],
        query: &Features,
        kf: &Lifted,
        cam: &PinholeCamera,
        estimate: &CameraToWorld,
        gate: f64,
    ) -> Vec<Match> {
        let to_estimate = estimate.inverse().0.compose(&kf.pose.0);
        let cfg = &self.cfg.refine;
        all.iter()
            .filter(|m| {
                let q = query.keypoints[m.a as usize];
                lift(cam, kf, m.b as usize, cfg)
                    .and_then(|p| cam.project(&to_estimate.transform_point(&p)))
                    .is_some_and(|uv| (uv.x - q.x as f64).hypot(uv.y - q.y as f64) <= gate)
            })
            .copied()
            .collect()
    }
}
