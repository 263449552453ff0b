//! Dataset readers: KITTI-360 as published (and the synthetic town in its layout), and the
//! 7-Scenes RGB-D layout, where depth stands in for the LiDAR.

pub mod drive;
pub mod image;
pub mod kitti360;
pub mod manifest;
pub mod rgbd;
pub mod text;
pub mod tum;

/// Why a dataset file could not be used. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path}:{line}: {message}")]
    Parse {
        path: String,
        line: usize,
        message: String,
    },
    #[error("{path}: {message}")]
    Format { path: String, message: String },
}

pub type DataResult<T> = Result<T, DataError>;

impl DataError {
    pub fn io(path: &std::path::Path, e: impl std::fmt::Display) -> Self {
        DataError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        }
    }

    pub fn format(path: &std::path::Path, message: impl Into<String>) -> Self {
        DataError::Format {
            path: path.display().to_string(),
            message: message.into(),
        }
    }
}

/// Reads a whole text file, naming it when it is missing.
pub fn read_text(path: &std::path::Path) -> DataResult<String> {
    std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))
}
