//! Keyframes: renders of the map that tracked frames are matched against, so that a tracked
//! frame's own path renders nothing. A keyframe is made once, off the frame's path (by the
//! tracker's keyframe worker, at the pose predicted for the frames it will serve), and
//! serves every frame until the trigger says the view has moved away from it.

#[cfg(feature = "opencv")]
pub(crate) use maker::render;
#[cfg(feature = "opencv")]
pub use maker::KeyframeMaker;

use crate::features::Features;
use crate::geom::pose::pose_delta;
use crate::geom::{CameraToWorld, PinholeCamera};

/// A render of the map at `pose` through `cam` (the map camera at 1/`downsample`), with
/// what tracking needs of it: its luma and depth for the photometric alignment, its depth
/// and alpha to lift its keypoints, and its features.
pub struct Keyframe {
    pub id: u64,
    pub pose: CameraToWorld,
    pub downsample: u32,
    pub cam: PinholeCamera,
    pub luma: Vec<f32>,
    /// The render's accumulated depth (sum of z alpha T) and alpha.
    pub depth: Vec<f32>,
    pub alpha: Vec<f32>,
    /// Per-pixel depth for the photometric alignment: 0 where it is not to be trusted.
    pub align_depth: Vec<f32>,
    pub features: Features,
    /// The inliers of the first frame tracked against it: the trigger's reference.
    pub first_inliers: Option<usize>,
}

/// Where a frame stands from the keyframe it was tracked against.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct KeyframeUse {
    pub id: u64,
    pub distance_m: f64,
    pub angle_deg: f64,
}

impl Keyframe {
    pub fn used_from(&self, pose: &CameraToWorld) -> KeyframeUse {
        let (distance_m, angle_deg) = pose_delta(&self.pose, pose);
        KeyframeUse {
            id: self.id,
            distance_m,
            angle_deg,
        }
    }

    /// NCC between the frame's `luma` (at this keyframe's size) and the keyframe's image
    /// seen from `pose`: each keyframe pixel whose depth the alignment trusts, lifted and
    /// moved into the frame, against the frame's pixel it lands on. Comparing the two
    /// images as they are would score the view's own change (a turn moves a 1408-wide
    /// image 55 px a degree) instead of the pose. 0 when under a tenth of the keyframe's
    /// pixels land on the frame.
    pub fn ncc_at(&self, pose: &CameraToWorld, luma: &[f32]) -> f32 {
        let (w, h) = (self.cam.width, self.cam.height);
        let to_frame = pose.inverse().0.compose(&self.pose.0);
        let (mut ours, mut theirs) = (Vec::new(), Vec::new());
        // Every other pixel each way: the score is a mean over tens of thousands of pixels.
        for j in (0..h).step_by(2) {
            for i in (0..w).step_by(2) {
                let k = (j * w + i) as usize;
                let z = self.align_depth[k];
                if z <= 0.0 {
                    continue;
                }
                let p = self
                    .cam
                    .unproject(&PinholeCamera::pixel_centre(i, j), z as f64);
                let Some(uv) = self.cam.project(&to_frame.transform_point(&p)) else {
                    continue;
                };
                if !self.cam.contains(&uv) {
                    continue;
                }
                ours.push(self.luma[k]);
                theirs.push(luma[uv.y as usize * w as usize + uv.x as usize]);
            }
        }
        if ours.len() * 40 < (w * h) as usize {
            return 0.0;
        }
        super::ncc::ncc_one(&theirs, &ours)
    }
}

/// When a new keyframe is due: the pose predicted for the next frame is this far from the
/// keyframe, or the last frame's PnP inliers have fallen to this fraction of the keyframe's
/// first frame's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframeTrigger {
    pub max_distance_m: f64,
    pub max_angle_deg: f64,
    pub min_inlier_fraction: f64,
}

impl Default for KeyframeTrigger {
    fn default() -> Self {
        // Measured on the revisit drive (docs/tracker.md, "Keyframes"): against a keyframe
        // 1.7 m behind, a frame keeps 70% of the inliers it has at the keyframe's pose, at
        // 3.3 m 45%, and its error grows (0.054, 0.058, 0.068 m RMS at 0, 1.7, 3.3 m).
        KeyframeTrigger {
            max_distance_m: 2.5,
            max_angle_deg: 10.0,
            min_inlier_fraction: 0.5,
        }
    }
}

