//! Refinement: features on the query and on the render at the current estimate, matched;
//! the render's keypoints lifted to 3D with the rendered depth (low alpha and depth edges
//! rejected); PnP with RANSAC, then Levenberg-Marquardt on the inliers (OpenCV); render at
//! the new pose and repeat until the update is below the stopping thresholds.
//!
//! The 3D points are expressed in the frame of the current render's camera, so PnP solves
//! for the small motion from the render to the query and world coordinates of hundreds of
//! metres never enter the solver.
//!
//! Each step's pose is noisy: a render blurred by the map moves its keypoints and its depth,
//! and one step's inliers pin the camera along its axis to a decimetre or so. The inliers of
//! every step are kept as [`Evidence`] (world points against query pixels), and the final pose
//! is one solve over all of them ([`pnp_joint`]), which averages the renders' errors.

use nalgebra::{Matrix2x3, Matrix3, Matrix6, Vector3};
use opencv::calib3d;
use opencv::core::{Mat, Point2d, Point3d, TermCriteria, TermCriteria_Type, Vector};
use opencv::prelude::*;

use crate::features::matching::Match;
use crate::features::Features;
use crate::geom::{CameraToWorld, PinholeCamera, Se3, WorldToCamera};

#[derive(Debug, Clone)]
pub struct RefineConfig {
    pub max_iterations: u32,
    /// Stop when an update moves the camera less than this (metres, degrees).
    pub stop_translation: f64,
    pub stop_rotation_deg: f64,
    /// Rendered pixels with less alpha than this carry no reliable depth.
    pub min_alpha: f32,
    /// A pixel whose 3x3 neighbourhood spans more than this relative depth sits on an edge.
    pub max_depth_jump: f32,
    /// RANSAC inlier threshold in pixels of the render.
    pub ransac_px: f32,
    /// The joint solve over every step's inliers keeps those within this (pixels). Tighter
    /// than RANSAC's: a step's inliers are judged from a start up to a prior's error away,
    /// where the render's depth errors move them, while the joint solve starts at the
    /// converged pose, where a correspondence 2-3 pixels off is a wrong one.
    pub joint_px: f32,
    pub ransac_iterations: i32,
    /// Fewer inliers than this is a failure.
    pub min_inliers: usize,
    /// A refinement that ends farther than this from where it started (metres, degrees) has
    /// locked onto something else: a failure, not a pose. Along a street NCC hardly changes
    /// over a few metres, so the search's best candidate at the right yaw can be 4 m from
    /// the truth (3 m, as before, failed such refinements); the flipped poses RANSAC's refit
    /// slid to lay tens of metres away.
    pub max_shift: f64,
    pub max_turn_deg: f64,
    /// The joint solve keeps the steps whose render was made within this (metres) of where
    /// the steps ended. A relocalization's refinement that kept fewer than two and ended
    /// farther than this from its candidate runs once more from there, with fresh evidence.
    pub repeat_beyond: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            max_iterations: 6,
            stop_translation: 0.01,
            stop_rotation_deg: 0.05,
            min_alpha: 0.6,
            max_depth_jump: 0.15,
            ransac_px: 3.0,
            joint_px: 1.5,
            ransac_iterations: 500,
            min_inliers: 30,
            max_shift: 6.0,
            max_turn_deg: 15.0,
            repeat_beyond: 0.5,
        }
    }
}

/// Query pixels (OpenCV's convention, pixel centres at integers) against the world points
/// that the renders put behind them: the inliers of every step of one refinement.
#[derive(Debug, Default, Clone)]
pub struct Evidence {
    world: Vec<Vector3<f64>>,
    image: Vec<Point2d>,
    /// Each step's camera centre (world).
    centres: Vec<Vector3<f64>>,
    /// Each step's first correspondence, and the centre of the render it matched.
    firsts: Vec<usize>,
    rendered_at: Vec<Vector3<f64>>,
}

impl Evidence {
    pub fn clear(&mut self) {
        self.world.clear();
        self.image.clear();
        self.centres.clear();
        self.firsts.clear();
        self.rendered_at.clear();
    }

    /// Keeps only the steps whose render was made within `radius` (metres) of `pose`'s
    /// centre, and returns how many are left. A step from a render metres away matched a view
    /// of another place; its inliers agree with its own pose, not the one a refinement ends
    /// at, and the joint solve would weigh them like the rest.
    pub fn keep_rendered_within(&mut self, pose: &CameraToWorld, radius: f64) -> usize {
        let centre = pose.centre();
        let steps = self.firsts.len();
        let (mut world, mut image) = (Vec::new(), Vec::new());
        let (mut centres, mut firsts, mut rendered_at) = (Vec::new(), Vec::new(), Vec::new());
        for s in 0..steps {
            if (self.rendered_at[s] - centre).norm() > radius {
                continue;
            }
            let end = self.firsts.get(s + 1).copied().unwrap_or(self.world.len());
            firsts.push(world.len());
            world.extend_from_slice(&self.world[self.firsts[s]..end]);
            image.extend_from_slice(&self.image[self.firsts[s]..end]);
            centres.push(self.centres[s]);
            rendered_at.push(self.rendered_at[s]);
        }
        *self = Evidence {
            world,
            image,
            centres,
            firsts,
            rendered_at,
        };
        self.firsts.len()
    }

