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

/// The first line of every TUM file gsreloc writes.
pub const HEADER: &str = "# timestamp tx ty tz qx qy qz qw (camera-to-world, metres)";

/// Whether a TUM file may be written at `path`: nothing is there, an empty file, or a TUM
/// file gsreloc wrote (its first line is [`HEADER`]: an earlier run's output). Anything else
/// is somebody's file, and a typo in an output path must not destroy it: an error that
/// names it, the file left as it is.
pub fn check_replaceable(path: &Path) -> DataResult<()> {
    use std::io::Read;
    let mut f = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(DataError::io(path, e)),
    };
    let mut head = vec![0u8; HEADER.len()];
    if f.metadata().is_ok_and(|m| m.is_file()) {
        let n = f.read(&mut head).map_err(|e| DataError::io(path, e))?;
        if n == 0 || head == HEADER.as_bytes() {
            return Ok(());
        }
    }
    Err(DataError::format(
        path,
        "exists and is not a TUM file that gsreloc wrote (its first line is not gsreloc's \
         header); it is left as it is (choose another path)",
    ))
}

pub fn write(path: &Path, poses: &[Stamped]) -> DataResult<()> {
    check_replaceable(path)?;
    let mut f = std::fs::File::create(path).map_err(|e| DataError::io(path, e))?;
    let mut text = format!("{HEADER}\n");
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scratch::ScratchDir;

    #[test]
    fn only_nothing_an_empty_file_or_our_own_tum_file_is_replaced() {
        let dir = ScratchDir::new("tum").unwrap();
        let ours = dir.join("est.tum");
        let pose = Stamped {
            timestamp: 1.5,
            pose: CameraToWorld(Se3::identity()),
        };
        write(&ours, &[pose]).unwrap();
        write(&ours, &[pose, pose]).unwrap();
        assert_eq!(
            read(&ours).unwrap().len(),
            2,
            "an earlier output is replaced"
        );
        let empty = dir.join("empty.tum");
        std::fs::write(&empty, "").unwrap();
        assert!(check_replaceable(&empty).is_ok());
        assert!(check_replaceable(&dir.join("missing.tum")).is_ok());
        let theirs = dir.join("notes.txt");
        std::fs::write(&theirs, "precious data\n").unwrap();
        let e = write(&theirs, &[pose]).unwrap_err().to_string();
        assert!(
            e.contains("notes.txt") && e.contains("left as it is"),
            "{e}"
        );
        assert_eq!(std::fs::read_to_string(&theirs).unwrap(), "precious data\n");
        assert!(
            check_replaceable(&dir).is_err(),
            "a folder is not a TUM file"
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
