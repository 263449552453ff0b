//! The procedural town: an L-shaped street (a long avenue, a left turn, a side street) with
//! four lanes, sidewalks and curbs, building facades with windows, doors, brick, plaster,
//! signs and shop fronts, street lights, trees and parked cars; and the surface colours.
//!
//! Everything is seeded: the same seed builds the same town.

use glam::{DVec2, DVec3};
use gsreloc::data::kitti360::labels;
use rand::{Rng, SeedableRng};

use crate::scene::{Material, Object, Shape};

/// Road half width: four lanes of 3.5 m.
pub const ROAD_HALF: f64 = 7.0;
/// The sidewalk runs from the curb to here (lateral distance from the centre line).
pub const SIDEWALK_OUTER: f64 = 11.0;
pub const CURB_HEIGHT: f64 = 0.15;
pub const LANE: f64 = 3.5;

/// The street centre line: a straight avenue along +x, a quarter turn left, a side street
/// along +y. Arc length `s` parametrises it; offset `o` is to the right of the direction of
/// travel along increasing `s`.
#[derive(Debug, Clone, Copy)]
pub struct Route {
    pub avenue: f64,
    pub turn_radius: f64,
    pub side: f64,
}

impl Route {
    pub fn for_length(length: f64) -> Route {
        let turn_radius = 5.25;
        let arc = std::f64::consts::FRAC_PI_2 * turn_radius;
        let rest = (length - arc).max(20.0);
        Route {
            avenue: rest * 0.67,
            turn_radius,
            side: rest * 0.33,
        }
    }

    pub fn length(&self) -> f64 {
        self.avenue + std::f64::consts::FRAC_PI_2 * self.turn_radius + self.side
    }

    /// Centre-line point and heading (radians about z) at arc length `s`.
    pub fn centre(&self, s: f64) -> (DVec2, f64) {
        let arc = std::f64::consts::FRAC_PI_2 * self.turn_radius;
        if s <= self.avenue {
            (DVec2::new(s, 0.0), 0.0)
        } else if s <= self.avenue + arc {
            let a = (s - self.avenue) / self.turn_radius;
            let c = DVec2::new(self.avenue, self.turn_radius);
            (c + self.turn_radius * DVec2::new(a.sin(), -a.cos()), a)
        } else {
            let corner = DVec2::new(self.avenue + self.turn_radius, self.turn_radius);
            (
                corner + DVec2::new(0.0, s - self.avenue - arc),
                std::f64::consts::FRAC_PI_2,
            )
        }
    }

    /// Point at arc length `s` and offset `o` to the right, with the heading of travel.
    pub fn at(&self, s: f64, o: f64) -> (DVec2, f64) {
        let (p, h) = self.centre(s);
        let right = DVec2::new(h.sin(), -h.cos());
        (p + o * right, h)
    }

    /// The x of the side street's centre line.
    pub fn side_x(&self) -> f64 {
        self.avenue + self.turn_radius
    }

    /// Lateral distance from the nearest street centre line, if the point is along a street.
    pub fn lateral(&self, p: DVec2) -> f64 {
        let ax = if p.x <= self.side_x() + SIDEWALK_OUTER {
            p.y.abs()
        } else {
            f64::INFINITY
        };
        let sy = if p.y >= -SIDEWALK_OUTER {
            (p.x - self.side_x()).abs()
        } else {
            f64::INFINITY
        };
        let sy = if p.y <= self.turn_radius + self.side + 30.0 {
            sy
        } else {
            f64::INFINITY
        };
        ax.min(sy)
    }
}

fn boxed(min: DVec3, max: DVec3, material: Material, label: u8) -> Object {
    Object {
        shape: Shape::Box { min, max },
        material,
        label,
    }
}

