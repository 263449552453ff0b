//! The rig (camera 0, LiDAR, IMU and their calibration), the drives along the route, and
//! each drive's lighting.

use glam::{DMat3, DVec2, DVec3};
use gsreloc::data::kitti360::Calibration;
use gsreloc::geom::kitti360::cam0_to_world;
use gsreloc::geom::{CameraToWorld, Se3};
use nalgebra::{Matrix3, Matrix3x4, Vector3, Vector6};
use rand::{Rng, SeedableRng};

use crate::scene::Object;
use crate::town::{car, cyclist, Route, LANE};

/// KITTI-360's rectified camera 0: P_rect_00 at 1408x376.
pub const KITTI_FX: f64 = 552.554261;
pub const KITTI_CX: f64 = 682.049453;
pub const KITTI_CY: f64 = 238.769549;
pub const KITTI_SIZE: (u32, u32) = (1408, 376);

/// The sensor rig: what the calibration files hold, and where the IMU sits.
#[derive(Debug, Clone)]
pub struct Rig {
    pub calibration: Calibration,
    /// IMU height above the road.
    pub imu_height: f64,
}

impl Rig {
    /// KITTI-360-like mounting: camera 1.6 m and LiDAR 1.73 m above the road; small, seeded
    /// mounting rotations so that no transform in the chain is the identity.
    pub fn new(scale: f64, seed: u64) -> Rig {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ 0xca11);
        let mut small = |deg: f64| {
            Se3::exp(&Vector6::new(
                0.0,
                0.0,
                0.0,
                rng.random_range(-deg..deg).to_radians(),
                rng.random_range(-deg..deg).to_radians(),
                rng.random_range(-deg..deg).to_radians(),
            ))
        };
        // IMU axes: x forward, y left, z up. Camera axes: x right, y down, z forward.
        let cam_axes = Matrix3::from_columns(&[-Vector3::y(), -Vector3::z(), Vector3::x()]);
        let cam_to_pose = Se3::from_rt(
            small(0.8).rotation() * cam_axes,
            Vector3::new(1.3, 0.25, 0.7),
        );
        let velo_to_pose = Se3::from_rt(small(0.5).rotation(), Vector3::new(0.8, 0.32, 0.83));
        let cam_to_velo = velo_to_pose.inverse().compose(&cam_to_pose);
        let r_rect_00 = small(0.3).rotation();
        let (w, h) = (
            (KITTI_SIZE.0 as f64 * scale).round() as u32,
            (KITTI_SIZE.1 as f64 * scale).round() as u32,
        );
        // Scale about the image corner in the integer-centre convention: c' = (c + 0.5) s - 0.5.
        let (fx, cx, cy) = (
            KITTI_FX * scale,
            (KITTI_CX + 0.5) * scale - 0.5,
            (KITTI_CY + 0.5) * scale - 0.5,
        );
        let p_rect_00 = Matrix3x4::new(fx, 0.0, cx, 0.0, 0.0, fx, cy, 0.0, 0.0, 0.0, 1.0, 0.0);
        Rig {
            calibration: Calibration {
                p_rect_00,
                r_rect_00,
                image_size: (w, h),
                cam_to_pose,
                cam_to_velo,
            },
            imu_height: 0.9,
        }
    }

    pub fn camera(&self) -> gsreloc::geom::PinholeCamera {
        self.calibration.camera()
    }

    pub fn cam0_to_world(&self, imu_to_world: &Se3) -> CameraToWorld {
        let c = &self.calibration;
        cam0_to_world(imu_to_world, &c.cam_to_pose, &c.r_rect_00)
    }

    /// LiDAR to world: poses · calib_cam_to_pose · inv(calib_cam_to_velo).
    pub fn velo_to_world(&self, imu_to_world: &Se3) -> Se3 {
        let c = &self.calibration;
        imu_to_world
            .compose(&c.cam_to_pose)
            .compose(&c.cam_to_velo.inverse())
    }
}