    /// How far the steps' poses scatter about `pose` (RMS metres along its camera's x, y
    /// and z), when there were two or more. Each step rendered the map from another pose
    /// and read its own matches and depths, so where the map misleads (a blurred near
    /// field, texture seen from 3.5 m aside) they disagree by as much as it misleads: a
    /// frame's measure of its map error, which the fit's residuals do not see.
    pub fn step_scatter(&self, pose: &CameraToWorld) -> Option<Vector3<f64>> {
        if self.centres.len() < 2 {
            return None;
        }
        // A step's centre in the camera at `pose` is its offset along that camera's axes.
        let w2c = pose.inverse();
        let sq = self
            .centres
            .iter()
            .map(|p| {
                let d = w2c.world_to_camera_point(p);
                d.component_mul(&d)
            })
            .sum::<Vector3<f64>>();
        Some(sq.map(|v| (v / self.centres.len() as f64).sqrt()))
    }

    pub fn len(&self) -> usize {
        self.world.len()
    }

    pub fn is_empty(&self) -> bool {
        self.world.is_empty()
    }
}

/// What one PnP step found.
#[derive(Debug, Clone, Copy)]
pub struct PnpStep {
    pub pose: CameraToWorld,
    pub matches: usize,
    /// Matches with a usable rendered depth.
    pub lifted: usize,
    pub inliers: usize,
    /// The covariance of the pose in its own camera's axes: see [`pose_covariance`].
    pub covariance: Option<Matrix6<f64>>,
}

/// What the solve over every step's evidence found.
#[derive(Debug, Clone, Copy)]
pub struct Joint {
    pub pose: CameraToWorld,
    /// Correspondences it reprojects within `joint_px`.
    pub agree: usize,
    /// The covariance of its pose in its own camera's axes: see [`pose_covariance`].
    pub covariance: Option<Matrix6<f64>>,
    /// How far the steps' poses scatter about it: see [`Evidence::step_scatter`].
    pub scatter: Option<Vector3<f64>>,
}

#[derive(Debug, thiserror::Error)]
pub enum RefineError {
    #[error("too few correspondences: {lifted} of {matches} matches have a rendered depth (PnP needs {needed})")]
    TooFew {
        matches: usize,
        lifted: usize,
        needed: usize,
    },
    #[error("PnP found {inliers} inliers, fewer than the {needed} required")]
    TooFewInliers { inliers: usize, needed: usize },
    #[error("PnP's final pose agrees with {agree} of the {inliers} RANSAC inliers, fewer than the {needed} required")]
    Inconsistent {
        agree: usize,
        inliers: usize,
        needed: usize,
    },
    #[error("OpenCV: {0}")]
    OpenCv(String),
}

fn cv(e: opencv::Error) -> RefineError {
    RefineError::OpenCv(e.to_string())
}

/// The rendered depth at a pixel, or `None` where alpha is low or the depth jumps.
pub fn depth_at(
    depth: &[f32],
    alpha: &[f32],
    width: u32,
    height: u32,
    x: f32,
    y: f32,
    cfg: &RefineConfig,
) -> Option<f32> {
    let (u, v) = (x.floor() as i64, y.floor() as i64);
    if u < 1 || v < 1 || u >= width as i64 - 1 || v >= height as i64 - 1 {
        return None;
    }
    let at = |uu: i64, vv: i64| {
        let k = (vv * width as i64 + uu) as usize;
        (alpha[k], depth[k] / alpha[k].max(1e-6))
    };
    let (a, z) = at(u, v);
    if a < cfg.min_alpha || z <= 0.0 {
        return None;
    }
    let (mut lo, mut hi) = (z, z);
    for dv in -1..=1 {
        for du in -1..=1 {
            let (an, zn) = at(u + du, v + dv);
            if an < cfg.min_alpha {
                return None;
            }
            lo = lo.min(zn);
            hi = hi.max(zn);
        }
    }
    ((hi - lo) <= cfg.max_depth_jump * z).then_some(z)
}

/// One PnP step: `matches` pair query keypoints (`a`) with render keypoints (`b`); the render
/// is of `render_pose` through `cam` with its depth and alpha. The step's inliers are added
/// to `evidence`.
#[allow(clippy::too_many_arguments)]
pub fn pnp_step(
    cam: &PinholeCamera,
    render_pose: &CameraToWorld,
    depth: &[f32],
    alpha: &[f32],
    query: &Features,
    render: &Features,
    matches: &[Match],
    cfg: &RefineConfig,
    evidence: &mut Evidence,
) -> Result<PnpStep, RefineError> {
    let lifted = Lifted {
        pose: render_pose,
        depth,
        alpha,
        features: render,
    };
    pnp_step_from(cam, &lifted, render_pose, query, matches, cfg, evidence)
}

/// A render whose keypoints PnP lifts by its depth: a keyframe, or the render of a
/// refinement step.
pub struct Lifted<'a> {
    pub pose: &'a CameraToWorld,
    pub depth: &'a [f32],
    pub alpha: &'a [f32],
    pub features: &'a Features,
}

