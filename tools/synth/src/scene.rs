//! The scene as the ray caster sees it: boxes, vertical cylinders and spheres over a ground
//! plane, in a uniform 2D grid on x, y so that a ray tests only the objects near its path.

use glam::DVec3;

#[derive(Debug, Clone, Copy)]
pub enum Shape {
    /// Axis-aligned box.
    Box {
        min: DVec3,
        max: DVec3,
    },
    /// Vertical cylinder from z0 to z1.
    Cylinder {
        x: f64,
        y: f64,
        radius: f64,
        z0: f64,
        z1: f64,
    },
    Sphere {
        centre: DVec3,
        radius: f64,
    },
}

/// What a surface looks like; evaluated by `town::shade_albedo`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Material {
    Facade { seed: u32 },
    Sidewalk,
    Curb,
    Pole,
    Sign { seed: u32 },
    Bark,
    Foliage { seed: u32 },
    Car { seed: u32 },
    Rider { seed: u32 },
}

#[derive(Debug, Clone, Copy)]
pub struct Object {
    pub shape: Shape,
    pub material: Material,
    /// KITTI-360 semantic label id.
    pub label: u8,
}

/// A ray hit: distance along the (unit) ray, surface normal, face coordinates.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f64,
    pub normal: DVec3,
    pub object: Option<usize>,
    pub point: DVec3,
}

impl Shape {
    pub fn xy_bounds(&self) -> (f64, f64, f64, f64) {
        match *self {
            Shape::Box { min, max } => (min.x, min.y, max.x, max.y),
            Shape::Cylinder { x, y, radius, .. } => {
                (x - radius, y - radius, x + radius, y + radius)
            }
            Shape::Sphere { centre, radius } => (
                centre.x - radius,
                centre.y - radius,
                centre.x + radius,
                centre.y + radius,
            ),
        }
    }

    pub fn top(&self) -> f64 {
        match *self {
            Shape::Box { max, .. } => max.z,
            Shape::Cylinder { z1, .. } => z1,
            Shape::Sphere { centre, radius } => centre.z + radius,
        }
    }

    /// Nearest intersection with t in (t_min, t_max), and the outward normal there.
    pub fn intersect(
        &self,
        o: DVec3,
        d: DVec3,
        inv_d: DVec3,
        t_min: f64,
        t_max: f64,
    ) -> Option<(f64, DVec3)> {
        match *self {
            Shape::Box { min, max } => {
                let t0 = (min - o) * inv_d;
                let t1 = (max - o) * inv_d;
                let lo = t0.min(t1);
                let hi = t0.max(t1);
                let t_enter = lo.max_element();
                let t_exit = hi.min_element();
                if t_enter > t_exit || t_exit <= t_min || t_enter >= t_max {
                    return None;
                }
                if t_enter <= t_min {
                    return None; // the ray starts inside: no front face ahead
                }
                let normal = if t_enter == lo.x {
                    DVec3::new(-d.x.signum(), 0.0, 0.0)
                } else if t_enter == lo.y {
                    DVec3::new(0.0, -d.y.signum(), 0.0)
                } else {
                    DVec3::new(0.0, 0.0, -d.z.signum())
                };
                Some((t_enter, normal))
            }
            Shape::Cylinder {
                x,
                y,
                radius,
                z0,
                z1,
            } => {
                let (ox, oy) = (o.x - x, o.y - y);
                let a = d.x * d.x + d.y * d.y;
                let mut best: Option<(f64, DVec3)> = None;
                if a > 1e-12 {
                    let b = ox * d.x + oy * d.y;
                    let c = ox * ox + oy * oy - radius * radius;
                    let disc = b * b - a * c;
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / a;
                        let z = o.z + t * d.z;
                        if t > t_min && t < t_max && z >= z0 && z <= z1 {
                            best = Some((t, DVec3::new(ox + t * d.x, oy + t * d.y, 0.0) / radius));
                        }
                    }
                }
                // The top cap (seen from above).
                if d.z < 0.0 {
                    let t = (z1 - o.z) / d.z;
                    let (px, py) = (ox + t * d.x, oy + t * d.y);
                    if t > t_min
                        && t < t_max
                        && px * px + py * py <= radius * radius
                        && best.is_none_or(|b| t < b.0)
                    {
                        best = Some((t, DVec3::Z));
                    }
                }
                best
            }
            Shape::Sphere { centre, radius } => {
                let oc = o - centre;
                let b = oc.dot(d);
                let c = oc.length_squared() - radius * radius;
                let disc = b * b - c;
                if disc < 0.0 {
                    return None;
                }
                let t = -b - disc.sqrt();
                if t > t_min && t < t_max {
                    Some((t, (oc + t * d) / radius))
                } else {
                    None
                }
            }
        }
    }
}

