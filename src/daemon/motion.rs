//! The tracker's motion model: one error-state Kalman filter on SE(3).
//!
//! The state is the vehicle's pose (vehicle to world), its twist per second in its own frame
//! and, for a car, its acceleration along the road. The covariance of their errors is always
//! carried: 13 x 13, the pose's error a right perturbation (translation first, then rotation,
//! as [`Se3::exp`] takes a twist), then the twist's, then the acceleration's.
//!
//! The vehicle is the rig's own frame ([`Rig`]): for KITTI-360 the IMU of
//! `calib_cam_to_pose.txt`, the point the car turns about, with camera-like axes (x right,
//! y down, z forward); without a rig the camera is the vehicle. The prediction is a constant
//! twist; what it cannot know (the accelerations, the along-road jerk) spreads as the
//! platform's physics says ([`Platform`]).
//!
//! Each measured camera pose brings its own 6 x 6 covariance, the PnP fit's `s^2 (J^T J)^-1`.
//! The map's own errors are far larger than the fit's residuals imply, so the filter adds a
//! variance per camera axis that it learns online from its innovations ([`ModelError`]); the
//! noise is taken as a Student-t's, and a car's wheels roll (its velocity across and up and
//! down is measured as zero at every prediction). The road's height under the camera is a
//! seventh, scalar measurement in the same update. One chi-square test of the innovation
//! against `H P H^T + R` gates the update: a rejected measurement leaves the prediction,
//! which the tracker coasts on.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3, Vector6};

use crate::geom::{CameraToWorld, Se3};

/// The error state's size: pose 6, twist 6, along-road acceleration 1.
pub const STATE: usize = 13;
pub type Covariance = SMatrix<f64, STATE, STATE>;
/// A 6 x 6 pose covariance (translation first).
pub type PoseCovariance = SMatrix<f64, 6, 6>;
/// The measurement: a pose (6) and the road's height (1; zero weight when there is none).
const MEASURED: usize = 7;
const ACCEL: usize = 12;

/// The probability under which the innovation's chi-square test keeps a measurement: one in
/// a thousand consistent measurements is refused.
pub const GATE_PROBABILITY: f64 = 0.999;

/// The degrees of freedom of the Student-t distribution the measurement noise is taken to
/// follow (heavy tails, with a finite variance and kurtosis).
pub const STUDENT_NU: f64 = 4.0;

/// The spread (1 sigma, metres) of the map's road height under the camera against the
/// camera's calibrated height: the road grid's own error and the car's heave on its springs.
pub const ROAD_NOISE_M: f64 = 0.02;

/// What the camera rides on, for the physics of its motion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Platform {
    /// A road vehicle: it brakes and speeds up for seconds at a time (the acceleration along
    /// the road is a state, driven by a jerk), and hardly slides sideways or leaves its road.
    Car,
    /// A hand-held camera: it accelerates every way alike, and turns every way.
    Handheld,
}

/// The spreads (1 sigma) of what the prediction cannot know, per second, along the vehicle's
/// x (across), y (down), z (along) axes and about them.
struct Physics {
    /// m/s^2 (for a car, the along-road one is the acceleration state's starting spread).
    accel: [f64; 3],
    /// rad/s^2: a car hardly pitches or rolls, and its yaw rate changes as it steers. The
    /// step at a corner (0 to 38 degrees a second within a frame on the synthetic revisit)
    /// is not this noise's to cover: a pose the prediction refuses is tested again with the
    /// rate unknown ([`MotionModel::update_or_turn`]). At 4 rad/s^2 for yaw the rate's gain
    /// came near 2/dt with frames 0.5 s apart, and the rate rang after each turn
    /// (docs/results.md, "the yaw rate's noise").
    angular: [f64; 3],
    /// m/s^3 along the road: a car takes about half a second to brake from 0 to 3 m/s^2.
    /// 0: no acceleration state.
    jerk_along: f64,
    /// The twist's spread before any measurement of it: m/s (a car's speed is anything up
    /// to 20 m/s along its road, well under 1 m/s across and up), then rad/s.
    start_twist: [f64; 6],
    /// A car's wheels roll, they do not slide: its velocity across (x) and up and down (y)
    /// in its own frame is zero but for tyre slip and the springs' heave (m/s, 1 sigma), a
    /// pseudo-measurement at every prediction (the non-holonomic constraint of vehicle
    /// navigation). None for a platform that moves every way.
    sideslip: Option<[f64; 2]>,
}

impl Platform {
    fn physics(self) -> Physics {
        match self {
            Platform::Car => Physics {
                accel: [1.0, 0.5, 3.0],
                angular: [0.5, 1.0, 0.5],
                jerk_along: 5.0,
                start_twist: [0.5, 0.5, 20.0, 0.2, 0.7, 0.2],
                sideslip: Some([0.1, 0.05]),
            },
            Platform::Handheld => Physics {
                accel: [1.0; 3],
                angular: [2.0; 3],
                jerk_along: 0.0,
                start_twist: [0.5, 0.5, 0.5, 1.0, 1.0, 1.0],
                sideslip: None,
            },
        }
    }
}

/// The rig: where the camera sits on the vehicle, and what the vehicle is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rig {
    /// Camera (rectified camera 0) to vehicle.
    pub camera_to_vehicle: Se3,
    pub platform: Platform,
    /// The camera's calibrated height above the road, metres (0: not held to the road).
    pub camera_height_m: f64,
}

impl Rig {
    /// A car whose camera is its vehicle frame (no calibration says otherwise).
    pub fn car_camera(camera_height_m: f64) -> Rig {
        Rig {
            camera_to_vehicle: Se3::identity(),
            platform: Platform::Car,
            camera_height_m,
        }
    }

    /// A hand-held camera: the camera is the vehicle, and there is no road.
    pub fn handheld() -> Rig {
        Rig {
            camera_to_vehicle: Se3::identity(),
            platform: Platform::Handheld,
            camera_height_m: 0.0,
        }
    }
}

/// The filter's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    /// Vehicle to world.
    pub pose: Se3,
    /// Per second, in the vehicle's frame, translation first.
    pub twist: Vector6<f64>,
    /// m/s^2 along the vehicle's z (0 for a platform without it).
    pub accel_along: f64,
    pub cov: Covariance,
    /// Measurements taken since the start (the velocity is known from the first on).
    pub updates: u32,
}

