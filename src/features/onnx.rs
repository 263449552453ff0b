//! ONNX Runtime, loaded at run time from the `onnxruntime` wheel's shared library
//! (`ORT_DYLIB_PATH`), and the learned models in `../shared/models`.
//!
//! ort panics when the library it is pointed at does not exist, so the path is checked here
//! first and a missing library is an error that says how to install it.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    #[error(
        "ONNX Runtime library not found: {0} (install it with `python3 -m pip install \
         onnxruntime==1.31.1` and set ORT_DYLIB_PATH to its capi/libonnxruntime.so.*)"
    )]
    LibraryMissing(String),
    #[error("ONNX Runtime could not be initialised from {path}: {message}")]
    Init { path: String, message: String },
    #[error("{path}: the model could not be loaded: {message}")]
    Model { path: String, message: String },
    #[error("{path}: inference failed: {message}")]
    Run { path: String, message: String },
}

static RUNTIME: OnceLock<Result<String, String>> = OnceLock::new();

/// The library named by `ORT_DYLIB_PATH`, if that file exists.
pub fn library_path() -> Result<PathBuf, OnnxError> {
    let value = std::env::var("ORT_DYLIB_PATH")
        .map_err(|_| OnnxError::LibraryMissing("ORT_DYLIB_PATH is not set".into()))?;
    let path = PathBuf::from(&value);
    if path.is_file() {
        Ok(path)
    } else {
        Err(OnnxError::LibraryMissing(format!(
            "ORT_DYLIB_PATH={value} is not a file"
        )))
    }
}

/// Loads ONNX Runtime once per process and returns its build string (version, commit).
pub fn init_runtime() -> Result<&'static str, OnnxError> {
    let path = library_path()?;
    let result = RUNTIME.get_or_init(|| {
        std::panic::catch_unwind(|| {
            ort::init_from(path.display().to_string())
                .with_name("gsreloc")
                .commit()
                .map(|_| ort::info().to_string())
                .map_err(|e| e.to_string())
        })
        .unwrap_or_else(|_| Err("ort panicked while loading the library".into()))
    });
    result.as_deref().map_err(|message| OnnxError::Init {
        path: path.display().to_string(),
        message: message.clone(),
    })
}

/// Loads the runtime and returns its version as `1.31.1`, read from the library's file name
/// (`libonnxruntime.so.1.31.1`; the build string does not always carry it).
pub fn runtime_version() -> Result<String, OnnxError> {
    init_runtime()?;
    let path = library_path()?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok(name
        .split_once(".so.")
        .map(|(_, v)| v.to_string())
        .unwrap_or_else(|| format!("unknown version ({name})")))
}

/// Names of a model's inputs and outputs, in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelSignature {
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
}

/// A loaded model.
pub struct OnnxModel {
    path: PathBuf,
    session: ort::session::Session,
}

impl OnnxModel {
    pub fn load(path: &Path) -> Result<OnnxModel, OnnxError> {
        init_runtime()?;
        let name = path.display().to_string();
        if !path.is_file() {
            return Err(OnnxError::Model {
                path: name,
                message: "no such file".into(),
            });
        }
        let model_err = |e: ort::Error| OnnxError::Model {
            path: name.clone(),
            message: e.to_string(),
        };
        let session = ort::session::Session::builder()
            .map_err(model_err)?
            .with_intra_threads(2)
            .map_err(|e| OnnxError::Model {
                path: name.clone(),
                message: e.to_string(),
            })?
            .commit_from_file(path)
            .map_err(model_err)?;
        Ok(OnnxModel {
            path: path.to_path_buf(),
            session,
        })
    }

    pub fn signature(&self) -> ModelSignature {
        ModelSignature {
            inputs: self.session.inputs.iter().map(|i| i.name.clone()).collect(),
            outputs: self
                .session
                .outputs
                .iter()
                .map(|o| o.name.clone())
                .collect(),
        }
    }

    /// Runs a model with one f32 input and returns each output's shape, in output order.
    pub fn run_f32_shapes(
        &mut self,
        input: Vec<f32>,
        shape: &[usize],
    ) -> Result<Vec<Vec<i64>>, OnnxError> {
        Ok(self
            .run_f32(input, shape)?
            .into_iter()
            .map(|(_, s, _)| s)
            .collect())
    }

    /// Runs a model with one f32 input; every output as (name, shape, values).
    #[allow(clippy::type_complexity)]
    pub fn run_f32(
        &mut self,
        input: Vec<f32>,
        shape: &[usize],
    ) -> Result<Vec<(String, Vec<i64>, Vec<f32>)>, OnnxError> {
        let name = self.path.display().to_string();
        let run_err = |e: ort::Error| OnnxError::Run {
            path: name.clone(),
            message: e.to_string(),
        };
        let tensor = ort::value::Tensor::from_array((shape.to_vec(), input)).map_err(run_err)?;
        let outputs = self.session.run(ort::inputs![tensor]).map_err(run_err)?;
        let mut out = Vec::new();
        for (n, value) in outputs.iter() {
            let (s, data) = value.try_extract_tensor::<f32>().map_err(run_err)?;
            out.push((n.to_string(), s.iter().copied().collect(), data.to_vec()));
        }
        Ok(out)
    }
}