impl KeyframeTrigger {
    /// Why a new keyframe is due for a frame predicted at `pose`, after one tracked with
    /// `inliers` (None: the keyframe still serves).
    pub fn due(&self, kf: &Keyframe, pose: &CameraToWorld, inliers: usize) -> Option<String> {
        self.too_far(kf, pose).or_else(|| match kf.first_inliers {
            Some(first) if (inliers as f64) < self.min_inlier_fraction * first as f64 => {
                Some(format!(
                    "{inliers} inliers against keyframe {}'s first {first}",
                    kf.id
                ))
            }
            _ => None,
        })
    }

    /// Why `kf` is too far from a frame at `pose` to serve it (None: near enough).
    pub fn too_far(&self, kf: &Keyframe, pose: &CameraToWorld) -> Option<String> {
        let u = kf.used_from(pose);
        if u.distance_m > self.max_distance_m {
            return Some(format!("{:.2} m from keyframe {}", u.distance_m, kf.id));
        }
        if u.angle_deg > self.max_angle_deg {
            return Some(format!(
                "{:.1} degrees from keyframe {}",
                u.angle_deg, kf.id
            ));
        }
        None
    }
}

/// Making keyframes (the renderer and the relocalizer's settings: built with OpenCV).
#[cfg(feature = "opencv")]
mod maker {
    use super::Keyframe;
    use crate::features::FeatureExtractor;
    use crate::geom::{CameraToWorld, PinholeCamera};
    use crate::gpu::{Arena, Gpu};
    use crate::loc::relocalize::{align_depth, RelocConfig, RelocError};
    use crate::splat::gpu::{GpuSplatter, SplatCapacities};
    use crate::splat::Gaussian;

    /// A keyframe at `pose` at 1/`downsample` of the map camera `map_cam`: one render on
    /// `splat`, its features, and the depth the alignment trusts in it.
    pub(crate) fn render(
        splat: &mut GpuSplatter,
        features: &mut dyn FeatureExtractor,
        cfg: &RelocConfig,
        map_cam: &PinholeCamera,
        id: u64,
        pose: &CameraToWorld,
        downsample: u32,
    ) -> Result<Keyframe, RelocError> {
        let cam = map_cam.box_filtered(downsample.max(1));
        splat.render(&cam, &[pose.inverse()])?;
        let img = splat.read_view(0)?;
        let features = features.extract(&img.gray_over(cfg.background))?;
        let align_depth = align_depth(cfg, &cam, pose, &img.depth, &img.alpha);
        Ok(Keyframe {
            id,
            pose: *pose,
            downsample: downsample.max(1),
            cam,
            luma: img.luma_over(cfg.background),
            depth: img.depth,
            alpha: img.alpha,
            align_depth,
            features,
            first_inliers: None,
        })
    }

    /// Keyframes made apart from the relocalizer: a renderer of their own (its arena, its
    /// stream, one view at the map camera's size), a feature extractor of their own, and a copy
    /// of the submap the relocalizer renders. So a keyframe can be made on another thread while
    /// the relocalizer's renderer, matcher and extractor serve the live path.
    pub struct KeyframeMaker {
        cam: PinholeCamera,
        cfg: RelocConfig,
        splat: GpuSplatter,
        features: Box<dyn FeatureExtractor>,
        _arena: Arena,
    }

    impl KeyframeMaker {
        /// Room for `cfg.max_gaussians` and one view of `cam` (the map camera).
        pub fn new(
            gpu: &Gpu,
            cam: PinholeCamera,
            cfg: RelocConfig,
            features: Box<dyn FeatureExtractor>,
        ) -> Result<KeyframeMaker, RelocError> {
            let caps = SplatCapacities::single_view(cfg.max_gaussians, cam.width, cam.height);
            let arena = Arena::new(gpu, caps.arena(0))?;
            let splat = GpuSplatter::new(gpu, &arena, caps)?;
            Ok(KeyframeMaker {
                cam,
                cfg,
                splat,
                features,
                _arena: arena,
            })
        }

        /// The submap keyframes are rendered from from now on.
        pub fn load(&mut self, gaussians: &[Gaussian]) -> Result<(), RelocError> {
            Ok(self.splat.upload_gaussians(gaussians)?)
        }