/// The map's own error, which the fit's covariance leaves out: a variance per camera axis
/// (x, y, z in m^2, then rotations about them in rad^2) added to each measurement's, learned
/// online from the innovations (covariance matching, as Sage and Husa's adaptive filter): an
/// axis whose innovations spread more than `H P H^T + R` says gets more.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ModelError {
    pub variance: [f64; 6],
    /// Innovations learned from so far.
    pub samples: u32,
}

/// How fast the model error follows the innovations once it has seen 1 / rate of them: about
/// the last 1 / rate measurements. Before that it is their plain mean, so that the first
/// frames, whose model error is unknown, are not taken at the fit's word for long.
const LEARNING_RATE: f64 = 0.1;

impl ModelError {
    /// One step towards the variance that explains axis by axis the innovation `y` (camera
    /// frame) beyond the prediction's spread `predicted` and the fit's `fit`. Each squared
    /// innovation counts at most up to the gate's sigmas, so one outlier moves it a bounded
    /// step.
    fn learn(&mut self, y: &Vector6<f64>, predicted: &PoseCovariance, fit: &PoseCovariance) {
        let cap = chi_square_quantile(GATE_PROBABILITY, 1);
        self.samples = self.samples.saturating_add(1);
        let rate = (1.0 / self.samples as f64).max(LEARNING_RATE);
        for k in 0..6 {
            let known = predicted[(k, k)] + fit[(k, k)];
            let expected = known + self.variance[k];
            let sq = (y[k] * y[k]).min(cap * expected);
            if sq.is_finite() {
                let target = (sq - known).max(0.0);
                self.variance[k] += rate * (target - self.variance[k]);
            }
        }
    }

    /// The fit's covariance `cov` with the model error added.
    fn apply(&self, cov: &PoseCovariance) -> PoseCovariance {
        cov + PoseCovariance::from_diagonal(&Vector6::from(self.variance))
    }
}

/// One measured camera pose.
#[derive(Debug, Clone, Copy)]
pub struct Measurement {
    pub pose: CameraToWorld,
    /// Its fit's covariance: a right perturbation in the camera's frame, translation first.
    pub covariance: PoseCovariance,
    /// The map's road height (world z) under the camera, where the rig holds it.
    pub road_z: Option<f64>,
}

/// What the gate made of a measurement.
#[derive(Debug, Clone, Copy)]
pub struct Verdict {
    /// The normalised innovation squared and its degrees of freedom.
    pub nis: f64,
    pub dof: usize,
    /// The translation's, the rotation's and the road's own parts of it (3, 3 and 1 degrees
    /// of freedom; the road's 0 without one).
    pub parts: [f64; 3],
    pub accepted: bool,
}

/// The chi-square quantile for probability `p` and `k` degrees of freedom (Wilson and
/// Hilferty's cube-root normal approximation; within 2% for k >= 3 at these p).
pub fn chi_square_quantile(p: f64, k: usize) -> f64 {
    let k = k as f64;
    let a = 2.0 / (9.0 * k);
    (k * (1.0 - a + normal_quantile(p) * a.sqrt()).powi(3)).max(0.0)
}

/// The standard normal quantile (Acklam's rational approximation, relative error < 1.2e-9).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383_577_518_672_69e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p <= 0.0 || p >= 1.0 {
        return if p <= 0.0 {
            f64::NEG_INFINITY
        } else {
            f64::INFINITY
        };
    }
    if p < 0.02425 {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - 0.02425 {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// The skew-symmetric matrix of `v`.
fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    v.cross_matrix()
}

/// The adjoint of `t` on twists (translation first): `t exp(xi) t^-1 = exp(Ad(t) xi)`.
pub fn adjoint(t: &Se3) -> PoseCovariance {
    let r = t.rotation();
    let mut ad = PoseCovariance::zeros();
    ad.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    ad.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    ad.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(hat(&t.translation()) * r));
    ad
}

/// The right Jacobian of SE(3) at twist `xi` (translation first): `exp(xi + d) ~ exp(xi)
/// exp(J_r(xi) d)`; `J_r(xi) = J_l(-xi)`, the left one in Barfoot's closed form.
pub fn right_jacobian(xi: &Vector6<f64>) -> PoseCovariance {
    let rho = -Vector3::new(xi[0], xi[1], xi[2]);
    let phi = -Vector3::new(xi[3], xi[4], xi[5]);
    let (r, p) = (hat(&rho), hat(&phi));
    let theta = phi.norm();
    let (a, b, c, d) = if theta < 1e-4 {
        // The series' first terms.
        (0.5, 1.0 / 6.0, 1.0 / 24.0, 1.0 / 120.0)
    } else {
        let (t2, s, co) = (theta * theta, theta.sin(), theta.cos());
        (
            0.5,
            (theta - s) / (t2 * theta),
            (t2 + 2.0 * co - 2.0) / (2.0 * t2 * t2),
            (2.0 * theta - 3.0 * s + theta * co) / (2.0 * t2 * t2 * theta),
        )
    };
    let q = a * r
        + b * (p * r + r * p + p * r * p)
        + c * (p * p * r + r * p * p - 3.0 * p * r * p)
        + d * (p * r * p * p + p * p * r * p);
    let jl = if theta < 1e-8 {
        Matrix3::identity() + 0.5 * p
    } else {
        let t2 = theta * theta;
        Matrix3::identity()
            + (1.0 - theta.cos()) / t2 * p
            + (theta - theta.sin()) / (t2 * theta) * p * p
    };
    let mut j = PoseCovariance::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&jl);
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&jl);
    j.fixed_view_mut::<3, 3>(0, 3).copy_from(&q);
    j
}

/// A right-perturbation covariance of a pose `t`, translation first, as the covariance of its
/// position (world axes, metres) and of a rotation about the world's axes (radians): the
/// order and frame of ROS's `geometry_msgs/PoseWithCovariance`.
pub fn in_world_axes(t: &Se3, cov: &PoseCovariance) -> PoseCovariance {
    let r = t.rotation();
    let mut j = PoseCovariance::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    j * cov * j.transpose()
}

/// The motion model of one rig.
#[derive(Debug, Clone, Copy)]
pub struct MotionModel {
    pub rig: Rig,
}

impl MotionModel {
    pub fn new(rig: Rig) -> MotionModel {
        MotionModel { rig }
    }

    fn physics(&self) -> Physics {
        self.rig.platform.physics()
    }

    fn vehicle_to_camera(&self) -> Se3 {
        self.rig.camera_to_vehicle.inverse()
    }