/// Sun, sky and camera response of one drive.
#[derive(Debug, Clone, Copy)]
pub struct Lighting {
    /// Unit vector towards the sun.
    pub sun: DVec3,
    pub sun_colour: DVec3,
    pub sky_colour: DVec3,
    pub exposure: f64,
    /// Per-channel white-balance gains (colour temperature).
    pub white_balance: DVec3,
}

impl Lighting {
    pub fn map_drive() -> Lighting {
        Lighting {
            sun: sun(135f64.to_radians(), 50f64.to_radians()),
            sun_colour: DVec3::new(2.6, 2.5, 2.3),
            sky_colour: DVec3::new(0.55, 0.62, 0.75),
            exposure: 1.0,
            white_balance: DVec3::ONE,
        }
    }

    /// Later in the afternoon: lower, warmer sun from another side, darker exposure.
    pub fn revisit() -> Lighting {
        Lighting {
            sun: sun(240f64.to_radians(), 28f64.to_radians()),
            sun_colour: DVec3::new(2.7, 2.3, 1.8),
            sky_colour: DVec3::new(0.5, 0.55, 0.7),
            exposure: 0.85,
            white_balance: DVec3::new(1.06, 1.0, 0.9),
        }
    }
}

fn sun(azimuth: f64, elevation: f64) -> DVec3 {
    DVec3::new(
        elevation.cos() * azimuth.cos(),
        elevation.cos() * azimuth.sin(),
        elevation.sin(),
    )
}

/// A frame of a drive: its index in the sequence, time, and IMU pose.
#[derive(Debug, Clone)]
pub struct DriveFrame {
    pub index: u32,
    pub time: f64,
    pub imu_to_world: Se3,
}

/// One drive: the frames, the lighting, and what moves in it.
pub struct Drive {
    pub name: &'static str,
    pub description: &'static str,
    pub frames: Vec<DriveFrame>,
    pub lighting: Lighting,
    pub movers: Vec<Mover>,
}

/// A car or cyclist moving along the route at constant speed.
#[derive(Debug, Clone, Copy)]
pub struct Mover {
    pub s0: f64,
    pub speed: f64,
    pub offset: f64,
    pub cyclist: bool,
    pub seed: u32,
}

impl Mover {
    pub fn objects(&self, route: &Route, time: f64) -> Vec<Object> {
        let s = self.s0 + self.speed * time;
        if s < 0.0 || s > route.length() {
            return Vec::new();
        }
        let (p, heading) = route.at(s, self.offset);
        if self.cyclist {
            cyclist(p, heading, self.seed)
        } else {
            car(p, heading, self.seed)
        }
    }
}

/// IMU pose on the route at arc length `s`, lane offset `o`, driving forwards or backwards,
/// with a little seeded pitch and roll as a real car has.
fn imu_pose(route: &Route, rig: &Rig, s: f64, o: f64, backwards: bool, rng: &mut impl Rng) -> Se3 {
    let (p, mut heading) = route.at(s, o);
    if backwards {
        heading += std::f64::consts::PI;
    }
    let (pitch, roll) = (
        rng.random_range(-0.4..0.4f64).to_radians(),
        rng.random_range(-0.3..0.3f64).to_radians(),
    );
    let r = DMat3::from_rotation_z(heading)
        * DMat3::from_rotation_y(pitch)
        * DMat3::from_rotation_x(roll);
    let m = Matrix3::from_column_slice(&r.to_cols_array());
    Se3::from_rt(m, Vector3::new(p.x, p.y, rig.imu_height))
}

/// `n` arc lengths evenly from `a` to `b`.
fn along(n: u32, a: f64, b: f64) -> impl Iterator<Item = f64> {
    (0..n).map(move |i| a + (b - a) * i as f64 / (n.max(2) - 1) as f64)
}