/// [`pnp_step`] against a render at another pose than PnP's start: the lifted points are
/// moved into the camera at `start` (a keyframe's points into the frame's predicted camera),
/// so that the motion PnP solves from the identity stays small.
pub fn pnp_step_from(
    cam: &PinholeCamera,
    render: &Lifted,
    start: &CameraToWorld,
    query: &Features,
    matches: &[Match],
    cfg: &RefineConfig,
    evidence: &mut Evidence,
) -> Result<PnpStep, RefineError> {
    let start_from_render = start.inverse().0.compose(&render.pose.0);
    let mut object = Vector::<Point3d>::new();
    let mut image = Vector::<Point2d>::new();
    for m in matches {
        let Some(p) = lift(cam, render, m.b as usize, cfg) else {
            continue;
        };
        let p = start_from_render.transform_point(&p);
        object.push(Point3d::new(p.x, p.y, p.z));
        let q = query.keypoints[m.a as usize];
        // OpenCV's pixel centres are at integers.
        image.push(Point2d::new(q.x as f64 - 0.5, q.y as f64 - 0.5));
    }
    let needed = cfg.min_inliers.max(6);
    if object.len() < needed {
        return Err(RefineError::TooFew {
            matches: matches.len(),
            lifted: object.len(),
            needed,
        });
    }
    let solved = solve(cam, &object, &image, cfg)?;
    evidence.firsts.push(evidence.world.len());
    evidence.rendered_at.push(render.pose.centre());
    for (o, i) in solved.object.iter().zip(solved.image.iter()) {
        evidence
            .world
            .push(start.camera_to_world_point(&Vector3::new(o.x, o.y, o.z)));
        evidence.image.push(i);
    }
    let pose = render_motion(start, solved.r, solved.t);
    evidence.centres.push(pose.centre());
    Ok(PnpStep {
        pose,
        matches: matches.len(),
        lifted: object.len(),
        inliers: solved.object.len(),
        covariance: pose_covariance(cam, &solved.object, &solved.image, &solved.r, &solved.t),
    })
}

/// Keypoint `k` of the render in the render's camera, where its depth can be trusted.
pub fn lift(
    cam: &PinholeCamera,
    render: &Lifted,
    k: usize,
    cfg: &RefineConfig,
) -> Option<Vector3<f64>> {
    let r = render.features.keypoints[k];
    let z = depth_at(
        render.depth,
        render.alpha,
        cam.width,
        cam.height,
        r.x,
        r.y,
        cfg,
    )?;
    Some(cam.unproject(&nalgebra::Vector2::new(r.x as f64, r.y as f64), z as f64))
}

/// A motion from the camera the points are expressed in to the query's, and the
/// correspondences that agree with it.
struct Solved {
    r: Matrix3<f64>,
    t: Vector3<f64>,
    object: Vector<Point3d>,
    image: Vector<Point2d>,
}

/// PnP with RANSAC from the identity (the motion to the query is small), then LM on the
/// inliers; too few inliers, or too few that the final motion reprojects, is a failure.
fn solve(
    cam: &PinholeCamera,
    object: &Vector<Point3d>,
    image: &Vector<Point2d>,
    cfg: &RefineConfig,
) -> Result<Solved, RefineError> {
    let needed = cfg.min_inliers.max(6);
    let kmat = opencv_k(cam)?;
    let (mut rvec, mut tvec) = (zero_vec()?, zero_vec()?);
    let mut inliers = Vector::<i32>::new();
    let found = calib3d::solve_pnp_ransac(
        object,
        image,
        &kmat,
        &Mat::default(),
        &mut rvec,
        &mut tvec,
        true,
        cfg.ransac_iterations,
        cfg.ransac_px,
        0.999,
        &mut inliers,
        calib3d::SOLVEPNP_ITERATIVE,
    )
    .map_err(cv)?;
    if !found || inliers.len() < needed {
        return Err(RefineError::TooFewInliers {
            inliers: inliers.len(),
            needed,
        });
    }
    let (mut obj_in, mut img_in) = (Vector::<Point3d>::new(), Vector::<Point2d>::new());
    for i in inliers.iter() {
        obj_in.push(object.get(i as usize).map_err(cv)?);
        img_in.push(image.get(i as usize).map_err(cv)?);
    }
    // RANSAC's inliers are those of its best minimal model; the iterative solve and LM on
    // them can still slide into another minimum (a flipped pose tens of metres away). The
    // identity is a second start. LM runs from both, and the final motion that itself
    // explains the most inliers is kept.
    let from_ransac = polish(&obj_in, &img_in, &kmat, rvec, tvec)?;
    let from_identity = polish(&obj_in, &img_in, &kmat, zero_vec()?, zero_vec()?)?;
    let agree_of = |(r, t): &(Matrix3<f64>, Vector3<f64>)| {
        agreeing(&obj_in, &img_in, cam, r, t, cfg.ransac_px as f64)
    };
    let (a1, a2) = (agree_of(&from_ransac), agree_of(&from_identity));
    let ((r, t), agree) = if a2 > a1 {
        (from_identity, a2)
    } else {
        (from_ransac, a1)
    };
    if agree < needed {
        return Err(RefineError::Inconsistent {
            agree,
            inliers: inliers.len(),
            needed,
        });
    }
    let (object, image) = reprojecting(&obj_in, &img_in, cam, &r, &t, cfg.ransac_px as f64);
    Ok(Solved {
        r,
        t,
        object,
        image,
    })
}

