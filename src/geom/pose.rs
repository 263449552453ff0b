//! Rigid transforms. `Se3` is the bare group element; `CameraToWorld` and `WorldToCamera`
//! wrap it so that a pose cannot be used the wrong way round: converting is `.inverse()`.

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Point3, Translation3, UnitQuaternion, Vector3, Vector6,
};

/// A rigid transform `p_to = R p_from + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Se3(pub Isometry3<f64>);

fn hat(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// The left Jacobian V of SO(3) at `w`, which maps the translation part of a twist.
fn left_jacobian(w: &Vector3<f64>) -> Matrix3<f64> {
    let theta = w.norm();
    let k = hat(w);
    if theta < 1e-8 {
        return Matrix3::identity() + 0.5 * k;
    }
    let t2 = theta * theta;
    Matrix3::identity()
        + (1.0 - theta.cos()) / t2 * k
        + (theta - theta.sin()) / (t2 * theta) * k * k
}

impl Se3 {
    pub fn identity() -> Self {
        Se3(Isometry3::identity())
    }

    pub fn from_rt(rotation: Matrix3<f64>, translation: Vector3<f64>) -> Self {
        // A bounded number of iterations: `from_matrix` iterates until it converges, which a
        // matrix with NaN never does (a garbled pose file hung the reader; tests/fuzz.rs). A
        // near-rotation read from text converges in a few.
        let r = nalgebra::Rotation3::from_matrix_eps(
            &rotation,
            f64::EPSILON,
            100,
            nalgebra::Rotation3::identity(),
        );
        Se3(Isometry3::from_parts(
            Translation3::from(translation),
            UnitQuaternion::from_rotation_matrix(&r),
        ))
    }

    /// From the top 3x4 of a homogeneous matrix; the rotation block is re-orthonormalised
    /// (text files carry it to limited precision).
    pub fn from_matrix(m: &Matrix4<f64>) -> Self {
        let r = m.fixed_view::<3, 3>(0, 0).into_owned();
        let t = m.fixed_view::<3, 1>(0, 3).into_owned();
        Self::from_rt(r, t)
    }

    pub fn to_matrix(&self) -> Matrix4<f64> {
        self.0.to_homogeneous()
    }

    pub fn rotation(&self) -> Matrix3<f64> {
        self.0.rotation.to_rotation_matrix().into_inner()
    }

    pub fn translation(&self) -> Vector3<f64> {
        self.0.translation.vector
    }

    pub fn inverse(&self) -> Self {
        Se3(self.0.inverse())
    }

    /// `self * other`: apply `other` first.
    pub fn compose(&self, other: &Se3) -> Self {
        Se3(self.0 * other.0)
    }

    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        (self.0 * Point3::from(*p)).coords
    }

    /// The exponential of a twist `[v; w]` (translation part first, then rotation).
    pub fn exp(xi: &Vector6<f64>) -> Self {
        let v = Vector3::new(xi[0], xi[1], xi[2]);
        let w = Vector3::new(xi[3], xi[4], xi[5]);
        let rotation = UnitQuaternion::from_scaled_axis(w);
        let t = left_jacobian(&w) * v;
        Se3(Isometry3::from_parts(Translation3::from(t), rotation))
    }

    /// The inverse of [`Se3::exp`], for rotations below pi.
    pub fn log(&self) -> Vector6<f64> {
        let w = self.0.rotation.scaled_axis();
        let v = left_jacobian(&w)
            .try_inverse()
            .unwrap_or_else(Matrix3::identity)
            * self.translation();
        Vector6::new(v.x, v.y, v.z, w.x, w.y, w.z)
    }

    /// Rotation angle of the transform, in radians.
    pub fn angle(&self) -> f64 {
        self.0.rotation.angle()
    }
}

/// A camera pose as camera-to-world `T_wc`: maps camera-frame points into the world. This is
/// the pose the system stores, reports and writes to trajectory files.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraToWorld(pub Se3);

/// World-to-camera `T_cw` (the paper's W_t): maps world points into the camera frame, as
/// projection needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldToCamera(pub Se3);

/// Translation (metres) and rotation (degrees) between two poses.
pub fn pose_delta(a: &CameraToWorld, b: &CameraToWorld) -> (f64, f64) {
    let d = a.0.inverse().compose(&b.0);
    (d.translation().norm(), d.angle().to_degrees())
}

impl CameraToWorld {
    pub fn inverse(&self) -> WorldToCamera {
        WorldToCamera(self.0.inverse())
    }

    /// The camera centre in world coordinates.
    pub fn centre(&self) -> Vector3<f64> {
        self.0.translation()
    }

    pub fn camera_to_world_point(&self, p_cam: &Vector3<f64>) -> Vector3<f64> {
        self.0.transform_point(p_cam)
    }
}

impl WorldToCamera {
    pub fn inverse(&self) -> CameraToWorld {
        CameraToWorld(self.0.inverse())
    }

    pub fn world_to_camera_point(&self, p_world: &Vector3<f64>) -> Vector3<f64> {
        self.0.transform_point(p_world)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use rand::{Rng, SeedableRng};

    fn random_pose(rng: &mut impl Rng) -> Se3 {
        let xi = Vector6::from_fn(|i, _| {
            if i < 3 {
                rng.random_range(-20.0..20.0)
            } else {
                rng.random_range(-1.5..1.5)
            }
        });
        Se3::exp(&xi)
    }

    #[test]
    fn exp_log_round_trip() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        for _ in 0..200 {
            let xi = Vector6::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let back = Se3::exp(&xi).log();
            assert_relative_eq!(back, xi, epsilon = 1e-9);
        }
        let tiny = Vector6::new(1e-3, -2e-3, 5e-4, 1e-10, -1e-10, 2e-10);
        assert_relative_eq!(Se3::exp(&tiny).log(), tiny, epsilon = 1e-12);
    }

    #[test]
    fn inverse_and_point_round_trip() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        for _ in 0..100 {
            let t_wc = CameraToWorld(random_pose(&mut rng));
            let p = Vector3::new(
                rng.random_range(-5.0..5.0),
                rng.random_range(-5.0..5.0),
                rng.random_range(1.0..50.0),
            );
            let world = t_wc.camera_to_world_point(&p);
            assert_relative_eq!(
                t_wc.inverse().world_to_camera_point(&world),
                p,
                epsilon = 1e-9
            );
            assert_relative_eq!(
                t_wc.inverse().inverse().0.to_matrix(),
                t_wc.0.to_matrix(),
                epsilon = 1e-12
            );
        }
    }

    #[test]
    fn matrix_round_trip_and_composition() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let a = random_pose(&mut rng);
        let b = random_pose(&mut rng);
        assert_relative_eq!(
            Se3::from_matrix(&a.to_matrix()).to_matrix(),
            a.to_matrix(),
            epsilon = 1e-12
        );
        assert_relative_eq!(
            a.compose(&b).to_matrix(),
            a.to_matrix() * b.to_matrix(),
            epsilon = 1e-9
        );
        assert_relative_eq!(
            a.compose(&a.inverse()).to_matrix(),
            Matrix4::identity(),
            epsilon = 1e-9
        );
    }
}