/// Builds the static town along `route`.
pub fn build(route: &Route, seed: u64) -> Vec<Object> {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut objects = Vec::new();
    let (ax1, sx, sy1) = (
        route.side_x() + SIDEWALK_OUTER,
        route.side_x(),
        route.turn_radius + route.side + 25.0,
    );
    let (x_start, x_end) = (-25.0, ax1);

    // Sidewalks (raised boxes whose sides are the curbs), split where the streets meet.
    let sw = |objects: &mut Vec<Object>, min: DVec3, max: DVec3| {
        if max.x > min.x && max.y > min.y {
            objects.push(boxed(min, max, Material::Sidewalk, labels::SIDEWALK));
        }
    };
    let h = CURB_HEIGHT;
    // Avenue, south side: the whole length, including across the side street's mouth.
    sw(
        &mut objects,
        DVec3::new(x_start, -SIDEWALK_OUTER, 0.0),
        DVec3::new(x_end, -ROAD_HALF, h),
    );
    // Avenue, north side: up to the side street.
    sw(
        &mut objects,
        DVec3::new(x_start, ROAD_HALF, 0.0),
        DVec3::new(sx - SIDEWALK_OUTER, SIDEWALK_OUTER, h),
    );
    // Side street, west side and east side.
    sw(
        &mut objects,
        DVec3::new(sx - SIDEWALK_OUTER, ROAD_HALF, 0.0),
        DVec3::new(sx - ROAD_HALF, sy1, h),
    );
    sw(
        &mut objects,
        DVec3::new(sx + ROAD_HALF, -ROAD_HALF, 0.0),
        DVec3::new(ax1, sy1, h),
    );

    // Building rows: (start, end, fixed coordinate of the front, direction into the block, along x?)
    let rows: [(f64, f64, f64, f64, bool); 5] = [
        (x_start, x_end, -SIDEWALK_OUTER, -1.0, true),
        (x_start, sx - SIDEWALK_OUTER, SIDEWALK_OUTER, 1.0, true),
        (SIDEWALK_OUTER, sy1, sx - SIDEWALK_OUTER, -1.0, false),
        (-ROAD_HALF, sy1, ax1, 1.0, false),
        // Closing the avenue's far end behind the start.
        (
            -SIDEWALK_OUTER - 20.0,
            SIDEWALK_OUTER + 20.0,
            x_start,
            -1.0,
            false,
        ),
    ];
    let mut building = 0u32;
    for (a, b, front, into, along_x) in rows {
        let mut u = a;
        while u < b - 4.0 {
            let width = rng.random_range(7.0..22.0f64).min(b - u);
            let depth = rng.random_range(8.0..16.0);
            let height = rng.random_range(7.0..21.0);
            let setback = rng.random_range(0.0..1.2);
            let (f0, f1) = (front + into * setback, front + into * (setback + depth));
            let (lo, hi) = (f0.min(f1), f0.max(f1));
            let (min, max) = if along_x {
                (DVec3::new(u, lo, 0.0), DVec3::new(u + width, hi, height))
            } else {
                (DVec3::new(lo, u, 0.0), DVec3::new(hi, u + width, height))
            };
            objects.push(boxed(
                min,
                max,
                Material::Facade {
                    seed: building.wrapping_mul(2654435761) ^ seed as u32,
                },
                labels::BUILDING,
            ));
            building += 1;
            u += width
                + if rng.random_bool(0.35) {
                    rng.random_range(1.5..5.0)
                } else {
                    0.0
                };
        }
    }

    // Street furniture along both sides of every street: lights, signs, trees; parked cars
    // against the north (left-hand) curb of the avenue.
    let mut s = 6.0;
    let mut k = 0u32;
    while s < route.length() - 4.0 {
        for side in [-1.0, 1.0] {
            let (p, heading) = route.at(s, side * 8.2);
            if route.lateral(p) < ROAD_HALF + 0.5 {
                continue; // inside the junction
            }
            if k % 2 == 0 {
                objects.push(Object {
                    shape: Shape::Cylinder {
                        x: p.x,
                        y: p.y,
                        radius: 0.09,
                        z0: 0.0,
                        z1: 6.5,
                    },
                    material: Material::Pole,
                    label: labels::POLE,
                });
                if k % 4 == 0 {
                    let n = DVec2::new(heading.cos(), heading.sin());
                    let c = p + n * 0.15;
                    let half = DVec3::new(0.35 * n.y.abs() + 0.05, 0.35 * n.x.abs() + 0.05, 0.35);
                    let centre = DVec3::new(c.x, c.y, 2.6);
                    objects.push(boxed(
                        centre - half,
                        centre + half,
                        Material::Sign { seed: k },
                        labels::TRAFFIC_SIGN,
                    ));
                }
            }
            let (t, _) = route.at(s + 6.0, side * 9.6);
            if route.lateral(t) > ROAD_HALF + 1.0 {
                let trunk = rng.random_range(2.2..3.2);
                objects.push(Object {
                    shape: Shape::Cylinder {
                        x: t.x,
                        y: t.y,
                        radius: 0.18,
                        z0: 0.0,
                        z1: trunk + 0.5,
                    },
                    material: Material::Bark,
                    label: labels::VEGETATION,
                });
                let r = rng.random_range(1.3..2.1);
                objects.push(Object {
                    shape: Shape::Sphere {
                        centre: DVec3::new(t.x, t.y, trunk + r * 0.8),
                        radius: r,
                    },
                    material: Material::Foliage { seed: k },
                    label: labels::VEGETATION,
                });
            }
        }
        s += 12.5;
        k += 1;
    }
    let mut x = 4.0;
    while x < sx - SIDEWALK_OUTER - 6.0 {
        if rng.random_bool(0.6) {
            objects.extend(car(DVec2::new(x + 2.3, ROAD_HALF - 1.1), 0.0, rng.random()));
        }
        x += rng.random_range(5.5..9.0);
    }
    objects
}