/// The query camera from the motion (`r`, `t`) that takes points in the frame of the camera
/// at `from` into the query's.
fn render_motion(from: &CameraToWorld, r: Matrix3<f64>, t: Vector3<f64>) -> CameraToWorld {
    // query <- render camera, then render camera <- world.
    let query_from_render = Se3::from_rt(r, t);
    WorldToCamera(query_from_render.compose(&from.inverse().0)).inverse()
}

/// One pose from all of `evidence`, in the frame of the camera at `pose` (the last step's
/// estimate): LM on every correspondence, then LM again on those within `joint_px` of
/// that. Each step has already dropped its own outliers; what is left are the renders'
/// disagreements, which the solve over all of them averages. (Trimming at twice RANSAC's
/// threshold tracked the demo map's revisit worse: APE 0.14 against 0.11 m over frames
/// 1000-1059; at half of it, 1.5 pixels, refinement ends closer: see the README.) Returns
/// the pose, how many correspondences it reprojects within `joint_px` and its spread.
pub fn pnp_joint(
    cam: &PinholeCamera,
    pose: &CameraToWorld,
    evidence: &Evidence,
    cfg: &RefineConfig,
) -> Result<Joint, RefineError> {
    let w2c = pose.inverse();
    let object: Vector<Point3d> = evidence
        .world
        .iter()
        .map(|p| {
            let c = w2c.world_to_camera_point(p);
            Point3d::new(c.x, c.y, c.z)
        })
        .collect();
    let image: Vector<Point2d> = evidence.image.iter().copied().collect();
    let needed = cfg.min_inliers.max(6);
    let inconsistent = |agree: usize| RefineError::Inconsistent {
        agree,
        inliers: evidence.len(),
        needed,
    };
    if object.len() < needed {
        return Err(inconsistent(object.len()));
    }
    let kmat = opencv_k(cam)?;
    let px = cfg.joint_px as f64;
    let (r, t) = polish(&object, &image, &kmat, zero_vec()?, zero_vec()?)?;
    let (object, image) = reprojecting(&object, &image, cam, &r, &t, px);
    if object.len() < needed {
        return Err(inconsistent(object.len()));
    }
    let (r, t) = polish(&object, &image, &kmat, zero_vec()?, zero_vec()?)?;
    let (object, image) = reprojecting(&object, &image, cam, &r, &t, px);
    let agree = object.len();
    if agree < needed {
        return Err(inconsistent(agree));
    }
    let joint = render_motion(pose, r, t);
    Ok(Joint {
        pose: joint,
        agree,
        covariance: pose_covariance(cam, &object, &image, &r, &t),
        scatter: evidence.step_scatter(&joint),
    })
}

/// The covariance of the query camera's pose, from the correspondences that the motion
/// (`r`, `t`) fits: `s^2 (J^T J)^-1`, J the reprojection's Jacobian in the camera's pose (a
/// right perturbation in the camera's own frame, translation first, as [`Se3::exp`] takes a
/// twist) and s^2 the residuals' variance. Far points pin the camera across its view far better than along
/// it, and a scene of one depth trades a sideways shift against a turn; this says how much
/// per axis. `None` where the geometry leaves a direction unconstrained.
pub fn pose_covariance(
    cam: &PinholeCamera,
    object: &Vector<Point3d>,
    image: &Vector<Point2d>,
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
) -> Option<Matrix6<f64>> {
    let mut info = Matrix6::<f64>::zeros();
    let mut sq = 0.0;
    let mut n = 0usize;
    for (o, i) in object.iter().zip(image.iter()) {
        let p = r * Vector3::new(o.x, o.y, o.z) + t;
        let uv = cam.project(&p)?;
        sq += (uv.x - 0.5 - i.x).powi(2) + (uv.y - 0.5 - i.y).powi(2);
        // The camera moved by (rho, phi) in its own frame sees p at p - rho - phi x p.
        let z = p.z;
        let a = Matrix2x3::new(
            cam.fx / z,
            0.0,
            -cam.fx * p.x / (z * z),
            0.0,
            cam.fy / z,
            -cam.fy * p.y / (z * z),
        );
        let mut j = nalgebra::Matrix2x6::<f64>::zeros();
        j.fixed_view_mut::<2, 3>(0, 0).copy_from(&(-a));
        j.fixed_view_mut::<2, 3>(0, 3)
            .copy_from(&(a * p.cross_matrix()));
        info += j.transpose() * j;
        n += 1;
    }
    if n < 4 {
        return None;
    }
    let variance = sq / (2 * n - 6) as f64;
    let cov = info.try_inverse()? * variance;
    let cov = (cov + cov.transpose()) * 0.5;
    (cov.iter().all(|v| v.is_finite()) && cov.cholesky().is_some()).then_some(cov)
}

