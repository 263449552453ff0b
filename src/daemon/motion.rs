//! The tracker's motion model: a constant-velocity alpha-beta filter on SE(3), its velocity
//! a twist in the camera frame, and along the road a constant-acceleration (alpha-beta-gamma)
//! one, for a car brakes and speeds up for seconds at a time.
//!
//! One frame's refined pose is noisy (centimetres to a decimetre on the demo map, most of it
//! sideways, where a shift trades against a turn), while a car's path is smooth: it cannot
//! accelerate much, and hardly at all up and down. The translation gains come from that
//! balance, per camera axis, as the steady state of a Kalman filter for a constant-velocity
//! target (Kalata's tracking index: the acceleration's spread over one frame against the
//! measurement's); the orientation, which a camera measures well, takes a gain of its own.
//!
//! Along the road a constant velocity lags a braking car: at 3 m/s^2 the steady state of
//! the filter sits about 5 cm ahead of it (`a dt^2 (1 - alpha) / beta`), and as far behind
//! while it speeds up again. There the filter also tracks the acceleration, driven by the
//! spread of its change (jerk), with the steady-state Kalman gains of that model.
//!
//! Steady-state gains assume a filter that has settled: from its first pose they hold that
//! one measurement, errors and all, as if it were many, and let it go as slowly as they let
//! any error go. With `kalman_from_start` the filter carries its covariance instead, from
//! the spread of its first two poses, and each frame's gains come from the spread reached
//! and that frame's own noise: the first frames are averaged, the gains settle on the
//! steady state, and a noisy frame amid good ones weighs as little as it should.