/// A car as two boxes (body, cabin) centred at `c`, heading along x (0) or y (pi/2).
pub fn car(c: DVec2, heading: f64, seed: u32) -> Vec<Object> {
    let along_x = heading.cos().abs() > 0.7;
    let (l, w) = if along_x { (2.2, 0.9) } else { (0.9, 2.2) };
    let body = boxed(
        DVec3::new(c.x - l, c.y - w, 0.25),
        DVec3::new(c.x + l, c.y + w, 1.0),
        Material::Car { seed },
        labels::CAR,
    );
    let (cl, cw) = if along_x { (1.2, 0.8) } else { (0.8, 1.2) };
    let cabin = boxed(
        DVec3::new(c.x - cl, c.y - cw, 1.0),
        DVec3::new(c.x + cl, c.y + cw, 1.5),
        Material::Car {
            seed: seed ^ 0x5a5a,
        },
        labels::CAR,
    );
    vec![body, cabin]
}

/// A cyclist: a bicycle box and a rider box, heading along x or y.
pub fn cyclist(c: DVec2, heading: f64, seed: u32) -> Vec<Object> {
    let along_x = heading.cos().abs() > 0.7;
    let (l, w) = if along_x { (0.9, 0.25) } else { (0.25, 0.9) };
    let bike = boxed(
        DVec3::new(c.x - l, c.y - w, 0.0),
        DVec3::new(c.x + l, c.y + w, 0.9),
        Material::Car { seed: seed ^ 0x77 },
        labels::BICYCLE,
    );
    let rider = boxed(
        DVec3::new(c.x - 0.3, c.y - 0.3, 0.9),
        DVec3::new(c.x + 0.3, c.y + 0.3, 1.75),
        Material::Rider { seed },
        labels::RIDER,
    );
    vec![bike, rider]
}

// ---------------------------------------------------------------- colours

fn hash(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846ca68b);
    x ^ (x >> 16)
}

fn hash2(i: i64, j: i64, seed: u32) -> f64 {
    let h = hash(
        (i as u32).wrapping_mul(73856093)
            ^ (j as u32).wrapping_mul(19349663)
            ^ seed.wrapping_mul(83492791),
    );
    h as f64 / u32::MAX as f64
}

fn unit(seed: u32, k: u32) -> f64 {
    hash(seed.wrapping_add(k.wrapping_mul(0x9e3779b9))) as f64 / u32::MAX as f64
}

/// Smooth value noise in [0, 1].
fn value_noise(p: DVec2, seed: u32) -> f64 {
    let (i, j) = (p.x.floor(), p.y.floor());
    let (fx, fy) = (p.x - i, p.y - j);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (i, j) = (i as i64, j as i64);
    let a = hash2(i, j, seed);
    let b = hash2(i + 1, j, seed);
    let c = hash2(i, j + 1, seed);
    let d = hash2(i + 1, j + 1, seed);
    a + (b - a) * sx + (c - a) * sy + (a - b - c + d) * sx * sy
}