/// Static objects in a 2D grid, plus a few moving objects tested by every ray.
pub struct Scene {
    pub objects: Vec<Object>,
    origin: (f64, f64),
    cell: f64,
    nx: usize,
    ny: usize,
    cells: Vec<Vec<u32>>,
    max_height: f64,
}

impl Scene {
    pub fn new(objects: Vec<Object>, cell: f64) -> Scene {
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        let mut max_height: f64 = 0.0;
        for o in &objects {
            let (a, b, c, d) = o.shape.xy_bounds();
            x0 = x0.min(a);
            y0 = y0.min(b);
            x1 = x1.max(c);
            y1 = y1.max(d);
            max_height = max_height.max(o.shape.top());
        }
        if objects.is_empty() {
            (x0, y0, x1, y1) = (0.0, 0.0, 1.0, 1.0);
        }
        let nx = (((x1 - x0) / cell).ceil() as usize).max(1);
        let ny = (((y1 - y0) / cell).ceil() as usize).max(1);
        let mut cells = vec![Vec::new(); nx * ny];
        for (i, o) in objects.iter().enumerate() {
            let (a, b, c, d) = o.shape.xy_bounds();
            let (ia, ib) = (((a - x0) / cell) as usize, ((b - y0) / cell) as usize);
            let (ic, id) = (
                (((c - x0) / cell) as usize).min(nx - 1),
                (((d - y0) / cell) as usize).min(ny - 1),
            );
            for cy in ib..=id {
                for cx in ia..=ic {
                    cells[cy * nx + cx].push(i as u32);
                }
            }
        }
        Scene {
            objects,
            origin: (x0, y0),
            cell,
            nx,
            ny,
            cells,
            max_height,
        }
    }

    /// Nearest hit of the unit ray `o + t d` with `t` in (t_min, t_max) among the static
    /// objects, the ground plane z = 0 and `extra` (moving objects); `any` stops at the
    /// first hit (shadow rays).
    pub fn trace(
        &self,
        o: DVec3,
        d: DVec3,
        t_min: f64,
        mut t_max: f64,
        extra: &[Object],
        any: bool,
    ) -> Option<Hit> {
        let inv_d = DVec3::ONE / d;
        let mut best: Option<Hit> = None;
        if d.z < 0.0 {
            let t = -o.z / d.z;
            if t > t_min && t < t_max {
                t_max = t;
                best = Some(Hit {
                    t,
                    normal: DVec3::Z,
                    object: None,
                    point: o + t * d,
                });
                if any {
                    return best;
                }
            }
        }
        // Above every object and climbing: nothing but sky.
        if d.z >= 0.0 && o.z > self.max_height {
            return best;
        }
        if d.z > 0.0 {
            t_max = t_max.min((self.max_height - o.z) / d.z + 1e-6);
        }
        let consider = |i: usize, obj: &Object, t_max: &mut f64, best: &mut Option<Hit>| {
            if let Some((t, n)) = obj.shape.intersect(o, d, inv_d, t_min, *t_max) {
                *t_max = t;
                *best = Some(Hit {
                    t,
                    normal: n,
                    object: Some(i),
                    point: o + t * d,
                });
            }
        };
        for (i, obj) in extra.iter().enumerate() {
            consider(self.objects.len() + i, obj, &mut t_max, &mut best);
        }
        // 2D DDA through the grid cells the ray crosses, nearest first.
        let (gx, gy) = (
            (o.x - self.origin.0) / self.cell,
            (o.y - self.origin.1) / self.cell,
        );
        let (w, h) = (self.nx as f64, self.ny as f64);
        // Clip the ray to the grid's extent first.
        let mut t_start = t_min.max(0.0);
        let mut t_end = t_max;
        for (g, dd, n) in [(gx, d.x / self.cell, w), (gy, d.y / self.cell, h)] {
            if dd.abs() < 1e-15 {
                if g < 0.0 || g >= n {
                    return best;
                }
            } else {
                let (ta, tb) = ((0.0 - g) / dd, (n - g) / dd);
                t_start = t_start.max(ta.min(tb));
                t_end = t_end.min(ta.max(tb));
            }
        }
        if t_start > t_end {
            return best;
        }
        let p = (
            gx + t_start * d.x / self.cell,
            gy + t_start * d.y / self.cell,
        );
        let mut cx = (p.0.floor() as i64).clamp(0, self.nx as i64 - 1);
        let mut cy = (p.1.floor() as i64).clamp(0, self.ny as i64 - 1);
        let step = |dd: f64| if dd > 0.0 { 1i64 } else { -1 };
        let (sx, sy) = (step(d.x), step(d.y));
        let next = |c: i64, g: f64, dd: f64| {
            if dd.abs() < 1e-15 {
                f64::INFINITY
            } else {
                let boundary = if dd > 0.0 { c as f64 + 1.0 } else { c as f64 };
                (boundary - g) / (dd / self.cell)
            }
        };
        let mut tx = next(cx, gx, d.x);
        let mut ty = next(cy, gy, d.y);
        let dtx = if d.x.abs() < 1e-15 {
            f64::INFINITY
        } else {
            self.cell / d.x.abs()
        };
        let dty = if d.y.abs() < 1e-15 {
            f64::INFINITY
        } else {
            self.cell / d.y.abs()
        };
        loop {
            for &i in &self.cells[cy as usize * self.nx + cx as usize] {
                consider(i as usize, &self.objects[i as usize], &mut t_max, &mut best);
                if any && best.is_some() {
                    return best;
                }
            }
            let cell_exit = tx.min(ty);
            if best.is_some_and(|b| b.t <= cell_exit) || cell_exit > t_max {
                return best;
            }
            if tx < ty {
                cx += sx;
                tx += dtx;
            } else {
                cy += sy;
                ty += dty;
            }
            if cx < 0 || cy < 0 || cx >= self.nx as i64 || cy >= self.ny as i64 {
                return best;
            }
        }
    }