use nalgebra::{Matrix3, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::geom::{CameraToWorld, Se3};

/// What the filter holds of the motion: a twist per second in the pivot's frame (the
/// camera's axes at `MotionConfig::pivot_m`), and the rate of change of its along-road part
/// (the camera's z).
/// The frame interval the gates on a measurement's distance from the prediction are set
/// for (the tracker's jump gates, the filter's innovation bound): the camera's 10 Hz
/// (KITTI-360's, the synthetic rig's).
pub const GATE_INTERVAL_S: f64 = 0.1;

/// How much wider those gates are for a frame `dt` seconds after the last: in proportion,
/// as the prediction's error grows with the interval (frames dropped while the tracker was
/// busy); never narrower.
pub fn gate_widening(dt: f64) -> f64 {
    (dt / GATE_INTERVAL_S).max(1.0)
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motion {
    pub velocity: Vector6<f64>,
    /// m/s^2 (0 unless `jerk_along` is on).
    pub accel_along: f64,
    /// With `kalman_from_start`: the covariance of position, velocity and acceleration along
    /// each camera axis (x, y, z; the acceleration is a state only along z, with
    /// `jerk_along` on). None: the steady-state gains.
    pub spread: Option<[Matrix3<f64>; 3]>,
}

impl Motion {
    /// A motion at `velocity`, not accelerating.
    pub fn steady(velocity: Vector6<f64>) -> Motion {
        Motion {
            velocity,
            accel_along: 0.0,
            spread: None,
        }
    }

    /// The motion `dt` seconds on, unmeasured: its acceleration carried into the velocity.
    pub fn carried(&self, dt: f64) -> Motion {
        let mut m = *self;
        m.velocity[2] += self.accel_along * dt;
        m
    }
}

#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionConfig {
    /// The spread (1 sigma, metres) of one frame's refined position; 0 takes each
    /// measurement as it is.
    pub position_noise_m: f64,
    /// The spread (1 sigma, m/s^2) of the car's acceleration along the road (the camera's
    /// z axis: braking, speeding up)...
    pub accel_along: f64,
    /// ...across it (x: a car does not slide sideways, and the turn itself is in the
    /// velocity's rotation, so what is left is the lever arm from the rear axle to the
    /// camera times the yaw rate's change, unless `pivot_m` puts the filter on that axle)...
    pub accel_across: f64,
    /// ...and up and down (the camera's y axis).
    pub accel_vertical: f64,
    /// The spread (1 sigma, m/s^3) of the change of the acceleration along the road: with
    /// it the filter tracks that acceleration too, and `accel_along` is not used (0: a
    /// constant velocity along the road as across it). A car takes about half a second to
    /// brake from 0 to 3 m/s^2.
    pub jerk_along: f64,
    /// The fraction of the way from the predicted orientation to the measured one (1: the
    /// measurement).
    pub gain_rotation: f64,
    /// A measured position farther from the prediction than this many `position_noise_m`
    /// counts as only this far (in the same direction): one bad refinement moves the track
    /// a bounded step, while a real change of course, seen frame after frame, still wins.
    /// 0 turns the bound off. It holds for a frame 0.1 s on and widens with a longer
    /// interval ([`gate_widening`]): behind a relocalization's walk (a second a step) it
    /// held a correct measurement 2.3 m from the prediction to 0.24 m.
    pub innovation_gate: f64,
    /// The first velocity, from the first two poses, moves only along the view: a car
    /// neither slides sideways nor leaves its road, while two poses 0.1 s apart, each
    /// some centimetres off, make a sideways rate of a metre a second that the filter, which
    /// trusts little sideways change, takes many frames to unlearn. Off for a camera that
    /// moves every way alike (handheld).
    pub first_velocity_along_only: bool,
    /// The camera's calibrated height above the road, metres (0: not held to the road, as
    /// for a handheld camera). The map's road under a measured pose is a second measure of
    /// its height, far better than PnP's on a straight street, where up and down trades
    /// against pitch.
    pub camera_height_m: f64,
    /// The spread (1 sigma, metres) of that measure: the map's road, the car's heave on its
    /// springs.
    pub road_noise_m: f64,
    /// The PnP inliers at which one frame's position spreads `position_noise_m`. A frame
    /// with n inliers spreads `sqrt(reference_inliers / n)` times that, as a least-squares
    /// pose from n like points does, so a frame of few matches (a turn past close walls)
    /// moves the track less and one of many more. 0: every frame alike.
    pub reference_inliers: usize,
    /// The render's NCC against the frame at which one frame's position spreads
    /// `position_noise_m` (0: off). A frame whose refined render matches it at NCC c spreads
    /// `sqrt((1 - c) / (1 - reference_ncc))` times that: the residual of two normalised
    /// images is 2 (1 - c) a pixel, and a photometric fit's pose spreads as the square root
    /// of its residual, so where the map renders a corner badly (the side street's mouth,
    /// NCC 0.34-0.38, against a median of 0.50 over the revisit drive) that frame moves the
    /// track less.
    pub reference_ncc: f64,
    /// Adds each frame's step scatter (how far its refinement's renders disagreed,
    /// `refine::Evidence::step_scatter`, per camera axis) to its position noise, in
    /// quadrature: where the map misleads, the renders disagree, and that frame moves the
    /// track less along the axis they disagree on. Off: the noise as set.
    pub noise_from_step_scatter: bool,
    /// The factor on `position_noise_m` per camera axis (x, y, z) for the measurement at
    /// hand: set by [`MotionConfig::for_measurement`], not configured.
    #[serde(skip)]
    pub axis_factor: [f64; 3],
    /// Gains from the filter's covariance, carried from its first two poses (see the
    /// module's comment), rather than its steady state from the first frame on.
    pub kalman_from_start: bool,
    /// Where the car turns about, in camera 0's frame (metres; x right, y down, z forward):
    /// the point whose velocity points along the car's heading, its rear axle's midpoint
    /// (on the synthetic rig the IMU, which the drives steer). The filter's constant
    /// velocity is that point's: the camera ahead of it swings sideways in a turn, at the
    /// yaw rate times its lever arm (1.3 m at 0.65 rad/s is 0.85 m/s), which a
    /// camera-frame filter that trusts little sideways change takes many frames to learn.
    /// [0, 0, 0]: the camera's own (a handheld camera).
    pub pivot_m: [f64; 3],
}

impl Default for MotionConfig {
    fn default() -> Self {
        MotionConfig {
            position_noise_m: 0.05,
            accel_along: 3.0,
            accel_across: 1.0,
            accel_vertical: 0.5,
            jerk_along: 5.0,
            gain_rotation: 1.0,
            innovation_gate: 3.0,
            first_velocity_along_only: true,
            camera_height_m: 0.0,
            road_noise_m: 0.02,
            reference_inliers: 0,
            reference_ncc: 0.0,
            noise_from_step_scatter: false,
            axis_factor: [1.0; 3],
            kalman_from_start: false,
            pivot_m: [0.0; 3],
        }
    }
}

impl MotionConfig {
    /// Values that parse but cannot work.
    pub fn check(&self) -> Result<(), String> {
        if !(self.position_noise_m >= 0.0 && self.position_noise_m.is_finite()) {
            return Err(format!(
                "motion.position_noise_m = {}: expected a number of metres, 0 or more",
                self.position_noise_m
            ));
        }
        for (name, a) in [
            ("accel_along", self.accel_along),
            ("accel_across", self.accel_across),
            ("accel_vertical", self.accel_vertical),
        ] {
            if !(a > 0.0 && a.is_finite()) {
                return Err(format!("motion.{name} = {a}: expected a positive m/s^2"));
            }
        }
        if !(self.jerk_along >= 0.0 && self.jerk_along.is_finite()) {
            return Err(format!(
                "motion.jerk_along = {}: expected m/s^3, 0 (off) or more",
                self.jerk_along
            ));
        }
        if !(self.innovation_gate >= 0.0 && self.innovation_gate.is_finite()) {
            return Err(format!(
                "motion.innovation_gate = {}: expected a number of sigmas, 0 or more",
                self.innovation_gate
            ));
        }
        if !(self.camera_height_m >= 0.0 && self.camera_height_m.is_finite()) {
            return Err(format!(
                "motion.camera_height_m = {}: expected metres above the road, 0 (off) or more",
                self.camera_height_m
            ));
        }
        if !(self.road_noise_m > 0.0 && self.road_noise_m.is_finite()) {
            return Err(format!(
                "motion.road_noise_m = {}: expected a positive number of metres",
                self.road_noise_m
            ));
        }
        if !self
            .pivot_m
            .iter()
            .all(|v| v.is_finite() && v.abs() <= 20.0)
        {
            return Err(format!(
                "motion.pivot_m = {:?}: expected metres in the camera's frame, within 20 m",
                self.pivot_m
            ));
        }
        if !(self.reference_ncc >= 0.0 && self.reference_ncc < 1.0) {
            return Err(format!(
                "motion.reference_ncc = {}: expected an NCC in [0, 1) (0: off)",
                self.reference_ncc
            ));
        }
        if !(self.gain_rotation > 0.0 && self.gain_rotation <= 1.0) {
            return Err(format!(
                "motion.gain_rotation = {}: expected a fraction in (0, 1]",
                self.gain_rotation
            ));
        }
        Ok(())
    }

    /// This model for a measurement from `inliers` PnP inliers: its position noise scaled
    /// by `reference_inliers` (see there).
    pub fn for_inliers(&self, inliers: usize) -> MotionConfig {
        if self.reference_inliers == 0 || inliers == 0 {
            return *self;
        }
        self.with_noise_scaled((self.reference_inliers as f64 / inliers as f64).sqrt())
    }

    /// This model with its position noise `scale` times as large.
    fn with_noise_scaled(&self, scale: f64) -> MotionConfig {
        MotionConfig {
            position_noise_m: self.position_noise_m * scale,
            ..*self
        }
    }

    /// This model for a measurement whose render matched the frame at NCC `ncc`: its
    /// position noise scaled by `reference_ncc` (see there). An NCC outside (-1, 1), as a
    /// frame that was not rendered gives (NaN), leaves it as it is.
    pub fn for_ncc(&self, ncc: f64) -> MotionConfig {
        if self.reference_ncc <= 0.0 || !(ncc > -1.0 && ncc < 1.0) {
            return *self;
        }
        self.with_noise_scaled(((1.0 - ncc) / (1.0 - self.reference_ncc)).sqrt())
    }

    /// This model for a measurement from `inliers` PnP inliers, whose render matched the
    /// frame at NCC `ncc` and whose refinement's steps scattered by `scatter` (metres along
    /// the camera's x, y, z): the noise scaled by the inliers and the NCC, and with
    /// `noise_from_step_scatter` the scatter added to it per axis.
    pub fn for_measurement(
        &self,
        inliers: usize,
        ncc: f64,
        scatter: Option<[f64; 3]>,
    ) -> MotionConfig {
        let mut m = self.for_inliers(inliers).for_ncc(ncc);
        let base = m.position_noise_m;
        if let (true, Some(s)) = (self.noise_from_step_scatter, scatter) {
            if base > 0.0 && s.iter().all(|v| v.is_finite()) {
                m.axis_factor = s.map(|v| (1.0 + (v / base).powi(2)).sqrt());
            }
        }
        m
    }

    /// The position noise (metres) along camera axis `k`.
    fn noise_along(&self, k: usize) -> f64 {
        self.position_noise_m * self.axis_factor[k]
    }

    /// The gains (alpha on the pose, beta on the velocity) per twist component, translation
    /// first, for a frame interval of `dt` seconds.
    pub fn gains(&self, dt: f64) -> ([f64; 6], [f64; 6]) {
        let mut alpha = [1.0; 6];
        let mut beta = [1.0; 6];
        if self.position_noise_m > 0.0 {
            // Camera axes: x across the road, y down, z along it.
            let accel = [self.accel_across, self.accel_vertical, self.accel_along];
            for k in 0..3 {
                (alpha[k], beta[k]) = alpha_beta(accel[k] * dt * dt / self.noise_along(k));
            }
        }
        let a = self.gain_rotation;
        // Benedict-Bordner: the velocity gain that goes with alpha (1 with 1).
        for k in 3..6 {
            alpha[k] = a;
            beta[k] = a * a / (2.0 - a);
        }
        (alpha, beta)
    }

    /// The gains of the along-road position, velocity and acceleration on the along-road
    /// innovation, when the filter tracks that acceleration (`jerk_along` and
    /// `position_noise_m` on): the steady state of the Kalman filter for a constant
    /// acceleration driven by a jerk held over each interval.
    pub fn along_gains(&self, dt: f64) -> Option<Vector3<f64>> {
        if self.jerk_along <= 0.0 || self.position_noise_m <= 0.0 || dt <= 0.0 {
            return None;
        }
        Some(self.settled(2, dt).0)
    }

    /// Whether camera axis `k` carries an acceleration state.
    fn accelerates(&self, k: usize) -> bool {
        k == 2 && self.jerk_along > 0.0
    }

    /// Camera axis `k`'s model over `dt`: the transition of (position, velocity,
    /// acceleration) and the column that the process noise enters by. Without an
    /// acceleration state the acceleration is white, held over each interval (the model of
    /// Kalata's tracking index); with one, so is the jerk.
    fn axis_model(&self, k: usize, dt: f64) -> (Matrix3<f64>, Vector3<f64>) {
        let f = Matrix3::new(1.0, dt, dt * dt / 2.0, 0.0, 1.0, dt, 0.0, 0.0, 1.0);
        let g = if self.accelerates(k) {
            Vector3::new(dt.powi(3) / 6.0, dt * dt / 2.0, dt) * self.jerk_along
        } else {
            let accel = [self.accel_across, self.accel_vertical, self.accel_along];
            Vector3::new(dt * dt / 2.0, dt, 0.0) * accel[k]
        };
        (f, g)
    }

    /// The covariance of axis `k` carried `dt` seconds on, unmeasured.
    fn predicted_spread(&self, k: usize, p: &Matrix3<f64>, dt: f64) -> Matrix3<f64> {
        let (f, g) = self.axis_model(k, dt);
        f * p * f.transpose() + g * g.transpose()
    }

    /// One Kalman step of axis `k` from covariance `p`: the gains on its position
    /// innovation, and the covariance after the measurement.
    fn kalman_step(&self, k: usize, p: &Matrix3<f64>, dt: f64) -> (Vector3<f64>, Matrix3<f64>) {
        let predicted = self.predicted_spread(k, p, dt);
        let r = self.noise_along(k).powi(2);
        let gain = predicted.column(0) / (predicted[(0, 0)] + r);
        (gain, predicted - gain * predicted.row(0))
    }

    /// The steady state of axis `k`: its gains and its covariance after a measurement.
    fn settled(&self, k: usize, dt: f64) -> (Vector3<f64>, Matrix3<f64>) {
        // The Riccati recursion from a wide start; it settles in about 70 steps at 0.1 s.
        let wide = if self.accelerates(k) { 1.0 } else { 0.0 };
        let mut p = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, wide));
        let mut k_last = Vector3::zeros();
        for _ in 0..1000 {
            let (gain, next) = self.kalman_step(k, &p, dt);
            p = next;
            let settled = (gain - k_last).norm() < 1e-12;
            k_last = gain;
            if settled {
                break;
            }
        }
        (k_last, p)
    }

    /// The motion that the first two poses, `dt` seconds apart, start the filter with:
    /// `velocity` between them, and with `kalman_from_start` its spread. The position
    /// spreads as this measurement does; the velocity as the difference of two such (along
    /// the view, or every way with `first_velocity_along_only` off), or across and up and
    /// down, where a car does not slide, as little as a settled filter knows it; the
    /// acceleration by `accel_along`.
    pub fn start(&self, velocity: Vector6<f64>, dt: f64) -> Motion {
        let mut m = Motion::steady(velocity);
        if !self.kalman_from_start || self.position_noise_m <= 0.0 || dt <= 0.0 {
            return m;
        }
        let spread = std::array::from_fn(|k| {
            let r = self.noise_along(k).powi(2);
            let v = if k == 2 || !self.first_velocity_along_only {
                2.0 * r / (dt * dt)
            } else {
                self.settled(k, dt).1[(1, 1)]
            };
            let a = if self.accelerates(k) {
                self.accel_along.powi(2)
            } else {
                0.0
            };
            Matrix3::from_diagonal(&Vector3::new(r, v, a))
        });
        m.spread = Some(spread);
        m
    }

    /// The motion `dt` seconds on, unmeasured (a frame that failed): its acceleration
    /// carried into the velocity and its spread grown by the model's.
    pub fn coasted(&self, motion: &Motion, dt: f64) -> Motion {
        let mut m = motion.carried(dt);
        if let Some(spread) = &mut m.spread {
            for (k, p) in spread.iter_mut().enumerate() {
                *p = self.predicted_spread(k, p, dt);
            }
        }
        m
    }

    /// The velocity (a twist per second in the pivot's frame) of the first interval, from
    /// `last` to `measured` over `dt` seconds.
    pub fn first_velocity(
        &self,
        last: &CameraToWorld,
        measured: &CameraToWorld,
        dt: f64,
    ) -> Vector6<f64> {
        let mut v = self
            .at_pivot(last)
            .inverse()
            .compose(&self.at_pivot(measured))
            .log()
            / dt;
        if self.first_velocity_along_only {
            // Camera axes: x across the road, y down.
            v[0] = 0.0;
            v[1] = 0.0;
        }
        v
    }

    /// A measured pose with its height fused with `camera_height_m` above the road at
    /// `road_z` (world z up), each weighed by its spread (the measurement's that along the
    /// camera's y, which on a car points down); the orientation as measured.
    pub fn held_to_road(&self, measured: &CameraToWorld, road_z: f64) -> CameraToWorld {
        if self.camera_height_m <= 0.0 {
            return *measured;
        }
        let (pnp, road) = (self.noise_along(1).powi(2), self.road_noise_m.powi(2));
        let k = if pnp > 0.0 { pnp / (pnp + road) } else { 0.0 };
        let mut centre = measured.centre();
        centre.z += k * (road_z + self.camera_height_m - centre.z);
        CameraToWorld(Se3::from_rt(measured.0.rotation(), centre))
    }

    /// The pivot's pose (pivot to world) when the camera is at `camera`.
    fn at_pivot(&self, camera: &CameraToWorld) -> Se3 {
        camera.0.compose(&Se3::from_rt(
            Matrix3::identity(),
            Vector3::from(self.pivot_m),
        ))
    }

    /// The camera's pose when the pivot is at `pivot`.
    fn camera_at(&self, pivot: &Se3) -> CameraToWorld {
        CameraToWorld(pivot.compose(&Se3::from_rt(
            Matrix3::identity(),
            -Vector3::from(self.pivot_m),
        )))
    }

    /// The pose `dt` seconds on from `last` at `motion`.
    pub fn predict(&self, last: &CameraToWorld, motion: &Motion, dt: f64) -> CameraToWorld {
        let mut twist = motion.velocity * dt;
        twist[2] += motion.accel_along * dt * dt / 2.0;
        self.camera_at(&self.at_pivot(last).compose(&Se3::exp(&twist)))
    }

    /// The filtered pose and motion from the prediction over `dt` seconds (from a pose at
    /// `motion`) and a measured pose.
    pub fn update(
        &self,
        predicted: &CameraToWorld,
        motion: &Motion,
        measured: &CameraToWorld,
        dt: f64,
    ) -> (CameraToWorld, Motion) {
        let predicted = self.at_pivot(predicted);
        let mut innovation = predicted.inverse().compose(&self.at_pivot(measured)).log();
        let limit = self.innovation_gate * self.position_noise_m * gate_widening(dt);
        let moved = innovation.fixed_rows::<3>(0).norm();
        if limit > 0.0 && moved > limit {
            innovation.fixed_rows_mut::<3>(0).scale_mut(limit / moved);
        }
        let (alpha, beta) = self.gains(dt);
        let mut step = innovation;
        let mut m = *motion;
        if let Some(spread) = &mut m.spread {
            // The velocity at the predicted pose is the last one carried on by the
            // acceleration; each axis takes its own Kalman step.
            let carried = motion.carried(dt);
            for (k, p) in spread.iter_mut().enumerate() {
                let (gain, next) = self.kalman_step(k, p, dt);
                *p = next;
                step[k] = gain[0] * innovation[k];
                m.velocity[k] = carried.velocity[k] + gain[1] * innovation[k];
                if self.accelerates(k) {
                    m.accel_along = carried.accel_along + gain[2] * innovation[k];
                }
            }
            for k in 3..6 {
                step[k] *= alpha[k];
                m.velocity[k] += beta[k] * innovation[k] / dt.max(1e-6);
            }
            return (self.camera_at(&predicted.compose(&Se3::exp(&step))), m);
        }
        let along = self.along_gains(dt);
        for k in 0..6 {
            if k == 2 && along.is_some() {
                continue;
            }
            step[k] *= alpha[k];
            m.velocity[k] += beta[k] * innovation[k] / dt.max(1e-6);
        }
        match along {
            Some(g) => {
                // The velocity at the predicted pose is the last one carried on by the
                // acceleration.
                let r = innovation[2];
                step[2] = g[0] * r;
                m.velocity[2] = motion.carried(dt).velocity[2] + g[1] * r;
                m.accel_along += g[2] * r;
            }
            None => m.accel_along = 0.0,
        }
        (self.camera_at(&predicted.compose(&Se3::exp(&step))), m)
    }
}