/// The 1-sigma spread (metres) of a pose's position along its camera's x, y and z axes, from
/// its covariance ([`pose_covariance`]).
pub fn position_spread(cov: &Matrix6<f64>) -> Vector3<f64> {
    Vector3::from_fn(|k, _| cov[(k, k)].max(0.0).sqrt())
}

fn opencv_k(cam: &PinholeCamera) -> Result<Mat, RefineError> {
    let k = cam.to_opencv_k();
    Mat::from_slice_2d(&[
        [k[(0, 0)], k[(0, 1)], k[(0, 2)]],
        [k[(1, 0)], k[(1, 1)], k[(1, 2)]],
        [k[(2, 0)], k[(2, 1)], k[(2, 2)]],
    ])
    .map_err(cv)
}

fn zero_vec() -> Result<Mat, RefineError> {
    Mat::from_slice_2d(&[[0.0f64], [0.0], [0.0]]).map_err(cv)
}

/// Levenberg-Marquardt on the inliers from (`rvec`, `tvec`): the motion from the render's
/// camera to the query's as a rotation matrix and a translation.
fn polish(
    object: &Vector<Point3d>,
    image: &Vector<Point2d>,
    kmat: &Mat,
    mut rvec: Mat,
    mut tvec: Mat,
) -> Result<(Matrix3<f64>, Vector3<f64>), RefineError> {
    let criteria = TermCriteria::new(
        TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
        20,
        1e-10,
    )
    .map_err(cv)?;
    calib3d::solve_pnp_refine_lm(
        object,
        image,
        kmat,
        &Mat::default(),
        &mut rvec,
        &mut tvec,
        criteria,
    )
    .map_err(cv)?;
    let mut rmat = Mat::default();
    calib3d::rodrigues_def(&rvec, &mut rmat).map_err(cv)?;
    let mut r = Matrix3::zeros();
    for i in 0..3 {
        for j in 0..3 {
            r[(i, j)] = *rmat.at_2d::<f64>(i as i32, j as i32).map_err(cv)?;
        }
    }
    let t = Vector3::new(
        *tvec.at::<f64>(0).map_err(cv)?,
        *tvec.at::<f64>(1).map_err(cv)?,
        *tvec.at::<f64>(2).map_err(cv)?,
    );
    Ok((r, t))
}

/// The correspondences that the motion (`r`, `t`) reprojects within `px` pixels through
/// `cam` (the image points in OpenCV's convention, pixel centres at integers).
fn agreeing_pairs<'a>(
    object: &'a Vector<Point3d>,
    image: &'a Vector<Point2d>,
    cam: &'a PinholeCamera,
    r: &'a Matrix3<f64>,
    t: &'a Vector3<f64>,
    px: f64,
) -> impl Iterator<Item = (Point3d, Point2d)> + 'a {
    object
        .iter()
        .zip(image.iter())
        .filter(move |(o, i)| reprojects(cam, r, t, o, i, px))
}

/// How many of the correspondences the motion (`r`, `t`) reprojects within `px` pixels.
fn agreeing(
    object: &Vector<Point3d>,
    image: &Vector<Point2d>,
    cam: &PinholeCamera,
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    px: f64,
) -> usize {
    agreeing_pairs(object, image, cam, r, t, px).count()
}

/// The correspondences that the motion (`r`, `t`) reprojects within `px` pixels.
fn reprojecting(
    object: &Vector<Point3d>,
    image: &Vector<Point2d>,
    cam: &PinholeCamera,
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    px: f64,
) -> (Vector<Point3d>, Vector<Point2d>) {
    agreeing_pairs(object, image, cam, r, t, px).unzip()
}

