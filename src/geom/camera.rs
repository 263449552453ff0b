//! The pinhole camera.
//!
//! Pixel coordinates follow DESIGN.md: origin at the top-left corner of the image, pixel
//! (i, j) covers [i, i+1) x [j, j+1), so its centre is at (i + 0.5, j + 0.5). OpenCV and the
//! KITTI-360 calibration put pixel centres at integers; `from_opencv` and `to_opencv_k` convert.

use nalgebra::{Matrix3, Vector2, Vector3};

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PinholeCamera {
    pub fx: f64,
    pub fy: f64,
    /// Principal point in this crate's convention (pixel centres at integer + 0.5).
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl PinholeCamera {
    /// From an OpenCV-convention intrinsic matrix (pixel centres at integers).
    pub fn from_opencv(k: &Matrix3<f64>, width: u32, height: u32) -> Self {
        Self {
            fx: k[(0, 0)],
            fy: k[(1, 1)],
            cx: k[(0, 2)] + 0.5,
            cy: k[(1, 2)] + 0.5,
            width,
            height,
        }
    }

    /// The intrinsic matrix in this crate's convention.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// The intrinsic matrix OpenCV expects (solvePnP, projectPoints).
    pub fn to_opencv_k(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.fx,
            0.0,
            self.cx - 0.5,
            0.0,
            self.fy,
            self.cy - 0.5,
            0.0,
            0.0,
            1.0,
        )
    }

    /// The same camera for an image scaled by `s` (the search renders at reduced resolution).
    pub fn scaled(&self, s: f64) -> Self {
        Self {
            fx: self.fx * s,
            fy: self.fy * s,
            cx: self.cx * s,
            cy: self.cy * s,
            width: ((self.width as f64 * s).round() as u32).max(1),
            height: ((self.height as f64 * s).round() as u32).max(1),
        }
    }

    /// The camera of the image box-filtered by an integer factor `f` (each output pixel the
    /// mean of an f x f block): the last rows and columns that do not fill a block are
    /// dropped, so the size rounds down where `scaled` rounds.
    pub fn box_filtered(&self, f: u32) -> Self {
        let f = f.max(1);
        Self {
            width: self.width / f,
            height: self.height / f,
            ..self.scaled(1.0 / f as f64)
        }
    }

    /// Pixel coordinates of a camera-frame point, or `None` behind the camera.
    pub fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p.z <= 0.0 {
            return None;
        }
        Some(Vector2::new(
            self.fx * p.x / p.z + self.cx,
            self.fy * p.y / p.z + self.cy,
        ))
    }

    /// The camera-frame point at pixel `uv` and depth `z` (along the optical axis).
    pub fn unproject(&self, uv: &Vector2<f64>, z: f64) -> Vector3<f64> {
        Vector3::new(
            (uv.x - self.cx) / self.fx * z,
            (uv.y - self.cy) / self.fy * z,
            z,
        )
    }

    /// Whether `uv` falls on the image.
    pub fn contains(&self, uv: &Vector2<f64>) -> bool {
        uv.x >= 0.0 && uv.y >= 0.0 && uv.x < self.width as f64 && uv.y < self.height as f64
    }

    /// The centre of pixel (i, j).
    pub fn pixel_centre(i: u32, j: u32) -> Vector2<f64> {
        Vector2::new(i as f64 + 0.5, j as f64 + 0.5)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// KITTI-360's P_rect_00 intrinsics for the 1408x376 rectified camera.
    fn kitti() -> PinholeCamera {
        let k = Matrix3::new(
            552.554261, 0.0, 682.049453, 0.0, 552.554261, 238.769549, 0.0, 0.0, 1.0,
        );
        PinholeCamera::from_opencv(&k, 1408, 376)
    }

    #[test]
    fn box_filtered_drops_partial_blocks_and_keeps_pixel_edges() {
        let cam = PinholeCamera {
            fx: 552.0,
            fy: 552.0,
            cx: 682.5,
            cy: 239.5,
            width: 1409,
            height: 376,
        };
        let small = cam.box_filtered(4);
        assert_eq!((small.width, small.height), (352, 94));
        // Pixel-edge coordinates scale: the point at full-size x lands at x / 4.
        let p = nalgebra::Vector3::new(1.3, -0.4, 7.0);
        let (a, b) = (cam.project(&p).unwrap(), small.project(&p).unwrap());
        assert_relative_eq!(b, a / 4.0, epsilon = 1e-12);
        assert_eq!(cam.box_filtered(0), cam);
    }

    #[test]
    fn project_unproject_round_trip() {
        let cam = kitti();
        for j in (0..cam.height).step_by(37) {
            for i in (0..cam.width).step_by(101) {
                let uv = PinholeCamera::pixel_centre(i, j);
                let p = cam.unproject(&uv, 12.5);
                assert_relative_eq!(p.z, 12.5);
                assert_relative_eq!(cam.project(&p).unwrap(), uv, epsilon = 1e-9);
                assert!(cam.contains(&uv));
            }
        }
        assert!(cam.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn opencv_convention_is_half_a_pixel_off() {
        let cam = kitti();
        assert_relative_eq!(cam.cx, 682.549453, epsilon = 1e-9);
        let back = PinholeCamera::from_opencv(&cam.to_opencv_k(), cam.width, cam.height);
        assert_relative_eq!(back.k(), cam.k(), epsilon = 1e-12);
        // The optical axis lands on the principal point in both conventions.
        let on_axis = cam.project(&Vector3::new(0.0, 0.0, 3.0)).unwrap();
        assert_relative_eq!(on_axis.x, cam.to_opencv_k()[(0, 2)] + 0.5, epsilon = 1e-12);
    }

    #[test]
    fn scaling_keeps_rays() {
        let cam = kitti();
        let half = cam.scaled(0.5);
        assert_eq!((half.width, half.height), (704, 188));
        let p = Vector3::new(1.0, -0.5, 8.0);
        assert_relative_eq!(
            half.project(&p).unwrap(),
            cam.project(&p).unwrap() * 0.5,
            epsilon = 1e-9
        );
    }
}