/// Kalata's steady-state alpha-beta gains for tracking index `lambda`.
pub fn alpha_beta(lambda: f64) -> (f64, f64) {
    let r = (4.0 + lambda - (8.0 * lambda + lambda * lambda).sqrt()) / 4.0;
    let alpha = 1.0 - r * r;
    let beta = 2.0 * (2.0 - alpha) - 4.0 * (1.0 - alpha).sqrt();
    (alpha, beta)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gates_widen_in_proportion_to_a_longer_interval_and_never_narrow() {
        assert_eq!(gate_widening(GATE_INTERVAL_S), 1.0);
        assert_eq!(gate_widening(0.05), 1.0);
        assert!((gate_widening(0.5) - 5.0).abs() < 1e-12);
    }
    use crate::geom::pose::pose_delta;
    use rand::{Rng, SeedableRng};

    #[test]
    fn gains_follow_the_tracking_index() {
        // A quiet target against a noisy measurement: small gains; the reverse: near 1.
        let (a, b) = alpha_beta(0.01);
        assert!(a < 0.2 && b < 0.02 && b > 0.0, "{a} {b}");
        let (a, b) = alpha_beta(100.0);
        assert!(a > 0.99 && b > 1.8, "{a} {b}");
        // The Kalman steady state satisfies beta^2 / (1 - alpha) = lambda^2.
        for lambda in [0.1, 0.4, 2.0] {
            let (a, b) = alpha_beta(lambda);
            assert!((b * b / (1.0 - a) - lambda * lambda).abs() < 1e-9);
        }
        let off = MotionConfig {
            position_noise_m: 0.0,
            ..MotionConfig::default()
        };
        assert_eq!(off.gains(0.1), ([1.0; 6], [1.0; 6]));
        // Up and down and sideways the car hardly accelerates: the filter trusts its model
        // more there than along the road.
        let (alpha, _) = MotionConfig::default().gains(0.1);
        assert!(alpha[1] < alpha[0] && alpha[0] < alpha[2], "{alpha:?}");
    }

    #[test]
    fn a_frame_of_few_inliers_moves_the_track_less() {
        let cfg = MotionConfig {
            position_noise_m: 0.08,
            reference_inliers: 100,
            ..MotionConfig::default()
        };
        assert_eq!(cfg.for_inliers(100).position_noise_m, 0.08);
        assert!((cfg.for_inliers(25).position_noise_m - 0.16).abs() < 1e-12);
        let (few, _) = cfg.for_inliers(25).gains(0.1);
        let (many, _) = cfg.for_inliers(400).gains(0.1);
        for k in 0..3 {
            assert!(few[k] < many[k], "axis {k}: {few:?} against {many:?}");
        }
        let (a, b) = (
            cfg.for_inliers(25).along_gains(0.1).unwrap(),
            cfg.for_inliers(400).along_gains(0.1).unwrap(),
        );
        assert!(a[0] < b[0], "{a} against {b}");
        let off = MotionConfig {
            reference_inliers: 0,
            ..cfg
        };
        assert_eq!(off.for_inliers(25).position_noise_m, 0.08);
    }

    #[test]
    fn a_frame_whose_render_matches_it_badly_moves_the_track_less() {
        let cfg = MotionConfig {
            position_noise_m: 0.08,
            reference_ncc: 0.6,
            ..MotionConfig::default()
        };
        assert!((cfg.for_ncc(0.6).position_noise_m - 0.08).abs() < 1e-12);
        // NCC 0.2: twice the residual, sqrt(2) times the spread.
        let bad = cfg.for_ncc(0.2).position_noise_m;
        assert!((bad - 0.08 * 2f64.sqrt()).abs() < 1e-12, "{bad}");
        let good = cfg.for_ncc(0.8).position_noise_m;
        assert!(good < 0.08, "{good}");
        let (a, b) = (
            cfg.for_ncc(0.3).along_gains(0.1).unwrap(),
            cfg.for_ncc(0.7).along_gains(0.1).unwrap(),
        );
        assert!(a[0] < b[0], "{a} against {b}");
        // It composes with the inliers' scaling.
        let both = MotionConfig {
            reference_inliers: 100,
            ..cfg
        }
        .for_measurement(25, 0.2, None);
        assert!((both.position_noise_m - 0.16 * 2f64.sqrt()).abs() < 1e-12);
        // Off, or a frame that was not rendered: the noise as set.
        let off = MotionConfig {
            reference_ncc: 0.0,
            ..cfg
        };
        assert_eq!(off.for_ncc(0.2).position_noise_m, 0.08);
        assert_eq!(cfg.for_ncc(f64::NAN).position_noise_m, 0.08);
        assert_eq!(cfg.for_ncc(1.0).position_noise_m, 0.08);
        assert!(MotionConfig {
            reference_ncc: 1.0,
            ..cfg
        }
        .check()
        .is_err());
        assert!(MotionConfig {
            reference_ncc: f64::NAN,
            ..cfg
        }
        .check()
        .is_err());
    }

    #[test]
    fn a_frame_whose_renders_disagree_moves_the_track_less_where_they_do() {
        let cfg = MotionConfig {
            position_noise_m: 0.08,
            reference_inliers: 100,
            noise_from_step_scatter: true,
            ..MotionConfig::default()
        };
        // The steps agreed across and up and down, and scattered 12 cm along the view.
        let scatter = Some([0.0, 0.0, 0.12]);
        let m = cfg.for_measurement(25, f64::NAN, scatter);
        // 16 cm from the inliers, 12 from the scatter: 20 cm along the view.
        assert!((m.position_noise_m - 0.16).abs() < 1e-12);
        assert!(
            (m.noise_along(2) - 0.2).abs() < 1e-12,
            "{:?}",
            m.axis_factor
        );
        assert_eq!(m.noise_along(0), 0.16);
        let (scattered, _) = m.gains(0.1);
        let (alike, _) = cfg.for_inliers(25).gains(0.1);
        assert_eq!(scattered[0], alike[0]);
        let (g, g_alike) = (
            m.along_gains(0.1).unwrap(),
            cfg.for_inliers(25).along_gains(0.1).unwrap(),
        );
        assert!(g[0] < g_alike[0], "{g} against {g_alike}");
        // Scattered up and down instead: the road holds the height harder.
        let held = MotionConfig {
            camera_height_m: 1.6,
            ..cfg
        };
        let level =
            crate::geom::kitti360::level_camera(nalgebra::Vector3::new(4.0, -1.0, 1.72), 0.4);
        let z = |s: [f64; 3]| {
            held.for_measurement(100, f64::NAN, Some(s))
                .held_to_road(&level, 0.0)
                .centre()
                .z
        };
        assert!(z([0.0, 0.1, 0.0]) < z([0.0, 0.0, 0.0]));
        // Off, or without a scatter: the noise as set.
        let off = MotionConfig {
            noise_from_step_scatter: false,
            ..cfg
        };
        assert_eq!(
            off.for_measurement(25, f64::NAN, scatter).axis_factor,
            [1.0; 3]
        );
        assert_eq!(
            cfg.for_measurement(25, f64::NAN, None).axis_factor,
            [1.0; 3]
        );
    }

    #[test]
    fn a_measured_height_is_pulled_to_the_camera_height_above_the_road() {
        let measured =
            crate::geom::kitti360::level_camera(nalgebra::Vector3::new(4.0, -1.0, 1.72), 0.4);
        let held = MotionConfig {
            position_noise_m: 0.08,
            camera_height_m: 1.6,
            road_noise_m: 0.02,
            ..MotionConfig::default()
        };
        // The road at 0.02: the camera belongs at 1.62, PnP says 10 cm higher.
        let p = held.held_to_road(&measured, 0.02);
        let c = p.centre();
        // Weighed 0.08 against 0.02: 1/17 of the 10 cm is left.
        assert!((c.z - (1.62 + 0.1 / 17.0)).abs() < 1e-9, "{}", c.z);
        assert_eq!((c.x, c.y), (4.0, -1.0));
        let (_, turned) = pose_delta(&measured, &p);
        assert!(turned < 1e-9, "the orientation as measured");
        let off = MotionConfig::default();
        assert_eq!(off.held_to_road(&measured, 0.02), measured);
    }

    #[test]
    fn the_first_velocity_of_a_car_moves_along_its_view() {
        use crate::geom::kitti360::level_camera;
        use nalgebra::Vector3;
        // 1.5 m along a road heading 30 degrees, turning 1 degree, the second pose 8 cm
        // off to one side and 3 cm up in its noise.
        let heading = 30f64.to_radians();
        let last = level_camera(Vector3::new(0.0, 0.0, 1.6), heading);
        let ahead = Vector3::new(heading.cos(), heading.sin(), 0.0) * 1.5;
        let side = Vector3::new(-heading.sin(), heading.cos(), 0.0) * 0.08;
        let measured = level_camera(
            Vector3::new(0.0, 0.0, 1.63) + ahead + side,
            heading + 1f64.to_radians(),
        );
        let car = MotionConfig::default().first_velocity(&last, &measured, 0.1);
        assert_eq!((car[0], car[1]), (0.0, 0.0), "{car}");
        assert!((car[2] - 15.0).abs() < 0.1, "{car}");
        assert!(
            (car[4].abs() - 1f64.to_radians() / 0.1).abs() < 1e-3,
            "{car}"
        );
        let handheld = MotionConfig {
            first_velocity_along_only: false,
            ..MotionConfig::default()
        }
        .first_velocity(&last, &measured, 0.1);
        assert!(
            handheld[0].abs() > 0.5 && handheld[1].abs() > 0.2,
            "{handheld}"
        );
    }

    #[test]
    fn one_bad_measurement_moves_the_track_a_bounded_step() {
        let dt = 0.1;
        let velocity = Motion::steady(Vector6::new(0.0, 0.0, 10.0, 0.0, 0.0, 0.0));
        let predicted = CameraToWorld(Se3::identity());
        // A refinement that slid 1.5 m sideways.
        let bad = CameraToWorld(Se3::exp(&Vector6::new(1.5, 0.0, 0.0, 0.0, 0.0, 0.0)));
        let gated = MotionConfig::default();
        let open = MotionConfig {
            innovation_gate: 0.0,
            ..gated
        };
        let (p_gated, _) = gated.update(&predicted, &velocity, &bad, dt);
        let (p_open, _) = open.update(&predicted, &velocity, &bad, dt);
        let (alpha, _) = gated.gains(dt);
        let step = |p: &CameraToWorld| p.0.translation().x;
        let bound = alpha[0] * gated.innovation_gate * gated.position_noise_m;
        assert!((step(&p_gated) - bound).abs() < 1e-9, "{}", step(&p_gated));
        assert!((step(&p_open) - alpha[0] * 1.5).abs() < 1e-9);
        // A measurement inside the gate is taken as it is.
        let near = CameraToWorld(Se3::exp(&Vector6::new(0.05, 0.0, 0.0, 0.0, 0.0, 0.0)));
        let (a, _) = gated.update(&predicted, &velocity, &near, dt);
        let (b, _) = open.update(&predicted, &velocity, &near, dt);
        assert!((step(&a) - step(&b)).abs() < 1e-12);
    }

    /// `truth` measured with a position noise uniform within `spread` an axis (camera frame),
    /// and that noise.
    fn measure(
        truth: &CameraToWorld,
        spread: f64,
        rng: &mut impl Rng,
    ) -> (CameraToWorld, nalgebra::Vector3<f64>) {
        let noise = nalgebra::Vector3::from_fn(|_, _| rng.random_range(-spread..spread));
        let twist = Vector6::new(noise.x, noise.y, noise.z, 0.0, 0.0, 0.0);
        (CameraToWorld(truth.0.compose(&Se3::exp(&twist))), noise)
    }

    #[test]
    fn the_filter_follows_a_turning_car_without_lag_and_cuts_the_noise() {
        // A car at 10 m/s turning at 0.3 rad/s: a constant twist in the camera frame
        // (z forward, y down).
        let truth_v = Motion::steady(Vector6::new(0.0, 0.0, 10.0, 0.0, -0.3, 0.0));
        let dt = 0.1;
        let cfg = MotionConfig::default();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let mut truth = CameraToWorld(Se3::identity());
        let mut pose = truth;
        // It starts from a wrong velocity, which it has to learn.
        let mut velocity = Motion::steady(Vector6::new(0.0, 0.0, 8.0, 0.0, -0.2, 0.0));
        let (mut raw, mut filtered) = (0.0, 0.0);
        let mut bias = nalgebra::Vector3::zeros();
        let n = 200;
        for i in 0..n + 50 {
            truth = MotionConfig::default().predict(&truth, &truth_v, dt);
            let (measured, _) = measure(&truth, 0.1, &mut rng);
            let predicted = cfg.predict(&pose, &velocity, dt);
            (pose, velocity) = cfg.update(&predicted, &velocity, &measured, dt);
            if i < 50 {
                continue;
            }
            raw += pose_delta(&truth, &measured).0.powi(2);
            filtered += pose_delta(&truth, &pose).0.powi(2);
            bias += truth.0.inverse().compose(&pose.0).translation();
        }
        // A constant turn is what the model predicts: no lag.
        let bias = bias / n as f64;
        assert!(bias.norm() < 0.02, "{bias}");
        let (raw, filtered) = ((raw / n as f64).sqrt(), (filtered / n as f64).sqrt());
        assert!(
            filtered < 0.75 * raw,
            "filtered {filtered} m against {raw} m"
        );
        assert!(
            (velocity.velocity - truth_v.velocity).norm() < 0.5,
            "{velocity:?}"
        );
    }

    /// RMS position error of a filter `cfg` over a car whose rear axle drives at 5 m/s
    /// straight for 2 s, turns a quarter at 0.65 rad/s, then drives straight, with its camera
    /// at `rig` from that axle; measured every 0.1 s with 3 cm of noise an axis. Judged from
    /// the turn's start to a second after its end.
    fn quarter_turn(cfg: &MotionConfig, rig: [f64; 3]) -> f64 {
        let dt = 0.1;
        let truth_cfg = MotionConfig {
            pivot_m: rig,
            ..MotionConfig::default()
        };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let mut truth = CameraToWorld(Se3::identity());
        let straight = Motion::steady(Vector6::new(0.0, 0.0, 5.0, 0.0, 0.0, 0.0));
        let turning = Motion::steady(Vector6::new(0.0, 0.0, 5.0, 0.0, -0.65, 0.0));
        let (mut pose, mut m) = (truth, straight);
        let (mut sq, mut n) = (0.0, 0.0);
        for i in 0..70 {
            let turns = (20..44).contains(&i);
            truth = truth_cfg.predict(&truth, if turns { &turning } else { &straight }, dt);
            let (measured, _) = measure(&truth, 0.03, &mut rng);
            let predicted = cfg.predict(&pose, &m, dt);
            (pose, m) = cfg.update(&predicted, &m, &measured, dt);
            if (20..54).contains(&i) {
                sq += pose_delta(&truth, &pose).0.powi(2);
                n += 1.0;
            }
        }
        (sq / n).sqrt()
    }

    #[test]
    fn a_car_turns_about_its_rear_axle_not_its_camera() {
        // The synthetic rig's camera: 1.3 m ahead of the IMU that the drives steer, 0.25 m
        // left of it and 0.7 m above.
        let rig = [0.25, 0.7, -1.3];
        let about_axle = MotionConfig {
            pivot_m: rig,
            ..MotionConfig::default()
        };
        let about_camera = MotionConfig::default();
        let (a, c) = (
            quarter_turn(&about_axle, rig),
            quarter_turn(&about_camera, rig),
        );
        // About the camera the filter takes the camera's sideways swing into and out of the
        // turn (0.85 m/s) for a slide it hardly believes in, and lags it (4.1 cm RMS against
        // 1.9 here).
        assert!(a < 0.6 * c, "about the axle {a} m, about the camera {c} m");
        assert!(a < 0.03, "{a}");
        // A camera that does turn about itself is tracked as before by the default.
        assert!(quarter_turn(&about_camera, [0.0; 3]) < 0.03);
        assert!(MotionConfig {
            pivot_m: [0.0, f64::NAN, 0.0],
            ..MotionConfig::default()
        }
        .check()
        .is_err());
    }

    /// RMS error, mean along-road lead and the measurements' RMS error over a car braking
    /// at 3 m/s^2 from 17 m/s for 4 s, measured every 0.1 s with 8 cm of noise an axis.
    fn braking(cfg: &MotionConfig) -> (f64, f64, f64) {
        let dt = 0.1;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let mut truth = CameraToWorld(Se3::identity());
        let mut truth_m = Motion::steady(Vector6::new(0.0, 0.0, 17.0, 0.0, 0.0, 0.0));
        let mut pose = truth;
        let mut m = truth_m;
        let (mut sq, mut lead, mut raw, mut n) = (0.0, 0.0, 0.0, 0.0);
        for i in 0..80 {
            // Steady for 4 s, then braking.
            truth_m.accel_along = if i < 40 { 0.0 } else { -3.0 };
            truth = MotionConfig::default().predict(&truth, &truth_m, dt);
            truth_m = truth_m.carried(dt);
            let (measured, noise) = measure(&truth, 0.14, &mut rng);
            let predicted = cfg.predict(&pose, &m, dt);
            (pose, m) = cfg.update(&predicted, &m, &measured, dt);
            // Judged once braking has gone on for a second.
            if i >= 50 {
                let e = truth.0.inverse().compose(&pose.0).translation();
                sq += e.norm_squared();
                raw += noise.norm_squared();
                lead += e.z;
                n += 1.0;
            }
        }
        ((sq / n).sqrt(), lead / n, (raw / n).sqrt())
    }

    #[test]
    fn the_filter_follows_a_braking_car_without_lag() {
        let cfg = MotionConfig {
            position_noise_m: 0.08,
            ..MotionConfig::default()
        };
        let steady = MotionConfig {
            jerk_along: 0.0,
            ..cfg
        };
        let (rms, lead, raw) = braking(&cfg);
        let (rms_cv, lead_cv, _) = braking(&steady);
        // A constant velocity runs ahead of the braking car by centimetres; tracking the
        // acceleration takes that lag away, and the noise it cuts stays cut.
        assert!(lead_cv > 0.03, "constant velocity: {lead_cv} m ahead");
        assert!(lead.abs() < 0.015, "with the acceleration: {lead} m ahead");
        assert!(
            rms < rms_cv && rms < 0.75 * raw,
            "{rms} against {rms_cv} m (measured {raw} m)"
        );
    }

    fn from_start() -> MotionConfig {
        MotionConfig {
            position_noise_m: 0.08,
            kalman_from_start: true,
            ..MotionConfig::default()
        }
    }

    #[test]
    fn gains_carried_from_the_start_settle_on_the_steady_state() {
        let (cfg, dt) = (from_start(), 0.1);
        let mut m = cfg.start(Vector6::new(0.0, 0.0, 15.0, 0.0, 0.0, 0.0), dt);
        let pose = CameraToWorld(Se3::identity());
        let first = m.spread.unwrap();
        for _ in 0..300 {
            let predicted = cfg.predict(&pose, &m, dt);
            (_, m) = cfg.update(&predicted, &m, &predicted, dt);
        }
        let spread = m.spread.unwrap();
        let (alpha, beta) = cfg.gains(dt);
        for k in 0..2 {
            let (gain, _) = cfg.kalman_step(k, &spread[k], dt);
            assert!(
                (gain[0] - alpha[k]).abs() < 1e-6,
                "axis {k}: {gain} against {alpha:?}"
            );
            assert!(
                (gain[1] * dt - beta[k]).abs() < 1e-6,
                "axis {k}: {gain} against {beta:?}"
            );
            // From the start the first pose is one measurement: a larger gain than settled.
            let (early, _) = cfg.kalman_step(k, &first[k], dt);
            assert!(
                early[0] > alpha[k] + 0.1,
                "axis {k}: {early} against {alpha:?}"
            );
        }
        let (gain, _) = cfg.kalman_step(2, &spread[2], dt);
        let along = cfg.along_gains(dt).unwrap();
        assert!((gain - along).norm() < 1e-6, "{gain} against {along}");
        // Without it the filter starts settled, as before.
        let settled = MotionConfig {
            kalman_from_start: false,
            ..cfg
        };
        assert!(settled.start(Vector6::zeros(), dt).spread.is_none());
    }

    #[test]
    fn a_frame_that_fails_widens_the_spread_and_the_next_gains() {
        let (cfg, dt) = (from_start(), 0.1);
        let mut m = cfg.start(Vector6::new(0.0, 0.0, 15.0, 0.0, 0.0, 0.0), dt);
        let pose = CameraToWorld(Se3::identity());
        for _ in 0..100 {
            let predicted = cfg.predict(&pose, &m, dt);
            (_, m) = cfg.update(&predicted, &m, &predicted, dt);
        }
        let coasted = cfg.coasted(&m, dt);
        for k in 0..3 {
            let (after, _) = cfg.kalman_step(k, &coasted.spread.unwrap()[k], dt);
            let (settled, _) = cfg.kalman_step(k, &m.spread.unwrap()[k], dt);
            assert!(after[0] > settled[0], "axis {k}: {after} against {settled}");
        }
        assert_eq!(coasted.velocity, m.carried(dt).velocity);
    }

    /// RMS position error over frames 2-11 of a car at 15 m/s measured with a noise
    /// uniform within 14 cm an axis (8 cm RMS), over 300 drives, the filter started from the
    /// first two measured poses as the tracker starts it.
    fn first_frames(cfg: &MotionConfig) -> f64 {
        let dt = 0.1;
        let truth_m = Motion::steady(Vector6::new(0.0, 0.0, 15.0, 0.0, 0.0, 0.0));
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let (mut sq, mut n) = (0.0, 0.0);
        for _ in 0..300 {
            let mut truth = CameraToWorld(Se3::identity());
            let (first, _) = measure(&truth, 0.14, &mut rng);
            truth = MotionConfig::default().predict(&truth, &truth_m, dt);
            let (mut pose, _) = measure(&truth, 0.14, &mut rng);
            let mut m = cfg.start(cfg.first_velocity(&first, &pose, dt), dt);
            for _ in 2..12 {
                truth = MotionConfig::default().predict(&truth, &truth_m, dt);
                let (measured, _) = measure(&truth, 0.14, &mut rng);
                let predicted = cfg.predict(&pose, &m, dt);
                (pose, m) = cfg.update(&predicted, &m, &measured, dt);
                sq += pose_delta(&truth, &pose).0.powi(2);
                n += 1.0;
            }
        }
        (sq / n).sqrt()
    }

    #[test]
    fn a_filter_run_from_its_first_poses_averages_the_first_frames() {
        // 0.094 against 0.111 m when written; over frames 2-59, 0.085 against 0.089 m.
        let carried = first_frames(&from_start());
        let settled = first_frames(&MotionConfig {
            kalman_from_start: false,
            ..from_start()
        });
        assert!(
            carried < 0.9 * settled,
            "from the start {carried} m against settled gains {settled} m"
        );
    }

    #[test]
    fn along_gains_grow_with_the_jerk_and_are_off_without_it() {
        let cfg = MotionConfig {
            position_noise_m: 0.08,
            ..MotionConfig::default()
        };
        let g = cfg.along_gains(0.1).unwrap();
        // Position, velocity and acceleration gains all positive, the position gain a
        // fraction.
        assert!(g[0] > 0.0 && g[0] < 1.0 && g[1] > 0.0 && g[2] > 0.0, "{g}");
        let off = MotionConfig {
            jerk_along: 0.0,
            ..cfg
        };
        assert!(off.along_gains(0.1).is_none());
        // More jerk (a livelier car) against the same noise: larger gains.
        let lively = MotionConfig {
            jerk_along: 20.0,
            ..cfg
        };
        let h = lively.along_gains(0.1).unwrap();
        assert!(h[0] > g[0] && h[2] > g[2], "{h} against {g}");
    }
}