/// Noise at `freq` cycles per metre, faded out where one pixel covers more than half a
/// cycle (`footprint` in metres): the filtering that keeps distant texture from aliasing.
fn filtered_noise(p: DVec2, freq: f64, footprint: f64, seed: u32) -> f64 {
    let fade = (1.0 - 2.0 * footprint * freq).clamp(0.0, 1.0);
    0.5 + (value_noise(p * freq, seed) - 0.5) * fade
}

/// A box-filtered pulse train: 1 inside [0, width) of every `period`, the edges blurred
/// over the pixel footprint.
fn filtered_pulse(x: f64, period: f64, width: f64, footprint: f64) -> f64 {
    let w = footprint.max(1e-4);
    // Integral of the pulse train, differenced over the footprint.
    let integral = |x: f64| {
        let n = (x / period).floor();
        n * width + (x - n * period).clamp(0.0, width)
    };
    ((integral(x + 0.5 * w) - integral(x - 0.5 * w)) / w).clamp(0.0, 1.0)
}

fn mix(a: DVec3, b: DVec3, t: f64) -> DVec3 {
    a + (b - a) * t.clamp(0.0, 1.0)
}

fn rgb(r: f64, g: f64, b: f64) -> DVec3 {
    DVec3::new(r, g, b)
}

/// Linear albedo of the ground plane at `p` (road with markings, or grass).
pub fn ground_albedo(route: &Route, p: DVec2, footprint: f64) -> (DVec3, u8) {
    let lateral = route.lateral(p);
    if lateral > SIDEWALK_OUTER + 0.5 {
        let n = filtered_noise(p, 1.3, footprint, 11) * 0.6
            + filtered_noise(p, 5.0, footprint, 12) * 0.4;
        return (
            mix(rgb(0.10, 0.16, 0.05), rgb(0.22, 0.25, 0.10), n),
            labels::TERRAIN,
        );
    }
    let grain =
        filtered_noise(p, 3.0, footprint, 21) * 0.5 + filtered_noise(p, 9.0, footprint, 22) * 0.5;
    let mut c = mix(rgb(0.045, 0.045, 0.05), rgb(0.10, 0.10, 0.10), grain);
    // Patches of repaired asphalt give the road large-scale structure.
    let patch = filtered_noise(p, 0.15, footprint, 23);
    c *= 0.8 + 0.4 * patch;
    // Markings by distance from the nearest centre line (along the avenue: x; else y).
    let (across, along) = if p.x < route.side_x() - ROAD_HALF {
        (p.y, p.x)
    } else {
        (p.x - route.side_x(), p.y)
    };
    let in_junction = p.x > route.side_x() - ROAD_HALF && p.y.abs() < ROAD_HALF;
    if !in_junction {
        let a = across.abs();
        let line = |centre: f64, width: f64| {
            filtered_pulse(a - centre + 0.5 * width, 1000.0, width, footprint)
        };
        let centre = line(0.1, 0.12);
        let dashes = filtered_pulse(along, 9.0, 3.0, footprint) * line(LANE, 0.12);
        let edge = line(ROAD_HALF - 0.3, 0.15);
        let paint = (centre + dashes + edge).min(1.0);
        c = mix(c, rgb(0.65, 0.65, 0.6), paint);
    } else {
        // A zebra crossing across the side street's mouth.
        let zebra = filtered_pulse(p.x, 1.0, 0.5, footprint)
            * filtered_pulse(p.y + ROAD_HALF - 0.5, 1000.0, 3.0, footprint);
        c = mix(c, rgb(0.6, 0.6, 0.58), zebra);
    }
    (c, labels::ROAD)
}

