//! The KITTI-360 frame conventions (DESIGN.md, "Conventions").
//!
//! World: the dataset's metric frame with z up. Camera 0 (rectified): x right, y down,
//! z forward. `poses.txt` gives IMU-to-world, `calib_cam_to_pose.txt` camera-to-IMU of the
//! unrectified camera, `calib_cam_to_velo.txt` camera-to-LiDAR, and `R_rect_00` rotates the
//! unrectified camera 0 into the rectified one.

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

use super::pose::{CameraToWorld, Se3};

/// `T_wc = poses · calib_cam_to_pose[image_00] · inv(R_rect_00)`.
pub fn cam0_to_world(
    imu_to_world: &Se3,
    cam_to_pose: &Se3,
    r_rect_00: &Matrix3<f64>,
) -> CameraToWorld {
    let unrect_from_rect = Se3::from_rt(r_rect_00.transpose(), Vector3::zeros());
    CameraToWorld(imu_to_world.compose(cam_to_pose).compose(&unrect_from_rect))
}

/// The transform taking LiDAR points into the rectified camera 0:
/// `R_rect_00 · inv(calib_cam_to_velo)`.
pub fn velo_to_rect_cam0(cam_to_velo: &Se3, r_rect_00: &Matrix3<f64>) -> Se3 {
    Se3::from_rt(*r_rect_00, Vector3::zeros()).compose(&cam_to_velo.inverse())
}

/// Heading of the camera's optical axis about the world up axis (z), in radians, from +x
/// towards +y.
pub fn yaw(t_wc: &CameraToWorld) -> f64 {
    let forward = t_wc.0.rotation() * Vector3::z();
    forward.y.atan2(forward.x)
}

/// The pose moved by `dx, dy` metres in the world and turned by `dyaw` about the world up
/// axis through the camera centre: the perturbation of the search grid and of the paper's
/// evaluation protocol.
pub fn perturb(t_wc: &CameraToWorld, dx: f64, dy: f64, dyaw: f64) -> CameraToWorld {
    let turn = Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::z()), dyaw).into_inner();
    let rotation = turn * t_wc.0.rotation();
    let centre = t_wc.centre() + Vector3::new(dx, dy, 0.0);
    CameraToWorld(Se3::from_rt(rotation, centre))
}

/// A level camera at `centre` looking along `yaw` (optical axis horizontal, image y down).
pub fn level_camera(centre: Vector3<f64>, yaw: f64) -> CameraToWorld {
    let forward = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
    let down = -Vector3::z();
    let right = down.cross(&forward);
    let rotation = Matrix3::from_columns(&[right, down, forward]);
    CameraToWorld(Se3::from_rt(rotation, centre))
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut w = a.rem_euclid(two_pi);
    if w > std::f64::consts::PI {
        w -= two_pi;
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use nalgebra::Vector6;
    use rand::{Rng, SeedableRng};

    fn random_se3(rng: &mut impl Rng, t: f64, r: f64) -> Se3 {
        Se3::exp(&Vector6::from_fn(|i, _| {
            if i < 3 {
                rng.random_range(-t..t)
            } else {
                rng.random_range(-r..r)
            }
        }))
    }

    #[test]
    fn lidar_point_reaches_the_same_world_point_both_ways() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(360);
        for _ in 0..50 {
            let imu_to_world = random_se3(&mut rng, 100.0, 3.0);
            let cam_to_pose = random_se3(&mut rng, 2.0, 0.5);
            let cam_to_velo = random_se3(&mut rng, 1.0, 0.5);
            let r_rect = random_se3(&mut rng, 1.0, 0.02).rotation();
            let p_velo = Vector3::new(
                rng.random_range(-30.0..30.0),
                rng.random_range(-30.0..30.0),
                rng.random_range(-2.0..2.0),
            );
            // Through the raw chain: velo -> unrectified camera -> IMU -> world.
            let p_cam = cam_to_velo.inverse().transform_point(&p_velo);
            let expected = imu_to_world.compose(&cam_to_pose).transform_point(&p_cam);
            // Through the rectified camera and T_wc.
            let p_rect = velo_to_rect_cam0(&cam_to_velo, &r_rect).transform_point(&p_velo);
            let t_wc = cam0_to_world(&imu_to_world, &cam_to_pose, &r_rect);
            assert_relative_eq!(
                t_wc.camera_to_world_point(&p_rect),
                expected,
                epsilon = 1e-9
            );
        }
    }

    #[test]
    fn yaw_of_level_camera_and_perturbation() {
        for deg in [-170.0f64, -90.0, -12.5, 0.0, 45.0, 179.0] {
            let yaw0 = deg.to_radians();
            let cam = level_camera(Vector3::new(3.0, -4.0, 1.6), yaw0);
            assert_relative_eq!(yaw(&cam), yaw0, epsilon = 1e-12);
            let moved = perturb(&cam, 2.0, -1.0, 0.3);
            assert_relative_eq!(wrap_angle(yaw(&moved) - yaw0), 0.3, epsilon = 1e-12);
            assert_relative_eq!(
                moved.centre(),
                Vector3::new(5.0, -5.0, 1.6),
                epsilon = 1e-12
            );
            let back = perturb(&moved, -2.0, 1.0, -0.3);
            assert_relative_eq!(back.0.to_matrix(), cam.0.to_matrix(), epsilon = 1e-12);
        }
    }

    #[test]
    fn level_camera_axes_follow_opencv() {
        let cam = level_camera(Vector3::zeros(), 0.0);
        // Looking along +x: a point ahead and above is in front (z > 0) and up (y < 0).
        let p = cam
            .inverse()
            .world_to_camera_point(&Vector3::new(10.0, 0.0, 1.0));
        assert!(p.z > 9.9 && p.y < 0.0 && p.x.abs() < 1e-12);
        // World +y is to the left of a camera looking along +x: negative image x.
        let left = cam
            .inverse()
            .world_to_camera_point(&Vector3::new(10.0, 1.0, 0.0));
        assert!(left.x < 0.0);
    }
}