    /// The object of a hit index (static first, then `extra`).
    pub fn object<'a>(&'a self, index: usize, extra: &'a [Object]) -> &'a Object {
        if index < self.objects.len() {
            &self.objects[index]
        } else {
            &extra[index - self.objects.len()]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(scene: &Scene, o: DVec3, d: DVec3) -> Option<f64> {
        let inv = DVec3::ONE / d;
        let mut best = if d.z < 0.0 { Some(-o.z / d.z) } else { None };
        for obj in &scene.objects {
            if let Some((t, _)) = obj.shape.intersect(o, d, inv, 1e-9, f64::INFINITY) {
                if best.is_none_or(|b| t < b) {
                    best = Some(t);
                }
            }
        }
        best
    }

    #[test]
    fn grid_traversal_equals_brute_force() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let mut objects = Vec::new();
        for i in 0..300 {
            let (x, y) = (rng.random_range(-50.0..50.0), rng.random_range(-50.0..50.0));
            let shape = match i % 3 {
                0 => Shape::Box {
                    min: DVec3::new(x, y, 0.0),
                    max: DVec3::new(
                        x + rng.random_range(0.5..8.0),
                        y + rng.random_range(0.5..8.0),
                        rng.random_range(0.5..15.0),
                    ),
                },
                1 => Shape::Cylinder {
                    x,
                    y,
                    radius: rng.random_range(0.1..1.0),
                    z0: 0.0,
                    z1: rng.random_range(1.0..8.0),
                },
                _ => Shape::Sphere {
                    centre: DVec3::new(x, y, rng.random_range(1.0..6.0)),
                    radius: rng.random_range(0.5..3.0),
                },
            };
            objects.push(Object {
                shape,
                material: Material::Pole,
                label: 17,
            });
        }
        let scene = Scene::new(objects, 4.0);
        let mut hits = 0;
        for _ in 0..3000 {
            let o = DVec3::new(
                rng.random_range(-60.0..60.0),
                rng.random_range(-60.0..60.0),
                rng.random_range(0.5..3.0),
            );
            let d = DVec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.3..0.3),
            )
            .normalize();
            let grid = scene
                .trace(o, d, 1e-9, f64::INFINITY, &[], false)
                .map(|h| h.t);
            let want = brute(&scene, o, d);
            match (grid, want) {
                (Some(a), Some(b)) => {
                    assert!((a - b).abs() < 1e-9, "grid {a} vs brute {b}");
                    hits += 1;
                }
                (None, None) => {}
                other => panic!("grid and brute force disagree: {other:?}"),
            }
        }
        assert!(hits > 1000);
    }
}