/// Linear albedo of an object's surface at `p` with outward normal `n`.
pub fn object_albedo(
    material: Material,
    shape: &Shape,
    p: DVec3,
    n: DVec3,
    footprint: f64,
) -> DVec3 {
    // Face coordinates: u along the face, v up (or the second horizontal axis on tops).
    let (u, v) = if n.x.abs() > 0.5 {
        (p.y, p.z)
    } else if n.y.abs() > 0.5 {
        (p.x, p.z)
    } else {
        (p.x, p.y)
    };
    match material {
        Material::Sidewalk => {
            if n.z > 0.5 {
                let tiles = filtered_pulse(u, 0.6, 0.03, footprint)
                    .max(filtered_pulse(v, 0.6, 0.03, footprint));
                let base = mix(
                    rgb(0.28, 0.27, 0.25),
                    rgb(0.36, 0.35, 0.33),
                    filtered_noise(DVec2::new(u, v), 2.0, footprint, 31),
                );
                mix(base, rgb(0.14, 0.14, 0.13), tiles)
            } else {
                rgb(0.42, 0.42, 0.40)
            }
        }
        Material::Curb => rgb(0.42, 0.42, 0.40),
        Material::Pole => rgb(0.20, 0.21, 0.22),
        Material::Bark => mix(
            rgb(0.10, 0.06, 0.03),
            rgb(0.16, 0.10, 0.05),
            filtered_noise(DVec2::new(u * 3.0, v), 4.0, footprint, 41),
        ),
        Material::Foliage { seed } => {
            let q = DVec2::new(u + p.z * 0.7, v + p.y * 0.3);
            let n1 = filtered_noise(q, 2.5, footprint, seed);
            let n2 = filtered_noise(q, 7.0, footprint, seed + 1);
            mix(
                rgb(0.03, 0.08, 0.02),
                rgb(0.10, 0.20, 0.05),
                0.6 * n1 + 0.4 * n2,
            )
        }
        Material::Sign { seed } => {
            let _ = u;
            let palette = [
                rgb(0.5, 0.03, 0.02),
                rgb(0.02, 0.1, 0.45),
                rgb(0.6, 0.45, 0.02),
            ];
            let c = palette[(seed / 4 % 3) as usize];
            let ring = filtered_pulse(v, 0.7, 0.12, footprint);
            mix(c, rgb(0.75, 0.75, 0.75), ring)
        }
        Material::Car { seed } => {
            let base = rgb(
                unit(seed, 1) * 0.5 + 0.05,
                unit(seed, 2) * 0.5 + 0.05,
                unit(seed, 3) * 0.5 + 0.05,
            );
            if matches!(shape, Shape::Box { max, .. } if max.z > 1.2) && n.z.abs() < 0.5 {
                rgb(0.03, 0.04, 0.05) // windows of the cabin
            } else {
                base
            }
        }
        Material::Rider { seed } => rgb(
            unit(seed, 4) * 0.4 + 0.1,
            unit(seed, 5) * 0.3 + 0.05,
            unit(seed, 6) * 0.4 + 0.1,
        ),
        Material::Facade { seed } => facade(seed, shape, p, n, u, v, footprint),
    }
}