/// Centre-line arc lengths from `a` to `b` every `dt` seconds for a car in the lane at
/// offset `o` that cruises at `cruise` (m/s along the centre line) and slows for the quarter
/// turn so that neither its lateral acceleration there nor its braking and accelerating
/// before and after exceed `accel` (m/s^2). An infinite `accel` is constant speed along the
/// centre line, from `a` to `b` exactly.
pub fn paced(route: &Route, a: f64, b: f64, o: f64, cruise: f64, dt: f64, accel: f64) -> Vec<f64> {
    if accel.is_infinite() {
        let n = ((b - a) / (cruise * dt)).round() as u32 + 1;
        return along(n, a, b).collect();
    }
    let r = route.turn_radius;
    let arc = (route.avenue, route.avenue + std::f64::consts::FRAC_PI_2 * r);
    // In the turn the car drives on radius r + o, covering (r + o) / r of the centre line's
    // length: the limits are on its own speed, the frames on the centre line.
    let corner = (accel * (r + o)).sqrt();
    let centre_speed = |s: f64| {
        let d = (arc.0 - s).max(s - arc.1).max(0.0);
        let own = cruise.min((corner * corner + 2.0 * accel * d).sqrt());
        if d > 0.0 {
            own
        } else {
            own * r / (r + o)
        }
    };
    let step = 0.005f64;
    let mut out = vec![a];
    let (mut s, mut t, mut next) = (a, 0.0, dt);
    while s < b {
        let ds = step.min(b - s);
        // The midpoint rule: the time to cover ds at the speed halfway along it.
        let dt_step = ds / centre_speed(s + 0.5 * ds);
        while t + dt_step >= next {
            out.push(s + ds * (next - t) / dt_step);
            next += dt;
        }
        s += ds;
        t += dt_step;
    }
    // A frame due at the very end that rounding kept out.
    if next - t < 1e-6 * dt {
        out.push(b);
    }
    out
}

/// The three drives: the map drive in the outer lane; the revisit one lane over in the same
/// direction (the default query set); a short stretch the opposite way (the hard query set).
pub fn drives(
    route: &Route,
    rig: &Rig,
    map_frames: u32,
    query_frames: u32,
    opposite_frames: u32,
    revisit_accel: f64,
    seed: u64,
) -> Vec<Drive> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed ^ 0xd71e);
    let length = route.length();
    let dt = 0.1;
    let lane_map = 1.5 * LANE;
    let lane_query = 0.5 * LANE;
    let map: Vec<DriveFrame> = along(map_frames, 3.0, length - 6.0)
        .enumerate()
        .map(|(i, s)| DriveFrame {
            index: i as u32,
            time: i as f64 * dt,
            imu_to_world: imu_pose(route, rig, s, lane_map, false, &mut rng),
        })
        .collect();
    let q0 = 1000u32.max(map_frames.div_ceil(1000) * 1000);
    let (q_start, q_end) = (5.0, length - 8.0);
    let cruise = (q_end - q_start) / ((query_frames.max(2) - 1) as f64 * dt);
    let query: Vec<DriveFrame> =
        paced(route, q_start, q_end, lane_query, cruise, dt, revisit_accel)
            .into_iter()
            .enumerate()
            .map(|(i, s)| DriveFrame {
                index: q0 + i as u32,
                time: (q0 + i as u32) as f64 * dt,
                imu_to_world: imu_pose(route, rig, s, lane_query, false, &mut rng),
            })
            .collect();
    let o0 = q0 + 1000u32.max(query_frames.div_ceil(1000) * 1000);
    let stretch_end = route.avenue * 0.7;
    let stretch_start = stretch_end - (opposite_frames as f64 * 1.5).min(route.avenue * 0.5);
    let opposite: Vec<DriveFrame> = along(opposite_frames, stretch_end, stretch_start)
        .enumerate()
        .map(|(i, s)| DriveFrame {
            index: o0 + i as u32,
            time: (o0 + i as u32) as f64 * dt,
            imu_to_world: imu_pose(route, rig, s, -lane_query, true, &mut rng),
        })
        .collect();
    // Movers in the revisit: oncoming cars, a car ahead in the outer lane, cyclists near the curb.
    let t_q = q0 as f64 * dt;
    let t_o = o0 as f64 * dt;
    let mut movers = Vec::new();
    for k in 0..6 {
        movers.push(Mover {
            s0: length * (0.3 + 0.12 * k as f64) + 10.0 * t_q,
            speed: -10.0,
            offset: -lane_query - LANE * (k % 2) as f64,
            cyclist: false,
            seed: 100 + k,
        });
    }
    movers.push(Mover {
        s0: 25.0 - 8.0 * t_q,
        speed: 8.0,
        offset: lane_map,
        cyclist: false,
        seed: 200,
    });
    for k in 0..3 {
        movers.push(Mover {
            s0: length * (0.2 + 0.25 * k as f64) - 4.0 * t_q,
            speed: 4.0,
            offset: 2.0 * LANE - 0.6,
            cyclist: true,
            seed: 300 + k,
        });
    }
    let opposite_movers = vec![Mover {
        s0: stretch_start - 20.0 - 9.0 * t_o,
        speed: 9.0,
        offset: lane_query,
        cyclist: false,
        seed: 400,
    }];
    vec![
        Drive {
            name: "map",
            description: "map drive, outer lane",
            frames: map,
            lighting: Lighting::map_drive(),
            movers: Vec::new(),
        },
        Drive {
            name: "query",
            description:
                "revisit one lane over, same direction, other light, moving cars and cyclists",
            frames: query,
            lighting: Lighting::revisit(),
            movers,
        },
        Drive {
            name: "query_opposite",
            description: "short stretch driven the opposite way, other light",
            frames: opposite,
            lighting: Lighting::revisit(),
            movers: opposite_movers,
        },
    ]
}