    /// The camera's pose when the vehicle is at `state`.
    pub fn camera(&self, state: &State) -> CameraToWorld {
        CameraToWorld(state.pose.compose(&self.rig.camera_to_vehicle))
    }

    /// The vehicle's pose when the camera is at `camera`.
    fn vehicle(&self, camera: &CameraToWorld) -> Se3 {
        camera.0.compose(&self.vehicle_to_camera())
    }

    /// A camera-frame pose covariance as the vehicle's.
    fn in_vehicle_frame(&self, cov: &PoseCovariance) -> PoseCovariance {
        let ad = adjoint(&self.rig.camera_to_vehicle);
        ad * cov * ad.transpose()
    }

    /// The camera pose's covariance at `state`: a right perturbation in the camera's frame,
    /// translation first.
    pub fn camera_covariance(&self, state: &State) -> PoseCovariance {
        let ad = adjoint(&self.vehicle_to_camera());
        let p = state.cov.fixed_view::<6, 6>(0, 0).into_owned();
        symmetric(&(ad * p * ad.transpose()))
    }

    /// The filter started at a first measured pose, its covariance with `model_error`: its twist
    /// unknown but for the platform's spread.
    pub fn start(&self, m: &Measurement, model_error: &ModelError) -> State {
        let p = self.physics();
        let mut cov = Covariance::zeros();
        cov.fixed_view_mut::<6, 6>(0, 0)
            .copy_from(&self.in_vehicle_frame(&model_error.apply(&m.covariance)));
        for k in 0..6 {
            cov[(6 + k, 6 + k)] = p.start_twist[k].powi(2);
        }
        if p.jerk_along > 0.0 {
            cov[(ACCEL, ACCEL)] = p.accel[2].powi(2);
        }
        State {
            pose: self.vehicle(&m.pose),
            twist: Vector6::zeros(),
            accel_along: 0.0,
            cov: symmetric(&cov),
            updates: 0,
        }
    }

    /// The twist unmeasured again (a clock that jumped says nothing about the motion), the
    /// pose kept.
    pub fn forget_motion(&self, state: &State) -> State {
        let p = self.physics();
        let mut s = *state;
        s.twist = Vector6::zeros();
        s.accel_along = 0.0;
        for i in 6..STATE {
            for j in 0..STATE {
                s.cov[(i, j)] = 0.0;
                s.cov[(j, i)] = 0.0;
            }
        }
        for k in 0..6 {
            s.cov[(6 + k, 6 + k)] = p.start_twist[k].powi(2);
        }
        if p.jerk_along > 0.0 {
            s.cov[(ACCEL, ACCEL)] = p.accel[2].powi(2);
        }
        s.updates = 0;
        s
    }

    /// The rotation rate unmeasured again, the rest kept: the state a manoeuvre the white
    /// angular acceleration does not cover would leave (the synthetic revisit's yaw rate
    /// steps from 0 to 38 degrees a second within a frame at its turn, and back to 0 within
    /// one at its end, as the second town's does). Its rates take their starting value and
    /// spread (zero, the platform's), uncorrelated with the rest, as at the start: unknown
    /// is not the rate the turn had. At a turn's end the test again then predicts the
    /// straight road; kept at the turn's rate, it predicted the turn going on.
    pub fn forget_turn(&self, state: &State) -> State {
        let p = self.physics();
        let mut s = *state;
        // The twist is the state's 6..12, translation first: its rates are 3..6 of it.
        for k in 3..6 {
            s.twist[k] = 0.0;
            let i = 6 + k;
            for j in 0..STATE {
                s.cov[(i, j)] = 0.0;
                s.cov[(j, i)] = 0.0;
            }
            s.cov[(i, i)] = p.start_twist[k].powi(2);
        }
        s
    }

    /// The state `dt` seconds on: the twist held (and the acceleration carried into it), the
    /// covariance grown by the platform's spreads.
    pub fn predict(&self, s: &State, dt: f64) -> State {
        let dt = dt.max(0.0);
        let p = self.physics();
        let mut u = s.twist * dt;
        u[2] += s.accel_along * dt * dt / 2.0;
        let mut f = Covariance::identity();
        f.fixed_view_mut::<6, 6>(0, 0)
            .copy_from(&adjoint(&Se3::exp(&-u)));
        // A twist's error moves the pose by the right Jacobian of the step: over a long
        // interval a pitch rate's error bends a fast car's path up or down by v w dt^2 / 2.
        f.fixed_view_mut::<6, 6>(0, 6)
            .copy_from(&(right_jacobian(&u) * dt));
        if p.jerk_along > 0.0 {
            f[(2, ACCEL)] = dt * dt / 2.0;
            f[(8, ACCEL)] = dt;
        }
        let mut cov = f * s.cov * f.transpose();
        // The white acceleration held over the interval (per axis), or along a car's road the
        // white jerk.
        for k in 0..6 {
            let mut g = SVector::<f64, STATE>::zeros();
            if k == 2 && p.jerk_along > 0.0 {
                g[2] = dt.powi(3) / 6.0;
                g[8] = dt * dt / 2.0;
                g[ACCEL] = dt;
                g *= p.jerk_along;
            } else {
                let sigma = if k < 3 { p.accel[k] } else { p.angular[k - 3] };
                g[k] = dt * dt / 2.0 * sigma;
                g[6 + k] = dt * sigma;
            }
            cov += g * g.transpose();
        }
        let mut twist = s.twist;
        twist[2] += s.accel_along * dt;
        let predicted = State {
            pose: s.pose.compose(&Se3::exp(&u)),
            twist,
            accel_along: s.accel_along,
            cov: symmetric(&cov),
            updates: s.updates,
        };
        match p.sideslip {
            Some(sigma) => rolling(&predicted, sigma),
            None => predicted,
        }
    }

