//! ONNX Runtime, loaded at run time from the `onnxruntime` wheel's shared library: the one
//! `ORT_DYLIB_PATH` names, else the one `tools/setup.sh` installed (found in Python's
//! package folders), so that no user has to export a path by hand.
//!
//! ort panics when the library it is pointed at does not exist, so the path is checked here
//! first and a missing library is an error that says how to install it.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    #[error(
        "ONNX Runtime library not found: {0}; install it with `python3 -m pip install \
         onnxruntime=={ver}` (or `bash tools/setup.sh`) and gsreloc finds it",
        ver = ORT_VERSION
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

/// The ONNX Runtime version `tools/setup.sh` installs.
pub const ORT_VERSION: &str = "1.31.1";

/// The library named by `ORT_DYLIB_PATH` if it is set (it must exist), else the wheel's
/// library found where pip installs it.
pub fn library_path() -> Result<PathBuf, OnnxError> {
    if let Some(value) = std::env::var_os("ORT_DYLIB_PATH") {
        let path = PathBuf::from(&value);
        return if path.is_file() {
            Ok(path)
        } else {
            Err(OnnxError::LibraryMissing(format!(
                "ORT_DYLIB_PATH={} is not a file",
                path.display()
            )))
        };
    }
    installed_library().ok_or_else(|| {
        OnnxError::LibraryMissing(
            "ORT_DYLIB_PATH is not set and no onnxruntime wheel is in Python's package folders"
                .into(),
        )
    })
}

/// `onnxruntime/capi/libonnxruntime.so.*` in the folders pip installs into (the user's, a
/// virtual environment's, pyenv's and the system's), the wanted version first; then what
/// `python3` itself says, for a layout not listed.
fn installed_library() -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = site_package_dirs()
        .iter()
        .flat_map(|d| wheel_libraries(&d.join("onnxruntime/capi")))
        .collect();
    found.sort_by_key(|p| !p.to_string_lossy().ends_with(ORT_VERSION));
    found.into_iter().next().or_else(python_reported_library)
}

fn wheel_libraries(capi: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(capi) else {
        return Vec::new();
    };
    let mut libs: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("libonnxruntime.so."))
        })
        .collect();
    libs.sort();
    libs.reverse();
    libs
}

/// `base/lib/python3*/{site,dist}-packages` for each installation base pip may use.
fn site_package_dirs() -> Vec<PathBuf> {
    let mut bases: Vec<PathBuf> = Vec::new();
    if let Some(v) = std::env::var_os("VIRTUAL_ENV") {
        bases.push(PathBuf::from(v));
    }
    if let Some(home) = std::env::var_os("HOME").map(PathBuf::from) {
        bases.push(home.join(".local"));
        let pyenv = std::env::var_os("PYENV_ROOT")
            .map(PathBuf::from)
            .unwrap_or_else(|| home.join(".pyenv"));
        bases.extend(children(&pyenv.join("versions")));
    }
    bases.extend(["/usr/local", "/usr"].map(PathBuf::from));
    let mut dirs = Vec::new();
    for base in bases {
        for py in children(&base.join("lib")) {
            if py
                .file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("python3"))
            {
                dirs.push(py.join("site-packages"));
                dirs.push(py.join("dist-packages"));
            }
        }
    }
    dirs.push(PathBuf::from("/usr/lib/python3/dist-packages"));
    dirs
}

fn children(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|e| e.flatten().map(|e| e.path()).collect())
        .unwrap_or_default()
}

fn python_reported_library() -> Option<PathBuf> {
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            "import os, onnxruntime; print(os.path.join(os.path.dirname(onnxruntime.__file__), 'capi'))",
        ])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    let capi = PathBuf::from(String::from_utf8(out.stdout).ok()?.trim());
    wheel_libraries(&capi).into_iter().next()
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

/// One output of a model run: its values, by their element type.
#[derive(Debug, Clone)]
pub enum OutputValues {
    F32(Vec<f32>),
    I64(Vec<i64>),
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
            // Its threads do not spin for work once a run is done: on a 2-core machine the
            // spinning took the core the renderer and the alignment run on next.
            .and_then(|b| b.with_intra_op_spinning(false))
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

    /// Runs a model with named f32 inputs (name, values, shape); every output as (name,
    /// shape, values), f32 or i64.
    #[allow(clippy::type_complexity)]
    pub fn run_named_f32(
        &mut self,
        inputs: Vec<(&'static str, Vec<f32>, Vec<usize>)>,
    ) -> Result<Vec<(String, Vec<i64>, OutputValues)>, OnnxError> {
        let name = self.path.display().to_string();
        let run_err = |e: ort::Error| OnnxError::Run {
            path: name.clone(),
            message: e.to_string(),
        };
        let mut named = Vec::with_capacity(inputs.len());
        for (n, values, shape) in inputs {
            let tensor = ort::value::Tensor::from_array((shape, values)).map_err(run_err)?;
            named.push((
                std::borrow::Cow::Borrowed(n),
                ort::session::SessionInputValue::from(tensor),
            ));
        }
        let outputs = self.session.run(named).map_err(run_err)?;
        let mut out = Vec::new();
        for (n, value) in outputs.iter() {
            let (shape, values) = match value.try_extract_tensor::<f32>() {
                Ok((s, d)) => (s.iter().copied().collect(), OutputValues::F32(d.to_vec())),
                Err(_) => {
                    let (s, d) = value.try_extract_tensor::<i64>().map_err(run_err)?;
                    (s.iter().copied().collect(), OutputValues::I64(d.to_vec()))
                }
            };
            out.push((n.to_string(), shape, values));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scratch::ScratchDir;

    #[test]
    fn the_wheel_setup_installs_is_found_without_ort_dylib_path() {
        // installed_library never reads ORT_DYLIB_PATH: this is the search a user's shell
        // without it gets.
        let lib = installed_library().expect("tools/setup.sh installs the onnxruntime wheel");
        assert!(lib.is_file(), "{}", lib.display());
        assert!(
            lib.to_string_lossy().ends_with(ORT_VERSION),
            "{} is not the pinned {ORT_VERSION}",
            lib.display()
        );
    }

    #[test]
    fn libraries_in_a_capi_folder_are_listed_newest_first() {
        let dir = ScratchDir::new("capi").unwrap();
        for name in [
            "libonnxruntime.so.1.20.0",
            "libonnxruntime.so.1.31.1",
            "other.so",
        ] {
            std::fs::write(dir.join(name), b"").unwrap();
        }
        let names: Vec<String> = wheel_libraries(&dir)
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            ["libonnxruntime.so.1.31.1", "libonnxruntime.so.1.20.0"]
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