        /// A keyframe at `pose` at 1/`downsample` of the map camera.
        pub fn make(
            &mut self,
            id: u64,
            pose: &CameraToWorld,
            downsample: u32,
        ) -> Result<Keyframe, RelocError> {
            render(
                &mut self.splat,
                self.features.as_mut(),
                &self.cfg,
                &self.cam,
                id,
                pose,
                downsample,
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Se3;
    use nalgebra::{Matrix3, Vector3};

    fn keyframe_at(x: f64, first_inliers: Option<usize>) -> Keyframe {
        let cam = PinholeCamera {
            width: 4,
            height: 4,
            fx: 2.0,
            fy: 2.0,
            cx: 2.0,
            cy: 2.0,
        };
        Keyframe {
            id: 7,
            pose: CameraToWorld(Se3::from_rt(Matrix3::identity(), Vector3::new(x, 0.0, 0.0))),
            downsample: 1,
            cam,
            luma: vec![0.0; 16],
            depth: vec![0.0; 16],
            alpha: vec![0.0; 16],
            align_depth: vec![0.0; 16],
            features: Features {
                keypoints: Vec::new(),
                dim: 0,
                descriptors: Vec::new(),
            },
            first_inliers,
        }
    }

    fn at(x: f64, yaw_deg: f64) -> CameraToWorld {
        let r = nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), yaw_deg.to_radians());
        CameraToWorld(Se3::from_rt(*r.matrix(), Vector3::new(x, 0.0, 0.0)))
    }

    /// A keyframe facing a textured wall 5 m ahead, and the frame's luma from a camera at
    /// `x` metres to its right: the same wall, moved.
    fn wall_and_frame(x: f64) -> (Keyframe, Vec<f32>) {
        let cam = PinholeCamera {
            width: 64,
            height: 48,
            fx: 40.0,
            fy: 40.0,
            cx: 32.0,
            cy: 24.0,
        };
        let wall = |wx: f64, wy: f64| ((wx * 7.0).sin() * (wy * 5.0).cos()) as f32;
        let seen_from = |x: f64| -> Vec<f32> {
            (0..48)
                .flat_map(|j| (0..64).map(move |i| (i, j)))
                .map(|(i, j)| {
                    let p = cam.unproject(&PinholeCamera::pixel_centre(i, j), 5.0);
                    wall(p.x + x, p.y)
                })
                .collect()
        };
        let mut kf = keyframe_at(0.0, None);
        kf.cam = cam;
        kf.luma = seen_from(0.0);
        kf.align_depth = vec![5.0; 64 * 48];
        (kf, seen_from(x))
    }

    #[test]
    fn the_keyframe_seen_from_the_true_pose_matches_the_frame_and_from_a_wrong_one_does_not() {
        let (kf, frame) = wall_and_frame(0.3);
        let truth = kf.ncc_at(&at(0.3, 0.0), &frame);
        let unmoved = kf.ncc_at(&at(0.0, 0.0), &frame);
        // Nearest-pixel sampling costs a little of a perfect 1.
        assert!(truth > 0.9, "NCC at the true pose {truth}");
        assert!(unmoved < 0.5, "NCC at the keyframe's own pose {unmoved}");
        // A keyframe with no trusted depth has nothing to compare.
        let mut blind = kf;
        blind.align_depth.fill(0.0);
        assert_eq!(blind.ncc_at(&at(0.3, 0.0), &frame), 0.0);
    }

    #[test]
    fn a_keyframe_is_due_past_the_distance_the_angle_or_the_inlier_fraction() {
        let t = KeyframeTrigger {
            max_distance_m: 1.0,
            max_angle_deg: 5.0,
            min_inlier_fraction: 0.5,
        };
        let kf = keyframe_at(0.0, Some(100));
        assert_eq!(t.due(&kf, &at(0.9, 4.0), 60), None);
        assert!(t
            .due(&kf, &at(1.1, 0.0), 100)
            .unwrap()
            .contains("m from keyframe 7"));
        assert!(t.due(&kf, &at(0.0, 6.0), 100).unwrap().contains("degrees"));
        assert!(t.due(&kf, &at(0.0, 0.0), 49).unwrap().contains("inliers"));
        // Before its first frame a keyframe has no inlier reference.
        assert_eq!(t.due(&keyframe_at(0.0, None), &at(0.0, 0.0), 1), None);
        let u = kf.used_from(&at(0.5, 3.0));
        assert!((u.distance_m - 0.5).abs() < 1e-12 && (u.angle_deg - 3.0).abs() < 1e-9);
    }
}
