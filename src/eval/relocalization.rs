//! Relocalization as the field reports it on 7-Scenes and Cambridge Landmarks: for each
//! query the 3D translation error and the whole rotation error (the angle of the rotation
//! between the estimate and the truth); over the queries the medians, and the share within
//! 5 cm and 5 degrees and within 2 cm and 2 degrees. A query that found no pose counts as
//! infinitely far: outside every threshold, and above every median.

use nalgebra::{Unit, UnitQuaternion, Vector3};
use rand::Rng;

use crate::geom::pose::pose_delta;
use crate::geom::{CameraToWorld, Se3};

/// One query's error; infinite where it found no pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QueryError {
    /// The estimate's camera centre minus the truth's, world frame, metres.
    pub offset_m: Vector3<f64>,
    pub translation_m: f64,
    pub rotation_deg: f64,
}

impl QueryError {
    pub fn of(truth: &CameraToWorld, estimate: Option<&CameraToWorld>) -> QueryError {
        match estimate {
            Some(e) => {
                let (translation_m, rotation_deg) = pose_delta(truth, e);
                QueryError {
                    offset_m: e.centre() - truth.centre(),
                    translation_m,
                    rotation_deg,
                }
            }
            None => QueryError {
                offset_m: Vector3::repeat(f64::NAN),
                translation_m: f64::INFINITY,
                rotation_deg: f64::INFINITY,
            },
        }
    }

    pub fn within(&self, metres: f64, degrees: f64) -> bool {
        self.translation_m <= metres && self.rotation_deg <= degrees
    }
}

/// The field's summary of a set of queries.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FieldSummary {
    pub queries: usize,
    pub with_pose: usize,
    pub median_translation_m: f64,
    pub median_rotation_deg: f64,
    /// Fractions of all the queries (0..1).
    pub within_5cm_5deg: f64,
    pub within_2cm_2deg: f64,
}

/// The median of `v` (the mean of the middle two for an even count); NaN when empty.
pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    match s.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => s[n / 2],
        n => (s[n / 2 - 1] + s[n / 2]) / 2.0,
    }
}

pub fn summarize(errors: &[QueryError]) -> FieldSummary {
    let n = errors.len();
    let share =
        |m: f64, d: f64| errors.iter().filter(|e| e.within(m, d)).count() as f64 / n.max(1) as f64;
    let t: Vec<f64> = errors.iter().map(|e| e.translation_m).collect();
    let r: Vec<f64> = errors.iter().map(|e| e.rotation_deg).collect();
    FieldSummary {
        queries: n,
        with_pose: errors
            .iter()
            .filter(|e| e.translation_m.is_finite())
            .count(),
        median_translation_m: median(&t),
        median_rotation_deg: median(&r),
        within_5cm_5deg: share(0.05, 5.0),
        within_2cm_2deg: share(0.02, 2.0),
    }
}

/// A prior for a hand-held camera, in all six degrees of freedom: the centre moved by up to
/// `metres` along each world axis (uniform), and the orientation turned about a uniformly
/// random axis through the camera by an angle uniform in ±`degrees`.
pub fn perturb_6dof<R: Rng>(
    truth: &CameraToWorld,
    metres: f64,
    degrees: f64,
    rng: &mut R,
) -> CameraToWorld {
    let offset = Vector3::from_fn(|_, _| rng.random_range(-metres..=metres));
    let axis = loop {
        // Uniform on the sphere: a point uniform in the cube, kept if inside the ball.
        let v = Vector3::from_fn(|_, _| rng.random_range(-1.0..=1.0f64));
        if (1e-3..=1.0).contains(&v.norm()) {
            break Unit::new_normalize(v);
        }
    };
    let angle = rng.random_range(-degrees..=degrees).to_radians();
    let turn = UnitQuaternion::from_axis_angle(&axis, angle);
    let rotation = truth.0.rotation() * turn.to_rotation_matrix().into_inner();
    CameraToWorld(Se3::from_rt(rotation, truth.centre() + offset))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn at(x: f64) -> CameraToWorld {
        CameraToWorld(Se3::from_rt(
            nalgebra::Matrix3::identity(),
            Vector3::new(x, 0.0, 0.0),
        ))
    }

    #[test]
    fn the_summary_counts_failures_as_outside_every_threshold() {
        let truth = at(0.0);
        let errors = [
            QueryError::of(&truth, Some(&at(0.01))),
            QueryError::of(&truth, Some(&at(0.03))),
            QueryError::of(&truth, Some(&at(0.30))),
            QueryError::of(&truth, None),
        ];
        let s = summarize(&errors);
        assert_eq!((s.queries, s.with_pose), (4, 3));
        assert!((s.within_2cm_2deg - 0.25).abs() < 1e-12);
        assert!((s.within_5cm_5deg - 0.5).abs() < 1e-12);
        // The middle two of 0.01, 0.03, 0.30 and the failure's infinity.
        assert!((s.median_translation_m - 0.165).abs() < 1e-9);
        assert_eq!(s.median_rotation_deg, 0.0);
        assert!((errors[1].offset_m.x - 0.03).abs() < 1e-12);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn a_6dof_prior_stays_within_its_bounds_and_turns_every_way() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let truth = at(1.0);
        let (mut max_t, mut max_r) = (0.0f64, 0.0f64);
        let mut axes = Vector3::zeros();
        for _ in 0..500 {
            let p = perturb_6dof(&truth, 0.15, 10.0, &mut rng);
            let off = p.centre() - truth.centre();
            max_t = max_t.max(off.amax());
            let (_, r) = pose_delta(&truth, &p);
            max_r = max_r.max(r);
            let rel = truth.0.rotation().transpose() * p.0.rotation();
            let w = nalgebra::Rotation3::from_matrix_unchecked(rel).scaled_axis();
            axes += w.abs();
        }
        assert!(max_t <= 0.15 + 1e-12 && max_t > 0.14, "{max_t}");
        assert!(max_r <= 10.0 + 1e-9 && max_r > 9.5, "{max_r}");
        // Each axis of the camera gets its share of the turns.
        assert!(axes.min() > 0.25 * axes.max(), "{axes:?}");
    }
}
