//! TUM trajectory files: `timestamp tx ty tz qx qy qz qw` per line (camera-to-world), `#`
//! comments; the format evo reads.

use std::io::Write;
use std::path::Path;

use nalgebra::{Quaternion, Translation3, UnitQuaternion};

use super::text::exactly;
use super::{read_text, DataError, DataResult};
use crate::geom::{CameraToWorld, Se3};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped {
    pub timestamp: f64,
    pub pose: CameraToWorld,
}

pub fn format_line(s: &Stamped) -> String {
    let t = s.pose.0.translation();
    let q = s.pose.0 .0.rotation;
    format!(
        "{:.9} {:e} {:e} {:e} {:e} {:e} {:e} {:e}",
        s.timestamp, t.x, t.y, t.z, q.i, q.j, q.k, q.w
    )
}

pub fn write(path: &Path, poses: &[Stamped]) -> DataResult<()> {
    let mut f = std::fs::File::create(path).map_err(|e| DataError::io(path, e))?;
    let mut text = String::from("# timestamp tx ty tz qx qy qz qw (camera-to-world, metres)\n");
    for p in poses {
        text.push_str(&format_line(p));
        text.push('\n');
    }
    f.write_all(text.as_bytes())
        .map_err(|e| DataError::io(path, e))
}

pub fn read(path: &Path) -> DataResult<Vec<Stamped>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let v = exactly(
            path,
            i + 1,
            line,
            8,
            "a TUM pose (timestamp tx ty tz qx qy qz qw)",
        )?;
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        if (q.norm() - 1.0).abs() > 1e-3 {
            return Err(DataError::Parse {
                path: path.display().to_string(),
                line: i + 1,
                message: format!("quaternion of norm {:.4}, expected 1", q.norm()),
            });
        }
        let iso = nalgebra::Isometry3::from_parts(
            Translation3::new(v[1], v[2], v[3]),
            UnitQuaternion::from_quaternion(q),
        );
        out.push(Stamped {
            timestamp: v[0],
            pose: CameraToWorld(Se3(iso)),
        });
    }
    Ok(out)
}