/// A building facade: plaster or brick, floors of windows, a ground floor with a door or a
/// shop front and a sign band; roofs darker.
fn facade(seed: u32, shape: &Shape, p: DVec3, n: DVec3, u: f64, v: f64, footprint: f64) -> DVec3 {
    if n.z > 0.5 {
        return mix(
            rgb(0.12, 0.10, 0.09),
            rgb(0.2, 0.18, 0.16),
            filtered_noise(DVec2::new(p.x, p.y), 1.0, footprint, seed),
        );
    }
    let brick = unit(seed, 0) < 0.4;
    let mut wall = if brick {
        let b = rgb(
            0.30 + 0.15 * unit(seed, 1),
            0.10 + 0.06 * unit(seed, 2),
            0.06 + 0.04 * unit(seed, 3),
        );
        let row = (v / 0.075).floor();
        let offset = if row as i64 % 2 == 0 { 0.0 } else { 0.12 };
        let mortar = filtered_pulse(v, 0.075, 0.012, footprint).max(filtered_pulse(
            u + offset,
            0.24,
            0.012,
            footprint,
        ));
        let tone = filtered_noise(
            DVec2::new((u + offset) / 0.24, row),
            1.0,
            footprint / 0.24,
            seed,
        );
        mix(b * (0.85 + 0.3 * tone), rgb(0.35, 0.33, 0.30), mortar)
    } else {
        let hue = [
            rgb(0.55, 0.50, 0.40),
            rgb(0.45, 0.47, 0.48),
            rgb(0.60, 0.45, 0.35),
            rgb(0.40, 0.45, 0.35),
            rgb(0.62, 0.60, 0.55),
        ];
        let base = hue[(unit(seed, 4) * hue.len() as f64) as usize % hue.len()];
        let stain = filtered_noise(DVec2::new(u, v), 0.5, footprint, seed) * 0.5
            + filtered_noise(DVec2::new(u, v), 3.0, footprint, seed + 7) * 0.5;
        base * (0.8 + 0.35 * stain)
    };
    // Windows on the upper floors.
    let floor_h = 3.0 + 0.6 * unit(seed, 5);
    let bay = 2.4 + 1.6 * unit(seed, 6);
    let win_w = bay * (0.35 + 0.25 * unit(seed, 7));
    let win_h = floor_h * (0.45 + 0.15 * unit(seed, 8));
    let ground = 3.6;
    let (lo, hi) = match *shape {
        Shape::Box { min, max } => {
            if n.x.abs() > 0.5 {
                (min.y, max.y)
            } else {
                (min.x, max.x)
            }
        }
        _ => (0.0, 1.0),
    };
    let top = match *shape {
        Shape::Box { max, .. } => max.z,
        _ => 10.0,
    };
    let uu = u - lo;
    let inside = uu > 0.8 && hi - u > 0.8;
    if v > ground + 0.5 && v < top - 0.8 && inside {
        let wx = filtered_pulse(uu - 0.5 * (bay - win_w), bay, win_w, footprint);
        let wy = filtered_pulse(v - ground - 0.8, floor_h, win_h, footprint);
        let frame_x = filtered_pulse(
            uu - 0.5 * (bay - win_w) - 0.08,
            bay,
            win_w - 0.16,
            footprint,
        );
        let frame_y = filtered_pulse(v - ground - 0.88, floor_h, win_h - 0.16, footprint);
        let cell = (
            (uu / bay).floor() as i64,
            ((v - ground) / floor_h).floor() as i64,
        );
        let lit = hash2(cell.0, cell.1, seed);
        let glass = mix(
            rgb(0.03, 0.05, 0.08),
            rgb(0.25, 0.24, 0.18),
            if lit > 0.85 { 1.0 } else { lit * 0.3 },
        );
        let frame_col = if unit(seed, 9) < 0.5 {
            rgb(0.7, 0.7, 0.68)
        } else {
            rgb(0.1, 0.08, 0.07)
        };
        wall = mix(wall, frame_col, wx * wy);
        wall = mix(wall, glass, frame_x * frame_y);
        // Sills under each window.
        let sill = filtered_pulse(v - ground - 0.65, floor_h, 0.12, footprint) * wx;
        wall = mix(wall, rgb(0.5, 0.5, 0.48), sill);
    }
    if v <= ground + 0.5 && inside {
        let shop = unit(seed, 10) < 0.5;
        if shop {
            // A shop front: a wide window and a coloured sign band with "lettering".
            let band = filtered_pulse(v - ground + 0.2, 1000.0, 0.7, footprint);
            let sign = rgb(
                unit(seed, 11) * 0.6 + 0.05,
                unit(seed, 12) * 0.5 + 0.05,
                unit(seed, 13) * 0.6 + 0.05,
            );
            let letters = filtered_pulse(uu, 0.45, 0.22, footprint)
                * filtered_pulse(v - ground + 0.05, 1000.0, 0.35, footprint);
            let window = filtered_pulse(uu - 1.0, 1000.0, (hi - lo - 2.0).max(0.5), footprint)
                * filtered_pulse(v - 0.4, 1000.0, 2.6, footprint);
            wall = mix(
                wall,
                rgb(0.02, 0.03, 0.04)
                    + 0.1 * filtered_noise(DVec2::new(u, v), 2.0, footprint, seed + 3),
                window,
            );
            wall = mix(wall, sign, band);
            wall = mix(wall, rgb(0.8, 0.8, 0.75), letters * band);
        } else {
            let door_at = lo + (hi - lo) * (0.25 + 0.5 * unit(seed, 14));
            let door = filtered_pulse(u - door_at, 1000.0, 1.2, footprint)
                * filtered_pulse(v, 1000.0, 2.3, footprint);
            let plinth = filtered_pulse(v, 1000.0, 0.5, footprint);
            wall = mix(wall, rgb(0.2, 0.19, 0.18), plinth);
            wall = mix(wall, rgb(0.12 + 0.2 * unit(seed, 15), 0.07, 0.04), door);
        }
    }
    wall
}