    /// The measurement's innovation, its Jacobian and its noise at the predicted `s`. The
    /// seventh row is the road's height, zero (and of unit noise, so it weighs nothing)
    /// where there is none.
    #[allow(clippy::type_complexity)]
    fn linearise(
        &self,
        s: &State,
        m: &Measurement,
        model_error: &ModelError,
    ) -> (
        SVector<f64, MEASURED>,
        SMatrix<f64, MEASURED, STATE>,
        SMatrix<f64, MEASURED, MEASURED>,
        usize,
    ) {
        let mut y = SVector::<f64, MEASURED>::zeros();
        let mut h = SMatrix::<f64, MEASURED, STATE>::zeros();
        let mut r = SMatrix::<f64, MEASURED, MEASURED>::zeros();
        let pose_y = s.pose.inverse().compose(&self.vehicle(&m.pose)).log();
        y.fixed_rows_mut::<6>(0).copy_from(&pose_y);
        h.fixed_view_mut::<6, 6>(0, 0)
            .copy_from(&PoseCovariance::identity());
        r.fixed_view_mut::<6, 6>(0, 0)
            .copy_from(&self.in_vehicle_frame(&model_error.apply(&m.covariance)));
        r[(6, 6)] = 1.0;
        let held = self.rig.camera_height_m > 0.0;
        let dof = match (held, m.road_z) {
            (true, Some(z)) => {
                // The camera's centre, c = R t_vc + t, moves by R drho - R [t_vc]x dphi.
                let rot = s.pose.rotation();
                let t_vc = self.rig.camera_to_vehicle.translation();
                let centre = s.pose.transform_point(&t_vc);
                y[6] = z + self.rig.camera_height_m - centre.z;
                let dp = rot.row(2).into_owned();
                let dr = -(rot * hat(&t_vc)).row(2).into_owned();
                h.fixed_view_mut::<1, 3>(6, 0).copy_from(&dp);
                h.fixed_view_mut::<1, 3>(6, 3).copy_from(&dr);
                r[(6, 6)] = ROAD_NOISE_M.powi(2);
                7
            }
            _ => 6,
        };
        (y, h, r, dof)
    }

    /// [`MotionModel::update`] of `predicted`; where its test refuses `m` and `from` is the
    /// state `predicted` was predicted from `dt` earlier, the same test once more against
    /// that prediction made with the rotation rate unknown ([`MotionModel::forget_turn`]): a
    /// turn's first frame tracked at 10 Hz, 0.3 s into a yaw rate that stepped within a
    /// frame, is far from a prediction that held the car straight. Returns the state, the
    /// first test's verdict, and whether the turn's test took the pose; the model error
    /// learns from the first test only.
    pub fn update_or_turn(
        &self,
        from: Option<(&State, f64)>,
        predicted: &State,
        m: &Measurement,
        model_error: &mut ModelError,
    ) -> (State, Verdict, bool) {
        let (state, verdict) = self.update(predicted, m, model_error);
        let Some((before, dt)) = from.filter(|_| !verdict.accepted) else {
            return (state, verdict, false);
        };
        let turning = self.predict(&self.forget_turn(before), dt);
        let (turned, v) = self.update(&turning, m, &mut model_error.clone());
        if v.accepted {
            (turned, verdict, true)
        } else {
            (state, verdict, false)
        }
    }

    /// The predicted state `s` updated by measurement `m`, or left as it is when the
    /// innovation fails the chi-square test; `model_error` learns from the innovation either
    /// way.
    pub fn update(
        &self,
        s: &State,
        m: &Measurement,
        model_error: &mut ModelError,
    ) -> (State, Verdict) {
        let (y, h, r, dof) = self.linearise(s, m, model_error);
        let ph = s.cov * h.transpose();
        let innovation_cov = symmetric(&(h * ph + r));
        let Some(s_inv) = innovation_cov.try_inverse() else {
            let verdict = Verdict {
                nis: f64::INFINITY,
                dof,
                parts: [f64::INFINITY; 3],
                accepted: false,
            };
            return (*s, verdict);
        };
        let nis = (y.transpose() * s_inv * y)[(0, 0)];
        // The pose's innovation and predicted spread in the camera's frame, for the model
        // error, whose axes are the camera's.
        // The gate needs a calibrated innovation spread: while the model error is still its
        // first samples' mean, every measurement is taken (and weighed as a Student-t's).
        let calibrated = model_error.samples as f64 >= 1.0 / LEARNING_RATE;
        let to_camera = adjoint(&self.vehicle_to_camera());
        let y_camera = to_camera * y.fixed_rows::<6>(0);
        let hph = (h * ph).fixed_view::<6, 6>(0, 0).into_owned();
        let predicted = to_camera * hph * to_camera.transpose();
        model_error.learn(&y_camera, &predicted, &m.covariance);
        let block = |o: usize| {
            let sb = innovation_cov.fixed_view::<3, 3>(o, o).into_owned();
            let yb = y.fixed_rows::<3>(o).into_owned();
            sb.try_inverse()
                .map_or(f64::NAN, |i| (yb.transpose() * i * yb)[(0, 0)])
        };
        let road = y[6] * y[6] / innovation_cov[(6, 6)];
        let accepted =
            nis.is_finite() && (!calibrated || nis <= chi_square_quantile(GATE_PROBABILITY, dof));
        let verdict = Verdict {
            nis,
            dof,
            parts: [block(0), block(3), road],
            accepted,
        };
        if !accepted {
            return (*s, verdict);
        }
        // The map's errors are heavy-tailed (a frame at a corner tens of centimetres off
        // among frames of a few): the measurement's noise is a Student-t's, whose update
        // widens R by (nu + NIS) / (nu + dof) for an innovation larger than its dof.
        let widen = ((STUDENT_NU + nis) / (STUDENT_NU + dof as f64)).max(1.0);
        let r = r * widen;
        let Some(s_inv) = symmetric(&(h * ph + r)).try_inverse() else {
            return (*s, verdict);
        };
        let mut state = corrected(s, &(ph * s_inv), &h, &r, &y);
        state.updates += 1;
        (state, verdict)
    }
}

/// `s` with its velocity across and up and down measured as zero, of spread `sigma` (m/s):
/// the wheels roll ([`Physics::sideslip`]).
fn rolling(s: &State, sigma: [f64; 2]) -> State {
    let mut h = SMatrix::<f64, 2, STATE>::zeros();
    h[(0, 6)] = 1.0;
    h[(1, 7)] = 1.0;
    let r = SMatrix::<f64, 2, 2>::from_diagonal(&nalgebra::Vector2::new(
        sigma[0] * sigma[0],
        sigma[1] * sigma[1],
    ));
    let ph = s.cov * h.transpose();
    let Some(s_inv) = (h * ph + r).try_inverse() else {
        return *s;
    };
    let y = -nalgebra::Vector2::new(s.twist[0], s.twist[1]);
    corrected(s, &(ph * s_inv), &h, &r, &y)
}