/// Whether the motion (`r`, `t`) puts `o` in front of `cam` within `px` pixels of `i`.
fn reprojects(
    cam: &PinholeCamera,
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    o: &Point3d,
    i: &Point2d,
    px: f64,
) -> bool {
    cam.project(&(r * Vector3::new(o.x, o.y, o.z) + t))
        .is_some_and(|uv| (uv.x - 0.5 - i.x).hypot(uv.y - 0.5 - i.y) <= px)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Keypoint;
    use crate::geom::pose::pose_delta;
    use nalgebra::{Vector2, Vector6};
    use rand::{Rng, SeedableRng};

    #[test]
    fn agreement_counts_reprojections_in_front_within_the_threshold() {
        // OpenCV's principal point (50, 50) is this crate's (50.5, 50.5).
        let cam = PinholeCamera {
            fx: 100.0,
            fy: 100.0,
            cx: 50.5,
            cy: 50.5,
            width: 100,
            height: 100,
        };
        let object: Vector<Point3d> = [
            Point3d::new(0.0, 0.0, 2.0),
            Point3d::new(0.2, 0.0, 2.0),
            Point3d::new(0.0, 0.0, -2.0),
        ]
        .into_iter()
        .collect();
        // The first reprojects exactly, the second 4 px off; the third is behind the camera
        // although its projection through the origin would land on the first.
        let image: Vector<Point2d> = [
            Point2d::new(50.0, 50.0),
            Point2d::new(64.0, 50.0),
            Point2d::new(50.0, 50.0),
        ]
        .into_iter()
        .collect();
        let (r, t) = (Matrix3::identity(), Vector3::zeros());
        assert_eq!(agreeing(&object, &image, &cam, &r, &t, 3.0), 1);
        assert_eq!(agreeing(&object, &image, &cam, &r, &t, 5.0), 2);
    }

    fn vga() -> PinholeCamera {
        PinholeCamera {
            fx: 500.0,
            fy: 500.0,
            cx: 320.0,
            cy: 240.0,
            width: 640,
            height: 480,
        }
    }

    #[test]
    fn pnp_recovers_a_known_motion_from_exact_correspondences() {
        let cam = vga();
        let render_pose = CameraToWorld(Se3::exp(&Vector6::new(120.0, -40.0, 1.6, 0.3, -1.2, 0.4)));
        let motion = Se3::exp(&Vector6::new(0.12, -0.05, 0.2, 0.01, -0.03, 0.02));
        // The query camera: moved by `motion` in the render camera's frame.
        let query_pose = CameraToWorld(render_pose.0.compose(&motion));
        let n = 640 * 480;
        // A scene of two depths: left half at 4 m, right half at 9 m.
        let depth: Vec<f32> = (0..n)
            .map(|k| if k % 640 < 320 { 4.0 } else { 9.0 })
            .collect();
        let alpha = vec![1.0f32; n];
        let mut rng = rand_pcg::Pcg64::seed_from_u64(2);
        let (mut render, mut query, mut matches) =
            (Features::default(), Features::default(), Vec::new());
        for i in 0..200u32 {
            let (x, y) = (
                rng.random_range(10.0..630.0f32),
                rng.random_range(10.0..470.0f32),
            );
            let z = if x < 320.0 { 4.0 } else { 9.0 };
            let p_render = cam.unproject(&Vector2::new(x as f64, y as f64), z);
            let p_world = render_pose.camera_to_world_point(&p_render);
            let Some(uv) = cam.project(&query_pose.inverse().world_to_camera_point(&p_world))
            else {
                continue;
            };
            render.keypoints.push(Keypoint { x, y, score: 1.0 });
            query.keypoints.push(Keypoint {
                x: uv.x as f32,
                y: uv.y as f32,
                score: 1.0,
            });
            matches.push(Match {
                a: i,
                b: i,
                similarity: 1.0,
            });
            if matches.len() as u32 != i + 1 {
                break;
            }
        }
        let cfg = RefineConfig::default();
        let step = pnp_step(
            &cam,
            &render_pose,
            &depth,
            &alpha,
            &query,
            &render,
            &matches,
            &cfg,
            &mut Evidence::default(),
        )
        .unwrap();
        let (dt, dr) = pose_delta(&step.pose, &query_pose);
        assert!(step.inliers > 150, "{step:?}");
        assert!(dt < 2e-3 && dr < 0.02, "off by {dt} m, {dr} deg");
    }
    /// Evidence of `points` seen by the camera at `truth`, each point moved by `shift`.
    fn evidence_of(
        cam: &PinholeCamera,
        truth: &CameraToWorld,
        points: &[Vector3<f64>],
        shift: Vector3<f64>,
    ) -> Evidence {
        let mut e = Evidence::default();
        for p in points {
            let uv = cam
                .project(&truth.inverse().world_to_camera_point(p))
                .unwrap();
            e.world.push(p + shift);
            e.image.push(Point2d::new(uv.x - 0.5, uv.y - 0.5));
        }
        e
    }

    /// `n` world points in view of the camera at `truth`, 4-30 m away.
    fn scene_points(
        cam: &PinholeCamera,
        truth: &CameraToWorld,
        n: usize,
        seed: u64,
    ) -> Vec<Vector3<f64>> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let uv = Vector2::new(rng.random_range(20.0..620.0), rng.random_range(20.0..460.0));
                truth.camera_to_world_point(&cam.unproject(&uv, rng.random_range(4.0..30.0)))
            })
            .collect()
    }

    #[test]
    fn the_joint_solve_averages_renders_that_disagree_and_drops_outliers() {
        let cam = vga();
        let truth = CameraToWorld(Se3::exp(&Vector6::new(300.0, 80.0, 1.6, 0.2, -0.4, 1.1)));
        let points = scene_points(&cam, &truth, 150, 7);
        // Two renders whose points sit 3 cm to either side of the truth along world x.
        let shift = Vector3::new(0.03, 0.0, 0.0);
        let left = evidence_of(&cam, &truth, &points, shift);
        let mut both = left.clone();
        let right = evidence_of(&cam, &truth, &points, -shift);
        both.world.extend(right.world);
        both.image.extend(right.image);
        // And 20 whose query pixel is 8 px off, which the second round drops.
        for p in &points[..20] {
            let uv = cam
                .project(&truth.inverse().world_to_camera_point(p))
                .unwrap();
            both.world.push(*p);
            both.image.push(Point2d::new(uv.x - 0.5 + 8.0, uv.y - 0.5));
        }
        let start = CameraToWorld(truth.0.compose(&Se3::exp(&Vector6::new(
            0.2, -0.1, 0.3, 0.005, 0.01, -0.005,
        ))));
        // Trimmed at RANSAC's 3 px: renders 3 cm apart all agree within it.
        let cfg = RefineConfig {
            joint_px: 3.0,
            ..RefineConfig::default()
        };
        let alone = pnp_joint(&cam, &start, &left, &cfg).unwrap().pose;
        let Joint {
            pose: joint, agree, ..
        } = pnp_joint(&cam, &start, &both, &cfg).unwrap();
        let (dt_alone, _) = pose_delta(&alone, &truth);
        let (dt, dr) = pose_delta(&joint, &truth);
        assert!(
            dt_alone > 0.025,
            "one render alone is off by its shift: {dt_alone} m"
        );
        assert!(dt < 0.01 && dr < 0.05, "joint off by {dt} m, {dr} deg");
        // All but the 8 px ones agree.
        assert!((290..=300).contains(&agree), "{agree} agree of 320");
        let few = evidence_of(&cam, &truth, &points[..10], shift);
        assert!(matches!(
            pnp_joint(&cam, &start, &few, &cfg),
            Err(RefineError::Inconsistent { .. })
        ));
    }

    #[test]
    fn the_joint_solve_drops_what_ransac_let_through_at_its_wider_threshold() {
        let cam = vga();
        let truth = CameraToWorld(Se3::exp(&Vector6::new(-50.0, 20.0, 1.6, 0.1, 0.7, -0.2)));
        let points = scene_points(&cam, &truth, 200, 11);
        let mut e = evidence_of(&cam, &truth, &points, Vector3::zeros());
        // A third of the query pixels 2.5 px to the right: inside RANSAC's 3 px, so a step
        // keeps them, and all on one side, so they pull the pose.
        for i in (0..e.image.len()).step_by(3) {
            e.image[i].x += 2.5;
        }
        let start = CameraToWorld(truth.0.compose(&Se3::exp(&Vector6::new(
            0.05, 0.02, -0.05, 0.002, -0.003, 0.001,
        ))));
        let wide = RefineConfig {
            joint_px: 3.0,
            ..RefineConfig::default()
        };
        let tight = RefineConfig::default();
        assert_eq!(tight.joint_px, 1.5);
        let (wide, tight) = (
            pnp_joint(&cam, &start, &e, &wide).unwrap(),
            pnp_joint(&cam, &start, &e, &tight).unwrap(),
        );
        let (p_wide, agree_wide) = (wide.pose, wide.agree);
        let (p_tight, agree_tight) = (tight.pose, tight.agree);
        let (t_wide, r_wide) = pose_delta(&p_wide, &truth);
        let (dt, dr) = pose_delta(&p_tight, &truth);
        assert_eq!(agree_wide, 200, "all within 3 px of the pulled pose");
        assert!(
            r_wide > 0.05,
            "the wide trim is pulled: {t_wide} m, {r_wide} deg"
        );
        assert!(
            dr < r_wide / 3.0 && dt < 0.01,
            "tight trim off by {dt} m, {dr} deg"
        );
        // Exactly the 133 true ones (the pose measured 0.007 degrees off against 0.079).
        assert_eq!(agree_tight, 133);
    }

    /// The pixels of `points` (in the camera's frame) with Gaussian noise of `px`.
    fn noisy_pixels(
        cam: &PinholeCamera,
        points: &[Vector3<f64>],
        px: f64,
        rng: &mut impl Rng,
    ) -> Vector<Point2d> {
        use rand_distr::{Distribution, Normal};
        let noise = Normal::new(0.0, px).unwrap();
        points
            .iter()
            .map(|p| {
                let uv = cam.project(p).unwrap();
                Point2d::new(
                    uv.x - 0.5 + noise.sample(rng),
                    uv.y - 0.5 + noise.sample(rng),
                )
            })
            .collect()
    }

    /// The query camera's position (in its own axes) of `trials` solves, each of `points`
    /// (in the query camera's frame) seen through pixels with Gaussian noise of `px`.
    fn solved_positions(
        cam: &PinholeCamera,
        points: &[Vector3<f64>],
        px: f64,
        trials: usize,
    ) -> Vec<Vector3<f64>> {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let kmat = opencv_k(cam).unwrap();
        let object: Vector<Point3d> = points.iter().map(|p| Point3d::new(p.x, p.y, p.z)).collect();
        (0..trials)
            .map(|_| {
                let image = noisy_pixels(cam, points, px, &mut rng);
                let (r, t) = polish(
                    &object,
                    &image,
                    &kmat,
                    zero_vec().unwrap(),
                    zero_vec().unwrap(),
                )
                .unwrap();
                // The query camera's centre in the points' frame, which is its own.
                -(r.transpose() * t)
            })
            .collect()
    }

    fn spread_at(
        cam: &PinholeCamera,
        object: &Vector<Point3d>,
        image: &Vector<Point2d>,
        r: &Matrix3<f64>,
        t: &Vector3<f64>,
    ) -> Option<Vector3<f64>> {
        pose_covariance(cam, object, image, r, t).map(|c| position_spread(&c))
    }

    #[test]
    fn the_position_spread_matches_the_solves_spread_and_is_widest_along_a_far_view() {
        let cam = vga();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        // A street's view: most points 25-60 m ahead, a few near ones at the sides.
        let points: Vec<Vector3<f64>> = (0..120)
            .map(|k| {
                let uv = Vector2::new(rng.random_range(20.0..620.0), rng.random_range(20.0..460.0));
                let z = if k % 6 == 0 {
                    rng.random_range(5.0..10.0)
                } else {
                    rng.random_range(25.0..60.0)
                };
                cam.unproject(&uv, z)
            })
            .collect();
        let px = 1.0;
        let solved = solved_positions(&cam, &points, px, 400);
        let n = solved.len() as f64;
        let mean = solved.iter().sum::<Vector3<f64>>() / n;
        let measured = solved
            .iter()
            .map(|c| (c - mean).component_mul(&(c - mean)))
            .sum::<Vector3<f64>>()
            .map(|v| (v / (n - 1.0)).sqrt());
        // The formula at the true motion on one more set of noisy pixels: the same
        // geometry and noise, so the same spread the solves show.
        let object: Vector<Point3d> = points.iter().map(|p| Point3d::new(p.x, p.y, p.z)).collect();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(12);
        let image = noisy_pixels(&cam, &points, px, &mut rng);
        let spread = spread_at(
            &cam,
            &object,
            &image,
            &Matrix3::identity(),
            &Vector3::zeros(),
        )
        .unwrap();
        for k in 0..3 {
            let ratio = spread[k] / measured[k];
            assert!(
                (0.75..1.33).contains(&ratio),
                "axis {k}: predicted {spread} against the solves' {measured}"
            );
        }
        // Along the view (z) the far scene pins the camera least.
        assert!(
            spread.z > 1.5 * spread.x && spread.z > 1.5 * spread.y,
            "{spread}"
        );
        // Twice the pixel noise, twice the spread.
        let doubled: Vector<Point2d> = points
            .iter()
            .zip(image.iter())
            .map(|(p, i)| {
                let uv = cam.project(p).unwrap();
                Point2d::new(2.0 * i.x - (uv.x - 0.5), 2.0 * i.y - (uv.y - 0.5))
            })
            .collect();
        let wider = spread_at(
            &cam,
            &object,
            &doubled,
            &Matrix3::identity(),
            &Vector3::zeros(),
        )
        .unwrap();
        assert!(
            ((wider.x / spread.x) - 2.0).abs() < 1e-6,
            "{wider} against {spread}"
        );
        // Three points cannot pin six degrees of freedom.
        let three: Vector<Point3d> = object.iter().take(3).collect();
        let three_px: Vector<Point2d> = image.iter().take(3).collect();
        assert!(spread_at(
            &cam,
            &three,
            &three_px,
            &Matrix3::identity(),
            &Vector3::zeros()
        )
        .is_none());
    }

    #[test]
    fn only_the_steps_rendered_near_the_end_are_kept() {
        let cam = vga();
        let truth = CameraToWorld(Se3::exp(&Vector6::new(50.0, 20.0, 1.6, 0.1, -1.5, 0.2)));
        let beside = |dx: f64| truth.camera_to_world_point(&Vector3::new(dx, 0.0, 0.0));
        let mut e = Evidence::default();
        // A step that matched a render 2 m aside (its points 0.3 m off), then two near ones.
        for (s, (rendered_dx, shift)) in [(2.0, 0.3), (0.1, 0.0), (-0.2, 0.0)].iter().enumerate() {
            let points = scene_points(&cam, &truth, 40 + 10 * s, s as u64);
            let step = evidence_of(&cam, &truth, &points, Vector3::new(*shift, 0.0, 0.0));
            e.firsts.push(e.world.len());
            e.rendered_at.push(beside(*rendered_dx));
            e.centres.push(truth.centre());
            e.world.extend(step.world);
            e.image.extend(step.image);
        }
        assert_eq!(e.len(), 40 + 50 + 60);
        assert_eq!(e.keep_rendered_within(&truth, 0.5), 2);
        assert_eq!(e.len(), 50 + 60);
        assert_eq!(e.firsts, vec![0, 50]);
        let near = [
            scene_points(&cam, &truth, 50, 1),
            scene_points(&cam, &truth, 60, 2),
        ];
        assert!(e
            .world
            .iter()
            .zip(near.iter().flatten())
            .all(|(a, b)| a == b));
        assert_eq!(e.keep_rendered_within(&truth, 0.05), 0);
        assert!(e.is_empty());
    }

    #[test]
    fn the_step_scatter_is_the_steps_rms_offset_along_each_camera_axis() {
        let pose = CameraToWorld(Se3::exp(&Vector6::new(300.0, 80.0, 1.6, 0.2, -0.4, 1.1)));
        let mut e = Evidence::default();
        let along = |dz: f64| pose.camera_to_world_point(&Vector3::new(0.0, 0.0, dz));
        e.centres.push(along(0.05));
        assert!(e.step_scatter(&pose).is_none(), "one step scatters nothing");
        e.centres.push(along(-0.05));
        let s = e.step_scatter(&pose).unwrap();
        assert!(
            (s.z - 0.05).abs() < 1e-9 && s.x.abs() < 1e-9 && s.y.abs() < 1e-9,
            "{s}"
        );
        e.clear();
        assert!(e.step_scatter(&pose).is_none());
    }
}
