//! Parsing of the whitespace-separated number lines the datasets use, with line numbers in
//! every error.

use std::path::Path;

use nalgebra::{Matrix3, Matrix4, Vector3};

use super::{DataError, DataResult};
use crate::geom::Se3;

/// Parses every whitespace-separated field of `fields` as a finite f64 (`nan` and `inf`
/// parse as f64 but are no pose, calibration or time).
pub fn numbers(path: &Path, line: usize, fields: &str) -> DataResult<Vec<f64>> {
    fields
        .split_whitespace()
        .map(|f| {
            f.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| DataError::Parse {
                    path: path.display().to_string(),
                    line,
                    message: format!("`{f}` is not a finite number"),
                })
        })
        .collect()
}

/// Parses exactly `n` numbers.
pub fn exactly(
    path: &Path,
    line: usize,
    fields: &str,
    n: usize,
    what: &str,
) -> DataResult<Vec<f64>> {
    let v = numbers(path, line, fields)?;
    if v.len() != n {
        return Err(DataError::Parse {
            path: path.display().to_string(),
            line,
            message: format!("{what}: expected {n} numbers, found {}", v.len()),
        });
    }
    Ok(v)
}

/// A rigid transform from 12 row-major numbers (the top 3x4 of a homogeneous matrix).
pub fn se3_from_3x4(v: &[f64]) -> Se3 {
    let m = Matrix4::new(
        v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9], v[10], v[11], 0.0, 0.0, 0.0,
        1.0,
    );
    Se3::from_matrix(&m)
}

/// A rigid transform from 16 row-major numbers.
pub fn se3_from_4x4(v: &[f64]) -> Se3 {
    se3_from_3x4(&v[..12])
}

pub fn matrix3(v: &[f64]) -> Matrix3<f64> {
    Matrix3::from_row_slice(&v[..9])
}

/// The 12 numbers of a transform's top 3x4, row-major, at full precision.
pub fn format_3x4(t: &Se3) -> String {
    let m = t.to_matrix();
    let mut out = Vec::with_capacity(12);
    for r in 0..3 {
        for c in 0..4 {
            out.push(format!("{:e}", m[(r, c)]));
        }
    }
    out.join(" ")
}

/// The 16 numbers of a transform's homogeneous matrix, row-major, at full precision.
pub fn format_4x4(t: &Se3) -> String {
    let m = t.to_matrix();
    let mut out = Vec::with_capacity(16);
    for r in 0..4 {
        for c in 0..4 {
            out.push(format!("{:e}", m[(r, c)]));
        }
    }
    out.join(" ")
}

/// Checks that a matrix read from a file is a rotation (to the file's precision).
pub fn check_rotation(path: &Path, line: usize, r: &Matrix3<f64>) -> DataResult<()> {
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    let det = r.determinant();
    // Written so that NaN fails too.
    if !(err <= 1e-3 && (det - 1.0).abs() <= 1e-3) {
        return Err(DataError::Parse {
            path: path.display().to_string(),
            line,
            message: format!("not a rotation (|R^T R - I| = {err:.2e}, det = {det:.4})"),
        });
    }
    Ok(())
}

/// The rotation block of 12 row-major numbers.
pub fn rotation_of_3x4(v: &[f64]) -> Matrix3<f64> {
    Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10])
}

pub fn translation_of_3x4(v: &[f64]) -> Vector3<f64> {
    Vector3::new(v[3], v[7], v[11])
}