/// `s` corrected by gain `k` on innovation `y` of a measurement `h` of noise `r`: the error
/// state's step folded into the state, the covariance in Joseph's form (positive definite
/// whatever the rounding).
fn corrected<const M: usize>(
    s: &State,
    k: &SMatrix<f64, STATE, M>,
    h: &SMatrix<f64, M, STATE>,
    r: &SMatrix<f64, M, M>,
    y: &SVector<f64, M>,
) -> State {
    let dx = k * y;
    let i_kh = Covariance::identity() - k * h;
    let cov = i_kh * s.cov * i_kh.transpose() + k * r * k.transpose();
    State {
        pose: s
            .pose
            .compose(&Se3::exp(&dx.fixed_rows::<6>(0).into_owned())),
        twist: s.twist + dx.fixed_rows::<6>(6),
        accel_along: s.accel_along + dx[ACCEL],
        cov: symmetric(&cov),
        updates: s.updates,
    }
}

fn symmetric<const N: usize>(m: &SMatrix<f64, N, N>) -> SMatrix<f64, N, N> {
    (m + m.transpose()) * 0.5
}

/// The normalised estimation error squared of a position and of an orientation: the truth
/// `truth` against the estimate `est` with its camera covariance `cov` in world axes
/// ([`in_world_axes`]). Each has 3 degrees of freedom: a consistent filter averages 3.
pub fn nees(
    est: &CameraToWorld,
    truth: &CameraToWorld,
    cov: &PoseCovariance,
) -> Option<(f64, f64)> {
    let dp = truth.centre() - est.centre();
    let dr = Se3::from_rt(
        truth.0.rotation() * est.0.rotation().transpose(),
        Vector3::zeros(),
    )
    .log()
    .fixed_rows::<3>(3)
    .into_owned();
    let pp = cov.fixed_view::<3, 3>(0, 0).into_owned().try_inverse()?;
    let rr = cov.fixed_view::<3, 3>(3, 3).into_owned().try_inverse()?;
    Some((
        (dp.transpose() * pp * dp)[(0, 0)],
        (dr.transpose() * rr * dr)[(0, 0)],
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    type Rng = rand_pcg::Pcg64;

    /// A measurement of `truth` drawn from covariance `cov` (camera frame).
    fn measure(truth: &CameraToWorld, cov: &PoseCovariance, rng: &mut Rng) -> CameraToWorld {
        let l = cov.cholesky().unwrap().l();
        let z = Vector6::from_fn(|_, _| StandardNormal.sample(rng));
        CameraToWorld(truth.0.compose(&Se3::exp(&(l * z))))
    }

    fn diag(t: f64, r: f64) -> PoseCovariance {
        PoseCovariance::from_diagonal(&Vector6::new(t * t, t * t, t * t, r * r, r * r, r * r))
    }

    /// The synthetic rig's camera: 1.3 m ahead of the IMU the drives steer, 0.25 m left of it
    /// and 0.7 m above, turned a little.
    fn synthetic_rig() -> Rig {
        Rig {
            camera_to_vehicle: Se3::exp(&Vector6::new(-0.25, -0.7, 1.3, 0.01, -0.02, 0.005)),
            platform: Platform::Car,
            camera_height_m: 0.0,
        }
    }

    /// The camera of the synthetic rig on a car at 10 m/s: straight until `start`, then
    /// turning at `rate` rad/s (yaw, about the vehicle's y) for `turn_s`, then straight.
    fn corner_at(rig: &Rig, start: f64, turn_s: f64, rate: f64, t: f64) -> CameraToWorld {
        let seg = |a: f64, b: f64| (t - a).clamp(0.0, b - a);
        let leg = |d: f64, w: f64| Se3::exp(&Vector6::new(0.0, 0.0, 10.0 * d, 0.0, w * d, 0.0));
        let pose = leg(seg(0.0, start), 0.0)
            .compose(&leg(seg(start, start + turn_s), rate))
            .compose(&leg((t - start - turn_s).max(0.0), 0.0));
        CameraToWorld(pose.compose(&rig.camera_to_vehicle))
    }

    /// A car's vehicle pose over time: 12 m/s, braking at 3 m/s^2 from 2 s to 4 s, turning at
    /// 0.5 rad/s from 3 s to 5 s (yaw is about the vehicle's y, which points down).
    fn truth_at(t: f64) -> (Se3, f64) {
        let dt = 0.01;
        let mut pose = Se3::identity();
        let mut speed = 12.0;
        let mut time = 0.0;
        while time < t - 1e-9 {
            let accel = if (2.0..4.0).contains(&time) {
                -3.0
            } else {
                0.0
            };
            let yaw = if (3.0..5.0).contains(&time) {
                -0.5
            } else {
                0.0
            };
            pose = pose.compose(&Se3::exp(&Vector6::new(
                0.0,
                0.0,
                speed * dt,
                0.0,
                yaw * dt,
                0.0,
            )));
            speed += accel * dt;
            time += dt;
        }
        (pose, speed)
    }

    /// Runs the filter over 7 s of that drive, measured at 10 Hz with `fit` (the fit's
    /// covariance it reports) while the truth is off by `scale` times that; returns the RMS
    /// position error of the camera against that of the measurements, the mean position NEES
    /// and the model error learned, judged after the first second.
    fn drive(rig: Rig, fit: PoseCovariance, scale: f64, seed: u64) -> (f64, f64, f64, ModelError) {
        let model = MotionModel::new(rig);
        let mut rng = Rng::seed_from_u64(seed);
        let actual = fit * scale;
        let mut model_error = ModelError::default();
        let camera = |v: &Se3| CameraToWorld(v.compose(&rig.camera_to_vehicle));
        let first = measure(&camera(&truth_at(0.0).0), &actual, &mut rng);
        let mut state = model.start(
            &Measurement {
                pose: first,
                covariance: fit,
                road_z: None,
            },
            &model_error,
        );
        let (mut est_sq, mut raw_sq, mut nees_sum, mut n) = (0.0, 0.0, 0.0, 0.0);
        for i in 1..70 {
            let t = i as f64 * 0.1;
            let truth = camera(&truth_at(t).0);
            let measured = measure(&truth, &actual, &mut rng);
            let predicted = model.predict(&state, 0.1);
            let m = Measurement {
                pose: measured,
                covariance: fit,
                road_z: None,
            };
            // The tracker's path: a refused pose tested again with the rate unknown.
            (state, _, _) =
                model.update_or_turn(Some((&state, 0.1)), &predicted, &m, &mut model_error);
            if i >= 10 {
                let est = model.camera(&state);
                est_sq += (est.centre() - truth.centre()).norm_squared();
                raw_sq += (measured.centre() - truth.centre()).norm_squared();
                let world = in_world_axes(&est.0, &model.camera_covariance(&state));
                nees_sum += nees(&est, &truth, &world).unwrap().0;
                n += 1.0;
            }
        }
        (
            (est_sq / n).sqrt(),
            (raw_sq / n).sqrt(),
            nees_sum / n,
            model_error,
        )
    }

    #[test]
    fn the_filter_cuts_the_noise_of_a_braking_turning_car_and_is_consistent() {
        let fit = diag(0.05, 0.003);
        let mut nees = 0.0;
        for seed in 0..8 {
            let (est, raw, n, _) = drive(synthetic_rig(), fit, 1.0, seed);
            assert!(est < 0.8 * raw, "seed {seed}: {est} m against {raw} m");
            nees += n / 8.0;
        }
        // 3 degrees of freedom: a consistent filter's position NEES averages 3.
        assert!((1.5..5.0).contains(&nees), "mean position NEES {nees}");
    }

    #[test]
    fn the_model_error_learns_how_much_worse_the_map_is_than_the_fit() {
        // The measurements scatter 25 times the fit's variance (5 times its sigma).
        let fit = diag(0.01, 0.0006);
        let mut logs = 0.0;
        let mut nees = 0.0;
        for seed in 0..8 {
            let (_, _, n, model_error) = drive(synthetic_rig(), fit, 25.0, seed);
            logs += (model_error.variance[..3].iter().sum::<f64>() / 3.0).ln() / 8.0;
            nees += n / 8.0;
        }
        // The truth: 24 times the fit's 1e-4 m^2 beside it.
        let learned = logs.exp();
        assert!(
            (1.2e-3..4.8e-3).contains(&learned),
            "translation variance {learned}, the truth 2.4e-3"
        );
        assert!((1.0..8.0).contains(&nees), "mean position NEES {nees}");
        // Measurements as good as their fit say leave it near 1.
        let (_, _, _, calm) = drive(synthetic_rig(), fit, 1.0, 3);
        assert!(calm.variance[..3].iter().all(|&v| v < 3e-4), "{calm:?}");
    }

    #[test]
    fn a_car_turns_about_its_rear_axle_not_its_camera() {
        // The filter's constant twist is the vehicle's: with the rig's calibration the
        // camera's sideways swing in the turn is predicted; as if the camera were the
        // vehicle, it is a slide the car's physics hardly allows.
        // Judged through the turn (3-5.5 s), where the swing is, with 1 cm of noise.
        let fit = diag(0.01, 0.001);
        let (mut rig_sq, mut camera_sq) = (0.0, 0.0);
        for seed in 0..6 {
            rig_sq += turn_error(MotionModel::new(synthetic_rig()), fit, seed);
            camera_sq += turn_error(MotionModel::new(Rig::car_camera(0.0)), fit, seed);
        }
        assert!(
            rig_sq < 0.8 * camera_sq,
            "about the axle {} m, about the camera {} m",
            (rig_sq / 6.0).sqrt(),
            (camera_sq / 6.0).sqrt()
        );
    }

    /// The mean squared camera position error of `model` through the turn of the synthetic
    /// rig's drive.
    fn turn_error(model: MotionModel, fit: PoseCovariance, seed: u64) -> f64 {
        {
            let mut rng = Rng::seed_from_u64(seed);
            let rig = synthetic_rig();
            let camera = |v: &Se3| CameraToWorld(v.compose(&rig.camera_to_vehicle));
            let mut model_error = ModelError::default();
            let mut state = model.start(
                &Measurement {
                    pose: measure(&camera(&truth_at(0.0).0), &fit, &mut rng),
                    covariance: fit,
                    road_z: None,
                },
                &model_error,
            );
            let (mut sq, mut n) = (0.0, 0.0);
            for i in 1..70 {
                let truth = camera(&truth_at(i as f64 * 0.1).0);
                let m = Measurement {
                    pose: measure(&truth, &fit, &mut rng),
                    covariance: fit,
                    road_z: None,
                };
                let predicted = model.predict(&state, 0.1);
                (state, _) = model.update(&predicted, &m, &mut model_error);
                if (30..56).contains(&i) {
                    sq += (model.camera(&state).centre() - truth.centre()).norm_squared();
                    n += 1.0;
                }
            }
            sq / n
        }
    }

    #[test]
    fn one_bad_measurement_is_refused_and_the_track_coasts() {
        let model = MotionModel::new(synthetic_rig());
        let fit = diag(0.05, 0.003);
        let mut model_error = ModelError::default();
        let at = |t: f64| CameraToWorld(truth_at(t).0.compose(&synthetic_rig().camera_to_vehicle));
        let mut state = model.start(
            &Measurement {
                pose: at(0.0),
                covariance: fit,
                road_z: None,
            },
            &model_error,
        );
        for i in 1..20 {
            let predicted = model.predict(&state, 0.1);
            let m = Measurement {
                pose: at(i as f64 * 0.1),
                covariance: fit,
                road_z: None,
            };
            (state, _) = model.update(&predicted, &m, &mut model_error);
        }
        let predicted = model.predict(&state, 0.1);
        // A refinement that slid 1.5 m sideways.
        let slid = CameraToWorld(
            at(2.0)
                .0
                .compose(&Se3::exp(&Vector6::new(1.5, 0.0, 0.0, 0.0, 0.0, 0.0))),
        );
        let bad = Measurement {
            pose: slid,
            covariance: fit,
            road_z: None,
        };
        let (after, verdict) = model.update(&predicted, &bad, &mut model_error);
        assert!(!verdict.accepted && verdict.dof == 6, "{verdict:?}");
        assert_eq!(
            after, predicted,
            "a refused measurement leaves the prediction"
        );
        let good = Measurement {
            pose: at(2.0),
            covariance: fit,
            road_z: None,
        };
        let (_, verdict) = model.update(&predicted, &good, &mut model_error);
        assert!(verdict.accepted && verdict.nis < 10.0, "{verdict:?}");
    }

    /// The synthetic rig's model, and noiseless measurements (2 cm, 0.1 degree fits) of
    /// [`corner_at`]'s camera at 38 degrees a second.
    fn corner_measured(start: f64, turn_s: f64) -> (MotionModel, impl Fn(f64) -> Measurement) {
        let rig = synthetic_rig();
        let model = MotionModel::new(rig);
        let measured = move |t: f64| Measurement {
            pose: corner_at(&rig, start, turn_s, -0.66, t),
            covariance: diag(0.02, 0.002),
            road_z: None,
        };
        (model, measured)
    }

    /// The filter after 2 s of `measured` at 10 Hz, and the model error it learnt.
    fn filtered_for_2_s(
        model: &MotionModel,
        measured: &impl Fn(f64) -> Measurement,
    ) -> (State, ModelError) {
        let mut model_error = ModelError::default();
        let mut state = model.start(&measured(0.0), &model_error);
        for i in 1..=20 {
            let predicted = model.predict(&state, 0.1);
            (state, _) = model.update(&predicted, &measured(i as f64 * 0.1), &mut model_error);
        }
        (state, model_error)
    }

    #[test]
    fn a_turns_first_frame_refused_by_the_straight_prediction_passes_with_the_rate_unknown() {
        // 10 m/s straight for 2 s, then the yaw rate steps to 38 degrees a second within a
        // frame (the synthetic revisit's turn; yaw is about the vehicle's y, down).
        let (model, measured) = corner_measured(2.0, f64::INFINITY);
        let (state, model_error) = filtered_for_2_s(&model, &measured);
        // Two frames dropped, as at 10 Hz on this machine: the turn is 0.3 s old.
        let dt = 0.3;
        let straight = model.predict(&state, dt);
        let first = measured(2.0 + dt);
        let mut probe = model_error;
        let (_, v) = model.update(&straight, &first, &mut probe);
        assert!(!v.accepted, "the straight prediction takes the turn: {v:?}");
        let mut probe = model_error;
        let (after, v, turned) =
            model.update_or_turn(Some((&state, dt)), &straight, &first, &mut probe);
        assert!(
            turned && !v.accepted,
            "the turn is refused with its rate unknown: {v:?}"
        );
        let off = (model.camera(&after).centre() - first.pose.centre()).norm();
        assert!(
            off < 0.05,
            "the turn's first pose lands {off:.3} m from the truth"
        );
        assert!(
            after.twist[4] < -0.3,
            "the yaw rate is learned: {}",
            after.twist
        );
        // The rate unknown widens rotation only: a pose slid 1 m along the road is refused.
        let slid = Measurement {
            pose: CameraToWorld(
                first
                    .pose
                    .0
                    .compose(&Se3::exp(&Vector6::new(0.0, 0.0, 1.0, 0.0, 0.0, 0.0))),
            ),
            ..first
        };
        let (after, _, turned) =
            model.update_or_turn(Some((&state, dt)), &straight, &slid, &mut probe);
        assert!(
            !turned && after == straight,
            "a pose 1 m along the road passes"
        );
    }

    #[test]
    fn a_turns_end_refused_by_the_turning_prediction_passes_with_the_rate_unknown() {
        // Two seconds of turning at 38 degrees a second, then straight within a frame (the
        // second town's turn ends so); the tracker is given the frame 0.3 s on.
        let (model, measured) = corner_measured(0.0, 2.0);
        let (state, model_error) = filtered_for_2_s(&model, &measured);
        assert!(state.twist[4] < -0.5, "the turn's rate: {}", state.twist);
        let dt = 0.3;
        let turning = model.predict(&state, dt);
        let first = measured(2.0 + dt);
        let mut probe = model_error;
        let (_, v) = model.update(&turning, &first, &mut probe);
        assert!(
            !v.accepted,
            "the turning prediction takes the straight road: {v:?}"
        );
        let mut probe = model_error;
        let (after, _, turned) =
            model.update_or_turn(Some((&state, dt)), &turning, &first, &mut probe);
        assert!(turned, "the straight road is refused with the rate unknown");
        // Unknown is the platform's zero: the road's pose lands where it was measured and
        // the rate at zero. Re-tested at the rate the turn had, it landed 1 cm off, still
        // turning at 0.013 rad/s.
        let off = (model.camera(&after).centre() - first.pose.centre()).norm();
        assert!(
            off < 0.005,
            "the turn's end lands {off:.4} m from the truth"
        );
        assert!(
            after.twist[4].abs() < 0.005,
            "the yaw rate falls back to zero: {}",
            after.twist
        );
    }

    #[test]
    fn after_a_turn_seen_half_a_second_apart_the_yaw_rate_settles_instead_of_swinging() {
        // 10 m/s straight for 2 s, a 90-degree turn at 38 degrees a second, straight again:
        // the tracker at one frame in five (a slow stretch of lavapipe) sees it 0.5 s apart.
        let rig = synthetic_rig();
        let (turn_start, turn_s, rate) = (2.0, 2.4, -0.66);
        let at = |t: f64| corner_at(&rig, turn_start, turn_s, rate, t);
        let model = MotionModel::new(rig);
        let mut model_error = ModelError::default();
        let measured = |t: f64| Measurement {
            pose: at(t),
            covariance: diag(0.02, 0.002),
            road_z: None,
        };
        let mut state = model.start(&measured(0.0), &model_error);
        let mut t = 0.0;
        let mut rates_after = Vec::new();
        while t < 9.0 {
            let dt = if t < 1.0 { 0.1 } else { 0.5 };
            let predicted = model.predict(&state, dt);
            let m = measured(t + dt);
            (state, _, _) =
                model.update_or_turn(Some((&state, dt)), &predicted, &m, &mut model_error);
            t += dt;
            // From a second after the turn's end the car has driven straight for two frames.
            if t > turn_start + turn_s + 1.0 {
                rates_after.push(state.twist[4].to_degrees());
            }
        }
        // A rate gain near 2/dt (a white angular acceleration far above a car's) rings, its
        // sign flipping each frame: with 4 rad/s^2 here -6.9, +5.3, -4.8 degrees a second
        // from a second after the turn, and on the revisit drive at one frame in five +-50,
        // each keyframe, put at the prediction, 25 degrees off its frame.
        let worst = rates_after.iter().fold(0.0f64, |w, r| w.max(r.abs()));
        assert!(
            worst < 2.0,
            "the yaw rate after the turn: {rates_after:.1?} degrees a second"
        );
    }

    #[test]
    fn a_large_innovation_inside_the_gate_moves_the_track_less_than_in_proportion() {
        // A Gaussian filter's step is linear in the innovation; a Student-t's shrinks for an
        // innovation larger than its degrees of freedom say.
        let model = MotionModel::new(synthetic_rig());
        let fit = diag(0.05, 0.003);
        let mut model_error = ModelError::default();
        let start = Measurement {
            pose: CameraToWorld(Se3::identity()),
            covariance: fit,
            road_z: None,
        };
        let state = model.start(&start, &model_error);
        let sideways = |x: f64| Measurement {
            pose: CameraToWorld(Se3::exp(&Vector6::new(x, 0.0, 0.0, 0.0, 0.0, 0.0))),
            ..start
        };
        let moved = |m: &Measurement, e: &mut ModelError| {
            let (after, v) = model.update(&state, m, e);
            assert!(v.accepted, "{v:?}");
            model.camera(&after).centre().x / m.pose.centre().x
        };
        // The spread across: the fit's and the start's, 7 cm; 1 and 4.5 sigmas.
        let near = moved(&sideways(0.07), &mut model_error.clone());
        let far = moved(&sideways(0.31), &mut model_error);
        assert!(far < 0.8 * near, "{far} against {near}");
    }

    #[test]
    fn the_road_height_is_a_seventh_measurement_in_the_same_update() {
        let rig = Rig {
            camera_height_m: 1.6,
            ..synthetic_rig()
        };
        let model = MotionModel::new(rig);
        let mut model_error = ModelError::default();
        // The camera measured 10 cm too high, with 8 cm of spread; the road says 1.6 m.
        let truth = CameraToWorld(
            Se3::exp(&Vector6::new(
                0.0,
                0.0,
                0.0,
                std::f64::consts::FRAC_PI_2,
                0.0,
                0.0,
            ))
            .compose(&Se3::from_rt(
                Matrix3::identity(),
                Vector3::new(0.0, 0.0, 0.0),
            )),
        );
        let truth = CameraToWorld(Se3::from_rt(
            truth.0.rotation(),
            Vector3::new(3.0, 1.0, 1.6),
        ));
        let high = CameraToWorld(Se3::from_rt(
            truth.0.rotation(),
            Vector3::new(3.0, 1.0, 1.7),
        ));
        let m = |road_z| Measurement {
            pose: high,
            covariance: diag(0.08, 0.003),
            road_z,
        };
        let state = model.start(&m(None), &model_error);
        let (held, v) = model.update(&state, &m(Some(0.0)), &mut model_error);
        assert_eq!(v.dof, 7);
        let (free, v) = model.update(&state, &m(None), &mut model_error);
        assert_eq!(v.dof, 6);
        let z = |s: &State| model.camera(s).centre().z;
        assert!(
            z(&held) < z(&free) - 0.02,
            "{} against {}",
            z(&held),
            z(&free)
        );
        assert!((z(&held) - 1.6).abs() < 0.05, "{}", z(&held));
        // A rig without a height ignores the road.
        let free_model = MotionModel::new(synthetic_rig());
        let (_, v) = free_model.update(&state, &m(Some(0.0)), &mut model_error);
        assert_eq!(v.dof, 6);
    }

    #[test]
    fn the_covariance_stays_symmetric_positive_definite_and_grows_while_coasting() {
        let model = MotionModel::new(synthetic_rig());
        let state = model.start(
            &Measurement {
                pose: CameraToWorld(Se3::identity()),
                covariance: diag(0.05, 0.003),
                road_z: None,
            },
            &ModelError::default(),
        );
        let a = model.predict(&state, 0.1);
        let b = model.predict(&a, 0.1);
        for s in [&state, &a, &b] {
            let c = model.camera_covariance(s);
            assert!((c - c.transpose()).norm() < 1e-12);
            assert!(c.cholesky().is_some());
        }
        assert!(b.cov.trace() > a.cov.trace() && a.cov.trace() > state.cov.trace());
    }

    #[test]
    fn a_car_rolls_where_a_hand_held_camera_may_slide() {
        let start = Measurement {
            pose: CameraToWorld(Se3::identity()),
            covariance: diag(0.05, 0.003),
            road_z: None,
        };
        for (platform, slides) in [(Platform::Car, false), (Platform::Handheld, true)] {
            let model = MotionModel::new(Rig {
                platform,
                ..synthetic_rig()
            });
            let mut s = model.start(&start, &ModelError::default());
            // A sideways and a vertical velocity, as two noisy poses would suggest.
            s.twist = Vector6::new(0.8, 0.4, 12.0, 0.0, 0.0, 0.0);
            let p = model.predict(&s, 0.1);
            let across = p.twist[0].hypot(p.twist[1]);
            assert_eq!(across > 0.5, slides, "{platform:?}: {}", p.twist);
            assert!((p.twist[2] - 12.0).abs() < 0.5, "{}", p.twist);
        }
    }

    #[test]
    fn the_right_jacobian_matches_finite_differences() {
        let xi = Vector6::new(1.6, -0.02, 0.3, 0.05, -0.3, 0.02);
        let j = right_jacobian(&xi);
        let base = Se3::exp(&xi);
        let h = 1e-6;
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = h;
            let moved = base.inverse().compose(&Se3::exp(&(xi + d))).log() / h;
            let col = j.column(k).into_owned();
            assert!(
                (moved - col).norm() < 1e-4,
                "column {k}: {moved} against {col}"
            );
        }
    }

    #[test]
    fn the_adjoint_moves_a_perturbation_across_a_pose() {
        let t = Se3::exp(&Vector6::new(0.3, -1.0, 2.0, 0.2, -0.4, 0.1));
        let xi = Vector6::new(0.01, 0.02, -0.03, 0.002, -0.001, 0.003);
        let lhs = t.compose(&Se3::exp(&xi)).compose(&t.inverse());
        let rhs = Se3::exp(&(adjoint(&t) * xi));
        assert!((lhs.log() - rhs.log()).norm() < 1e-9);
    }

    #[test]
    fn chi_square_quantiles_are_close_to_the_tables() {
        // Tables: 16.27 (3 dof, 0.999), 22.46 (6), 24.32 (7), 7.815 (3, 0.95).
        for (p, k, q) in [
            (0.999, 3, 16.266),
            (0.999, 6, 22.458),
            (0.999, 7, 24.322),
            (0.95, 3, 7.815),
        ] {
            let got = chi_square_quantile(p, k);
            assert!((got - q).abs() < 0.02 * q, "{p} {k}: {got} against {q}");
        }
        assert!((normal_quantile(0.975) - 1.959964).abs() < 1e-5);
    }
}