/// glam <-> nalgebra for the ray caster.
pub fn to_glam(t: &Se3) -> (DMat3, DVec3) {
    let r = t.rotation();
    let tr = t.translation();
    (
        DMat3::from_cols_array(&[
            r[(0, 0)],
            r[(1, 0)],
            r[(2, 0)],
            r[(0, 1)],
            r[(1, 1)],
            r[(2, 1)],
            r[(0, 2)],
            r[(1, 2)],
            r[(2, 2)],
        ]),
        DVec3::new(tr.x, tr.y, tr.z),
    )
}

pub fn xy(p: DVec3) -> DVec2 {
    DVec2::new(p.x, p.y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_infinite_limit_is_constant_speed() {
        let route = Route::for_length(70.0);
        let s = paced(&route, 5.0, 62.0, 1.75, 57.0 / 2.3, 0.1, f64::INFINITY);
        assert_eq!(s.len(), 24);
        for (i, si) in s.iter().enumerate() {
            assert!(
                (si - (5.0 + 57.0 * i as f64 / 23.0)).abs() < 1e-6,
                "{i}: {si}"
            );
        }
    }

    #[test]
    fn the_car_slows_for_the_turn_within_its_acceleration() {
        let route = Route::for_length(330.0);
        let (o, dt, accel) = (1.75, 0.1, 3.0);
        let s = paced(&route, 5.0, route.length() - 8.0, o, 17.0, dt, accel);
        let p: Vec<DVec2> = s.iter().map(|&si| route.at(si, o).0).collect();
        let v: Vec<DVec2> = p.windows(2).map(|w| (w[1] - w[0]) / dt).collect();
        let a: Vec<DVec2> = v.windows(2).map(|w| (w[1] - w[0]) / dt).collect();
        let most = a.iter().map(|a| a.length()).fold(0.0, f64::max);
        // Finite differences over 0.1 s blur the corner's onset a little.
        assert!(most < 1.25 * accel, "{most} m/s^2");
        assert!(v[0].length() > 16.9 && v[v.len() - 1].length() > 16.0);
        let slowest = v.iter().map(|v| v.length()).fold(f64::MAX, f64::min);
        assert!(slowest < 5.0, "{slowest} m/s in the turn");
        let short = route.length() - 8.0 - s[s.len() - 1];
        assert!((0.0..1.7).contains(&short), "ends {short} m short");
    }
}
